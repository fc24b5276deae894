"""Refinement methods: Alg. 1 as written ("paper") and re-noising along the flow ("renoise")."""
from __future__ import annotations

import json

import pytest
import torch
from tensordict import TensorDict

from sureflow_rl import load_policy, save_policy
from sureflow_rl.modules import SUREFlowActor, SUREFlowConfig
from sureflow_rl.modules.sampling import REFINE_METHODS, renoise_refine, urflow_refine

# toy data: every chunk entry i is Gaussian N(m_i, SIGMA^2); the first two entries of each
# action are the ones the toy log-variance head marks uncertain
SIGMA = 0.1
MEAN = torch.tensor([[[0.3, -0.4, 0.5, -0.2], [0.6, -0.3, 0.1, 0.4]]])  # [1, H=2, A=4]
MARKED = torch.zeros_like(MEAN, dtype=torch.bool)
MARKED[..., :2] = True


def gaussian_field(x, t, context):
    """The exact velocity ``E[z - a | x_t = x]`` of the toy data, and a marking log-variance.

    With ``a ~ N(m, SIGMA^2)`` and ``x_t = (1 - t) a + t z``, the conditional mean is linear in
    ``x``: ``-m + c(t) (x - (1 - t) m)`` with ``c = Cov(v, x_t) / Var(x_t)``; at ``t = 0``
    ``c = -1`` and the field is ``-x`` (for any data: ``E[z] = 0``).
    """
    t = t.view(-1, 1, 1)
    var = SIGMA**2
    c = (t - (1 - t) * var) / ((1 - t) ** 2 * var + t**2)
    v = -MEAN + c * (x - (1 - t) * MEAN)
    s = torch.where(MARKED, 2.0, -2.0).expand_as(x)
    return v, s


def off_chunk(batch=1):
    """A chunk whose marked entries lie 0.8 beyond their mean (on the far side from 0)."""
    a = MEAN.expand(batch, -1, -1).clone()
    return torch.where(MARKED, a + 0.8 * torch.sign(MEAN), a)


def marked_error(a):
    return (a - MEAN).abs()[MARKED.expand_as(a)].mean().item()


def make_actor(**kw):
    cfg = SUREFlowConfig.preset("tiny", use_language=False, **kw)
    return SUREFlowActor(cfg).eval()


def make_obs(cfg, batch):
    gen = torch.Generator().manual_seed(5)
    data = {
        ("observation", cam): torch.randint(0, 256, (batch, 3, 32, 32), dtype=torch.uint8,
                                            generator=gen)
        for cam in cfg.cameras
    }
    data[("observation", "state")] = torch.randn(batch, cfg.state_dim, generator=gen)
    return TensorDict(data, batch_size=[batch])


def mark_dims(actor, bias):
    # a log-variance head that is constant per action dimension: s > tau exactly where bias > 0
    with torch.no_grad():
        actor.network.heads.log_variance.weight.zero_()
        actor.network.heads.log_variance.bias.copy_(torch.tensor(bias))


def test_paper_moves_marked_entries_away_renoise_toward_the_data():
    """Alg. 1 multiplies a marked entry by (1 + eta) per iteration; renoise pulls it back."""
    a = off_chunk(batch=64)
    before = marked_error(a)
    paper, _ = urflow_refine(gaussian_field, a, None, steps=3, tau=0.9, eta=0.5 / 3)
    # exact: v_0 = -a, so a <- (1 + eta) a on the marked entries, unmarked ones untouched
    torch.testing.assert_close(paper, torch.where(MARKED, a * (1 + 0.5 / 3) ** 3, a))
    noise = torch.randn(3, *a.shape, generator=torch.Generator().manual_seed(0))
    renoised, stats = renoise_refine(gaussian_field, a, None, 3, 0.9, noise, 0.2, 4)
    assert marked_error(paper) > 1.5 * before
    assert marked_error(renoised) < 0.25 * before
    assert torch.allclose(stats["fraction"], torch.full((64,), 0.5))


def test_renoise_changes_only_uncertain_entries():
    a = off_chunk(batch=4)
    noise = torch.randn(2, *a.shape, generator=torch.Generator().manual_seed(1))
    out, _ = renoise_refine(gaussian_field, a, None, 2, 0.9, noise)
    assert torch.equal(out[~MARKED.expand_as(a)], a[~MARKED.expand_as(a)])
    assert (out != a)[MARKED.expand_as(a)].all()


def test_renoise_tau_inf_or_no_steps_is_a_noop_with_statistics():
    a = off_chunk(batch=2)
    for steps, tau in ((3, float("inf")), (0, 0.9)):
        out, stats = renoise_refine(gaussian_field, a, None, steps, tau, None)
        assert torch.equal(out, a) and torch.all(stats["fraction"] == 0)
        assert torch.allclose(stats["logvar_mean"], torch.zeros(2))


def test_unknown_method_names_the_valid_ones():
    with pytest.raises(ValueError, match="renoise"):
        make_actor().set_sampling(refine_method="langevin")
    with pytest.raises(ValueError, match="paper"):
        SUREFlowConfig.preset("tiny", refine_method="langevin")
    assert REFINE_METHODS == ("paper", "renoise")


def test_config_keeps_the_method_and_old_dicts_load_as_paper():
    cfg = SUREFlowConfig.preset("tiny", refine_method="renoise", renoise_time=0.3)
    assert SUREFlowConfig.from_dict(cfg.to_dict()) == cfg
    old = cfg.to_dict()
    for name in ("refine_method", "renoise_time", "renoise_steps"):
        del old[name]
    assert SUREFlowConfig.from_dict(old).refine_method == "paper"
    actor = make_actor(refine_method="renoise", renoise_steps=2)
    assert (actor.refine_method, actor.renoise_steps) == ("renoise", 2)


def test_paper_output_matches_the_stored_expectation():
    """The "paper" chunk is the default's, bitwise, and the one Alg. 1's sampler gave before.

    The numbers come from the pinned torch (constraints.txt) with the tiny preset at seed 0 on an
    AVX-512 CPU; CPUs with other vector widths (AVX2) round the matmuls' sums differently in the
    last bits (measured: 1e-7 relative), hence the tolerance against them. The default and
    "paper" run on the same machine and must agree bitwise.
    """
    expected_first = torch.tensor([
        [-1.0477339029312134, 1.2307088375091553, -2.0154192447662354],
        [-0.9998124241828918, 1.4617044925689697, 0.5795702934265137],
    ])
    chunks = []
    for method in (None, "paper"):
        torch.manual_seed(0)
        actor = make_actor()
        if method is not None:
            actor.set_sampling(refine_method=method)
        mark_dims(actor, [5.0, -5, 5, -5, -5, -5, -5])
        cfg = actor.config
        ctx = torch.randn(2, cfg.num_context_tokens, cfg.d_model,
                          generator=torch.Generator().manual_seed(1))
        with torch.no_grad():
            chunk, stats = actor.sample(ctx, generator=torch.Generator().manual_seed(2),
                                        refine_tau=0.9)
        torch.testing.assert_close(chunk[:, 0, :3], expected_first, rtol=1e-5, atol=1e-6)
        assert chunk.double().abs().sum().item() == pytest.approx(133.77317249029875, rel=1e-6)
        assert torch.allclose(stats["fraction"], torch.full((2,), 2 / 7))
        chunks.append(chunk)
    assert torch.equal(chunks[0], chunks[1])


def test_actor_renoise_keeps_certain_dimensions_bitwise():
    actor = make_actor()
    mark_dims(actor, [5.0, -5, -5, 5, -5, -5, -5])
    ctx = actor.encode(make_obs(actor.config, 2))
    noise = torch.randn(2, 10, 7, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        base, _ = actor.sample(ctx, noise=noise, refine_steps=0)
        actor.set_sampling(refine_method="renoise")
        out, stats = actor.sample(ctx, noise=noise, generator=torch.Generator().manual_seed(4))
    changed = out != base
    assert changed[..., [0, 3]].all() and not changed[..., [1, 2, 4, 5, 6]].any()
    assert torch.allclose(stats["fraction"], torch.full((2,), 2 / 7))


def test_actor_renoise_is_deterministic_for_a_seeded_generator():
    actor = make_actor().set_sampling(refine_method="renoise", refine_tau=-10.0)
    obs = make_obs(actor.config, 2)
    def run(seed):
        with torch.no_grad():
            out = actor(obs.clone(), generator=torch.Generator().manual_seed(seed))
        return out["vla_action", "chunk"]

    one, two, other = run(9), run(9), run(8)
    assert torch.equal(one, two) and not torch.allclose(one, other)


def test_actor_renoise_per_row_seeds_ignore_the_other_rows():
    actor = make_actor().set_sampling(refine_method="renoise", refine_tau=-10.0)
    obs = make_obs(actor.config, 3)
    seeds = [21, 22, 23]
    with torch.no_grad():
        full = actor.seed_noise(seeds)(obs.clone())["vla_action", "chunk"]
        actor.seed_noise(seeds)
        sub = obs[2:].clone().set("noise_row", torch.tensor([2]))
        alone = actor(sub)["vla_action", "chunk"]
    torch.testing.assert_close(alone[0], full[2], rtol=1e-5, atol=1e-5)
    # the same seeds and batch give the same chunks bitwise (z and every z' are re-drawn)
    with torch.no_grad():
        again = actor.seed_noise(seeds)(obs.clone())["vla_action", "chunk"]
    assert torch.equal(again, full)


def test_saved_policy_keeps_the_method_and_old_files_load_as_paper(tmp_path):
    actor = make_actor()
    actor.fit_normalization({
        "action": {"min": -torch.ones(7), "max": torch.ones(7)},
        ("observation", "state"): {"mean": torch.zeros(9), "std": torch.ones(9)},
    })
    actor.set_sampling(refine_method="renoise", renoise_time=0.3, renoise_steps=2)
    path = save_policy(actor, tmp_path / "policy")
    loaded = load_policy(path)
    assert (loaded.refine_method, loaded.renoise_time, loaded.renoise_steps) == ("renoise", 0.3, 2)
    obs = make_obs(actor.config, 2)
    chunks = [
        policy(obs.clone(), generator=torch.Generator().manual_seed(6))["vla_action", "chunk"]
        for policy in (actor, loaded)
    ]
    assert torch.equal(*chunks)
    config = json.loads((path / "config.json").read_text())
    for section in (config["sampling"], config["config"]):
        for name in ("refine_method", "renoise_time", "renoise_steps"):
            section.pop(name)
    (path / "config.json").write_text(json.dumps(config))
    assert load_policy(path).refine_method == "paper"


def test_eval_recipe_sweeps_the_method():
    """recipes/eval.py's sweep over the method, on a stand-in actor (no checkpoint needed)."""
    import types

    from conftest import RECIPES, import_recipe
    from omegaconf import OmegaConf

    eval_recipe = import_recipe("eval")
    cfg = OmegaConf.load(RECIPES / "eval.yaml")
    cfg.sweep.refine_method = ["paper", "renoise"]
    base = OmegaConf.create({"env": {"kwargs": {}},
                             "eval": {"max_steps": 50, "replan_interval": None}})
    actor = types.SimpleNamespace(config=types.SimpleNamespace(use_urflow=True), refine_tau=0.9,
                                  refine_steps=3, refine_method="paper", flow_steps=10)
    runs = eval_recipe.sweep_runs(cfg, actor, base)
    # + refinement off (compare_refinement)
    assert [r["refine_method"] for r in runs] == ["paper", "renoise", None]
    cfg.sweep.refine_method = ["langevin"]
    with pytest.raises(ValueError, match="langevin") as err:
        eval_recipe.sweep_runs(cfg, actor, base)
    assert "renoise" in str(err.value)

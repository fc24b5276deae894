"""sureflow_rl.training.Trainer in process: a run resumed from its checkpoint ends where an
uninterrupted one does; evaluations along the way run the EMA policy; bad arguments are named."""
from __future__ import annotations

import logging
import time
import types

import pytest
import torch
from _synthetic import write_synthetic_dataset

from sureflow_rl.data import DemonstrationDataset, make_demo_replay_buffer
from sureflow_rl.objectives import URFlowLoss
from sureflow_rl.training import PolicySpec, Trainer, load_policy, make_lr_scheduler


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = write_synthetic_dataset(tmp_path_factory.mktemp("trainer") / "demos", episodes=2)
    return DemonstrationDataset.load(path)


def _trainer(dataset, out_dir, steps=4, **kwargs) -> Trainer:
    """A tiny-policy trainer whose parts are seeded as ``recipes/utils.make_trainer`` seeds
    them: the same call gives the same run."""
    torch.manual_seed(0)
    spec = PolicySpec.from_dataset(dataset, preset="tiny")
    actor = spec.build()
    actor.fit_normalization(spec.normalization_stats(dataset))
    rb = make_demo_replay_buffer(dataset, batch_size=4, chunk=spec.config.chunk,
                                 observation_keys=[*spec.image_keys.values(), spec.state_key])
    rb_generator = torch.Generator().manual_seed(0)
    rb.set_rng(rb_generator)
    loss = URFlowLoss(actor, generator=torch.Generator().manual_seed(1))
    optim = torch.optim.AdamW(actor.parameters(), lr=1e-3)
    # (at least one step: steps=0 is the Trainer's error to report, not the schedule's)
    sched = make_lr_scheduler(optim, max(steps, 1), "cosine", warmup_steps=1)
    return Trainer(actor, loss, rb, optim, sched, spec=spec, steps=steps, out_dir=out_dir,
                   tasks=dataset.tasks, replay_buffer_generator=rb_generator,
                   progress=False, **{"log_every": 1, **kwargs})


def test_a_resumed_run_ends_where_an_uninterrupted_one_does(dataset, tmp_path):
    full = _trainer(dataset, tmp_path / "full")
    full.train()
    first = _trainer(dataset, tmp_path / "resumed")
    first.train(until=2)  # interrupted: checkpointed at its stop step
    assert first.step == 2 and not (tmp_path / "resumed" / "policy").exists()
    again = _trainer(dataset, tmp_path / "resumed")
    assert again.resume() == 2
    again.train()
    assert again.step == full.step == 4
    for (ka, a), (kb, b) in zip(full.actor.state_dict().items(),
                                again.actor.state_dict().items()):
        torch.testing.assert_close(b, a, rtol=1e-6, atol=1e-7, msg=ka)
    assert [h["step"] for h in again.history] == [h["step"] for h in full.history] == [1, 2, 3, 4]
    assert torch.equal(again.rb_generator.get_state(), full.rb_generator.get_state())


def test_the_saved_policy_is_the_ema_policy(dataset, tmp_path):
    trainer = _trainer(dataset, tmp_path / "run", steps=2)
    trainer.train()
    saved = load_policy(tmp_path / "run" / "policy")
    for (ka, a), (kb, b) in zip(trainer.ema.module.state_dict().items(),
                                saved.state_dict().items()):
        assert ka == kb and torch.equal(a, b), ka


def test_the_training_time_carries_over_a_resume(dataset, tmp_path):
    first = _trainer(dataset, tmp_path / "run")
    first.train(until=2)
    again = _trainer(dataset, tmp_path / "run")
    again.resume()
    # the checkpoint's time, not this process's: a killed run's steps stay counted
    assert again.train_time_s == first.train_time_s > 0
    again.train()
    assert again.train_time_s > first.train_time_s and again.untimed_steps == 0


def test_a_checkpoint_without_the_time_leaves_its_steps_untimed(dataset, tmp_path, caplog):
    first = _trainer(dataset, tmp_path / "run")
    first.train(until=2)
    path = first.ckpt.checkpoints()[-1]
    payload = torch.load(path, weights_only=True)
    del payload["train_time_s"], payload["untimed_steps"]
    torch.save(payload, path)
    again = _trainer(dataset, tmp_path / "run")
    with caplog.at_level(logging.WARNING):
        again.resume()
    assert (again.untimed_steps, again.train_time_s) == (2, 0.0)
    assert "does not record the training time of its 2 steps" in caplog.text


def test_on_checkpoint_runs_after_each_checkpoint_is_written(dataset, tmp_path):
    seen = []

    def on_checkpoint(trainer):
        seen.append((trainer.step, trainer.ckpt.checkpoints()[-1].name))

    _trainer(dataset, tmp_path / "run", ckpt_every=2, on_checkpoint=on_checkpoint).train()
    assert seen == [(2, "ckpt_000000002.pt"), (4, "ckpt_000000004.pt")]


def test_evaluations_along_the_way_are_not_training_time(dataset, tmp_path):
    def evaluate_fn(policy, *, refine=True, episodes=None):
        time.sleep(0.5)
        return types.SimpleNamespace(success_rate=0.5)

    trainer = _trainer(dataset, tmp_path / "run", steps=5, evaluate_fn=evaluate_fn,
                       eval_every=2)
    t0 = time.perf_counter()
    trainer.train()
    assert 0 < trainer.train_time_s <= time.perf_counter() - t0 - 2 * 0.5


def test_resume_without_a_checkpoint_starts_from_scratch(dataset, tmp_path):
    assert _trainer(dataset, tmp_path / "empty").resume() == 0


def test_evaluations_along_the_way_run_the_ema_policy(dataset, tmp_path):
    calls = []

    def evaluate_fn(policy, *, refine=True, episodes=None):
        calls.append((policy, refine, episodes))
        return types.SimpleNamespace(success_rate=0.5)

    trainer = _trainer(dataset, tmp_path / "run", steps=5, evaluate_fn=evaluate_fn,
                       eval_every=2, eval_episodes=3)
    trainer.train()
    # at steps 2 and 4; none at the last step (the final evaluation is Trainer.evaluate's)
    assert [(p is trainer.ema.module, r, e) for p, r, e in calls] == [(True, True, 3)] * 2
    assert trainer.actor.training  # training mode restored after each evaluation


@pytest.mark.parametrize("kwargs, match", [
    ({"steps": 0}, "steps=0"),
    ({"log_every": 0}, "log_every=0"),
    ({"eval_every": 10}, "eval_every=10 needs an evaluate_fn"),
])
def test_bad_arguments_are_named(dataset, tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        _trainer(dataset, tmp_path / "bad", **kwargs)


def test_evaluate_needs_an_evaluate_fn(dataset, tmp_path):
    with pytest.raises(ValueError, match="evaluate_fn"):
        _trainer(dataset, tmp_path / "run").evaluate(0.0)

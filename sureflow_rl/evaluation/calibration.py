"""Calibration of SUREFlow's log-variance head on held-out demonstration chunks.

The URFlow objective (paper Sec. IV-C, Alg. 1) trains ``s_hat`` as the log-variance of a Gaussian
on the flow-matching residual ``r = v_hat - (z - a)`` (``x_t = (1 - t) a + t z``). Nothing in the
paper checks that ``exp(s_hat)`` *is* a calibrated variance; this module measures it:

- :func:`calibration_metrics` -- the numeric core, tensors in / numbers out (unit-tested on
  synthetic data): Gaussian NLL of ``r`` under ``N(0, exp(s))``, the NLL of the best constant
  variance (the homoscedastic baseline the head must beat), Spearman rank correlation between
  ``exp(s)`` and ``r^2``, the fraction of ``|r|`` within 1 / 2 predicted standard deviations
  (ideal 0.683 / 0.954), ``mean(r^2) / mean(exp(s))`` and a reliability table (equal-count bins of
  predicted variance: mean predicted variance vs mean observed ``r^2``).
- :func:`heldout_indices` -- the held-out steps: every step of the LAST ``holdout_episodes``
  episodes (in storage order) of each task of a :class:`~sureflow_rl.data.DemonstrationDataset`.
- :func:`collect_residuals` -- the residuals of sampled held-out chunks, computed by
  :meth:`URFlowLoss.flow_residuals <sureflow_rl.objectives.URFlowLoss.flow_residuals>` (the
  loss's own interpolation and residual) with ``t`` and ``z`` drawn from a fixed
  ``torch.Generator``; returns ``r``, ``s`` and the valid mask (padded chunk entries,
  ``action_is_pad``, are excluded as in the loss).
- :func:`evaluate_calibration` -- both together + :func:`plot_reliability`.

Caveat (also in docs/evaluation.md): ``recipes/train.py`` trains on *every* episode of its
dataset, so the last episodes of the training dataset were seen during training. For truly
held-out chunks collect a second dataset with another seed (``recipes/eval.py`` takes it as
``calibration.dataset_dir=...`` and records ``in_training_data``).

Why hand-written Spearman: a two-line rank transform (average ranks for ties) + Pearson in torch;
scipy is not a dependency of the package.
"""
from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

log = logging.getLogger(__name__)

__all__ = [
    "IDEAL_COVERAGE",
    "calibration_metrics",
    "collect_residuals",
    "evaluate_calibration",
    "heldout_indices",
    "plot_reliability",
    "rankdata",
    "spearman",
]

#: Probability mass of a Gaussian within 1 and 2 standard deviations.
IDEAL_COVERAGE = {"1sigma": math.erf(1 / math.sqrt(2)), "2sigma": math.erf(2 / math.sqrt(2))}


def rankdata(x: torch.Tensor) -> torch.Tensor:
    """Ranks ``1..n`` of a 1-D tensor, ties get their average rank (``scipy.stats.rankdata``).

    Examples:
        >>> rankdata(torch.tensor([3.0, 1.0, 3.0, 2.0])).tolist()
        [3.5, 1.0, 3.5, 2.0]
    """
    if x.ndim != 1:
        raise ValueError(f"rankdata expects a 1-D tensor, got shape {tuple(x.shape)}.")
    x = x.double()
    order = torch.argsort(x, stable=True)
    ordinal = torch.empty_like(x)
    ordinal[order] = torch.arange(1, x.numel() + 1, dtype=x.dtype, device=x.device)
    _, inverse, counts = torch.unique(x, return_inverse=True, return_counts=True)
    sums = torch.zeros(counts.numel(), dtype=x.dtype, device=x.device)
    sums = sums.scatter_add_(0, inverse, ordinal)
    return (sums / counts)[inverse]


def spearman(x: torch.Tensor, y: torch.Tensor) -> float:
    """Spearman rank correlation of two 1-D tensors (Pearson correlation of their ranks)."""
    if x.shape != y.shape or x.ndim != 1:
        raise ValueError(
            "spearman expects two 1-D tensors of equal length, got "
            f"{tuple(x.shape)} and {tuple(y.shape)}."
        )
    rx, ry = rankdata(x), rankdata(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denom = (rx.pow(2).sum() * ry.pow(2).sum()).sqrt()
    return float((rx * ry).sum() / denom) if denom > 0 else float("nan")


def calibration_metrics(
    residual: torch.Tensor,
    logvar: torch.Tensor,
    mask: torch.Tensor | None = None,
    *,
    num_bins: int = 10,
) -> dict[str, Any]:
    """Calibration of predicted log-variances ``s`` for residuals ``r`` (any equal shapes).

    Args:
        residual: ``r`` (e.g. ``[N, H, A]`` flow-matching residuals).
        logvar: ``s``, same shape: the predicted log-variance of each entry.
        mask: optional bool mask broadcastable to ``residual`` (True = use the entry), e.g.
            ``~action_is_pad[..., None]``.
        num_bins: equal-count bins of predicted variance for the reliability table.

    Returns:
        a dict: ``n``; ``nll`` (mean Gaussian NLL ``0.5 (log 2 pi + s + r^2 / e^s)``);
        ``nll_constant`` (NLL with the single best constant variance ``mean(r^2)``: the
        head is informative when ``nll < nll_constant``); ``spearman`` (rank correlation of
        ``e^s`` and ``r^2``); ``coverage_1sigma`` / ``coverage_2sigma`` (fraction with
        ``|r| <= e^{s/2}`` / ``2 e^{s/2}``; ideal :data:`IDEAL_COVERAGE`); ``variance_ratio``
        (``mean(r^2) / mean(e^s)``, 1 when calibrated on average); ``mean_sq_residual``,
        ``mean_pred_variance``, ``logvar_min/mean/max``; ``reliability``: a list of
        ``{"pred_variance", "obs_sq_residual", "count"}`` per bin (ascending predicted variance).

    Examples:
        >>> s = torch.linspace(-3, 3, 10_000)
        >>> r = torch.randn(10_000, generator=torch.Generator().manual_seed(0)) * (0.5 * s).exp()
        >>> m = calibration_metrics(r, s)
        >>> abs(m["coverage_1sigma"] - 0.683) < 0.02, abs(m["coverage_2sigma"] - 0.954) < 0.01
        (True, True)
    """
    if residual.shape != logvar.shape:
        raise ValueError(
            f"calibration_metrics: residual {tuple(residual.shape)} and logvar "
            f"{tuple(logvar.shape)} must have the same shape."
        )
    if num_bins < 1:
        raise ValueError(f"num_bins must be >= 1, got {num_bins}.")
    r = residual.detach().double()
    s = logvar.detach().double()
    if mask is not None:
        m = mask.bool().expand_as(r)
        r, s = r[m], s[m]
    r, s = r.reshape(-1), s.reshape(-1)
    n = r.numel()
    if n == 0:
        raise ValueError("calibration_metrics: no (unmasked) entries.")
    if not (torch.isfinite(r).all() and torch.isfinite(s).all()):
        raise ValueError("calibration_metrics: residual or logvar contains NaN or inf.")
    var = s.exp()
    sq = r.pow(2)
    log2pi = math.log(2 * math.pi)
    nll = 0.5 * (log2pi + s + sq / var)
    const_var = sq.mean().clamp_min(1e-300)
    nll_const = 0.5 * (log2pi + const_var.log() + sq / const_var)
    std = var.sqrt()
    bins = []
    order = torch.argsort(var, stable=True)
    for idx in torch.tensor_split(order, min(num_bins, n)):
        bins.append(
            {
                "pred_variance": float(var[idx].mean()),
                "obs_sq_residual": float(sq[idx].mean()),
                "count": int(idx.numel()),
            }
        )
    return {
        "n": int(n),
        "nll": float(nll.mean()),
        "nll_constant": float(nll_const.mean()),
        "spearman": spearman(var, sq),
        "coverage_1sigma": float((r.abs() <= std).double().mean()),
        "coverage_2sigma": float((r.abs() <= 2 * std).double().mean()),
        "variance_ratio": float(sq.mean() / var.mean()),
        "mean_sq_residual": float(sq.mean()),
        "mean_pred_variance": float(var.mean()),
        "logvar_min": float(s.min()),
        "logvar_mean": float(s.mean()),
        "logvar_max": float(s.max()),
        "reliability": bins,
    }


# ---------------------------------------------------------------------------- data side
def heldout_indices(dataset, holdout_episodes: int = 1) -> tuple[torch.Tensor, list[int]]:
    """Global step indices of the last ``holdout_episodes`` episodes of every task.

    Returns:
        ``(indices [M] int64, held-out episode ids)``.

    Raises:
        ValueError: a task has fewer than ``holdout_episodes`` episodes.
    """
    if holdout_episodes < 1:
        raise ValueError(f"calibration.holdout_episodes must be >= 1, got {holdout_episodes}.")
    task_ids = dataset.episode_task_ids.tolist()
    episodes: list[int] = []
    for tid, task in enumerate(dataset.tasks):
        mine = [e for e, t in enumerate(task_ids) if t == tid]
        if len(mine) < holdout_episodes:
            raise ValueError(
                f"calibration.holdout_episodes={holdout_episodes} but task {task!r} has only "
                f"{len(mine)} episode(s) in {dataset.path}."
            )
        episodes.extend(mine[-holdout_episodes:])
    slices = dataset.episode_slices()
    idx = torch.cat([torch.arange(slices[e].start, slices[e].stop) for e in episodes])
    return idx, episodes


@torch.no_grad()
def collect_residuals(
    policy,
    dataset,
    indices: torch.Tensor,
    observation_keys: Sequence,
    *,
    num_samples: int = 512,
    draws: int = 4,
    batch_size: int = 64,
    seed: int = 0,
) -> dict[str, torch.Tensor]:
    """Flow-matching residuals and predicted log-variances on dataset chunks (Alg. 1 lines 2-5).

    ``num_samples`` steps are drawn without replacement from ``indices`` (all of them when fewer),
    each with ``draws`` independent ``(t, z)`` pairs; everything comes from one generator seeded
    with ``seed``, so the result is reproducible. The residuals are those of the training
    objective (:meth:`~sureflow_rl.objectives.URFlowLoss.flow_residuals`: the expert chunk
    normalized with the actor's own normalizer, the same interpolation). ``s`` is clamped to the
    loss' ``[-logvar_clamp, logvar_clamp]``.

    Args:
        policy: a :class:`~sureflow_rl.modules.SUREFlowActor` (wrapped in a default
            :class:`~sureflow_rl.objectives.URFlowLoss`) or a ``URFlowLoss``.
        dataset: a :class:`~sureflow_rl.data.DemonstrationDataset`.
        indices: global step indices to draw chunks from (e.g. :func:`heldout_indices`).
        observation_keys: the observation keys the actor reads.

    Returns:
        ``{"residual": [M, H, A], "logvar": [M, H, A], "mask": [M, H, 1] bool, "t": [M]}``.
    """
    from tensordict import TensorDict

    from sureflow_rl.data import DemoChunkTransform
    from sureflow_rl.objectives.urflow import URFlowLoss

    loss = policy if isinstance(policy, URFlowLoss) else URFlowLoss(policy)
    config = loss.actor_network.config
    if not config.use_urflow:
        raise ValueError(
            "calibration needs the log-variance head (model.overrides.use_urflow=true)."
        )
    if draws < 1 or num_samples < 1:
        raise ValueError(
            f"calibration.draws and num_samples must be >= 1, got {draws}, {num_samples}."
        )
    # the loss holds the actor's parameters (its actor_network is a parameter-less copy)
    device = next(loss.parameters()).device
    gen = torch.Generator(device=device).manual_seed(int(seed))
    if indices.numel() > num_samples:
        perm = torch.randperm(indices.numel(), generator=gen, device=device).cpu()
        indices = indices[perm[:num_samples]]
    indices = indices.repeat_interleave(draws)
    keys = ["action", "episode", "step", "task_id", *[tuple(k) for k in observation_keys]]
    data = dataset.data.select(*keys, strict=True)
    transform = DemoChunkTransform(dataset, int(config.chunk))
    clamp = float(loss.logvar_clamp)
    was_training = loss.training
    loss.eval()  # no dropout in the actor's copy the loss runs
    out: dict[str, list[torch.Tensor]] = {"residual": [], "logvar": [], "mask": [], "t": []}
    try:
        for start in range(0, indices.numel(), batch_size):
            idx = indices[start : start + batch_size]
            td = data[idx].apply(lambda x: x.as_subclass(torch.Tensor).clone())
            td = TensorDict(dict(td.items()), batch_size=[idx.numel()])
            res = loss.flow_residuals(transform(td).to(device), generator=gen)
            out["residual"].append(res["residual"].cpu())
            out["logvar"].append(res["log_variance"].clamp(-clamp, clamp).cpu())
            out["mask"].append(res["valid"].bool().unsqueeze(-1).cpu())
            out["t"].append(res["t"].cpu())
    finally:
        loss.train(was_training)
    return {k: torch.cat(v) for k, v in out.items()}


def evaluate_calibration(
    policy,
    dataset,
    observation_keys: Sequence,
    *,
    holdout_episodes: int = 1,
    num_samples: int = 512,
    draws: int = 4,
    seed: int = 0,
    num_bins: int = 10,
    t_bins: int = 4,
) -> dict[str, Any]:
    """:func:`calibration_metrics` on held-out chunks, overall and per ``t`` bin.

    ``policy`` and ``observation_keys`` as :func:`collect_residuals`; the held-out chunks are
    :func:`heldout_indices`'s.
    """
    idx, episodes = heldout_indices(dataset, holdout_episodes)
    res = collect_residuals(
        policy, dataset, idx, observation_keys, num_samples=num_samples, draws=draws, seed=seed
    )
    metrics = calibration_metrics(res["residual"], res["logvar"], res["mask"], num_bins=num_bins)
    by_t = []
    edges = torch.linspace(0, 1, t_bins + 1)
    for lo, hi in zip(edges[:-1].tolist(), edges[1:].tolist()):
        sel = (res["t"] >= lo) & ((res["t"] < hi) if hi < 1 else (res["t"] <= hi))
        if sel.sum() == 0:
            continue
        m = calibration_metrics(
            res["residual"][sel], res["logvar"][sel], res["mask"][sel], num_bins=1
        )
        m.pop("reliability")
        by_t.append({"t_low": lo, "t_high": hi, **m})
    metrics.update(
        dataset_dir=str(dataset.path),
        heldout_episodes=episodes,
        holdout_episodes_per_task=int(holdout_episodes),
        chunks=int(res["residual"].shape[0] // draws),
        draws_per_chunk=int(draws),
        seed=int(seed),
        ideal_coverage=IDEAL_COVERAGE,
        by_t=by_t,
    )
    return metrics


def plot_reliability(metrics: dict[str, Any], path: str | Path) -> None:
    """Reliability diagram: binned predicted variance vs mean observed ``r^2`` (log-log)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bins = metrics["reliability"]
    pred = [b["pred_variance"] for b in bins]
    obs = [b["obs_sq_residual"] for b in bins]
    fig, ax = plt.subplots(figsize=(4.5, 4.2))
    lo = min(min(pred), min(obs)) * 0.8
    hi = max(max(pred), max(obs)) * 1.25
    ax.plot([lo, hi], [lo, hi], "k--", lw=1, label="calibrated")
    ax.plot(pred, obs, "o-", label="log-variance head")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("predicted variance exp(s) (bin mean)")
    ax.set_ylabel("observed mean r$^2$")
    ax.set_title(
        f"NLL {metrics['nll']:.2f} (const {metrics['nll_constant']:.2f}), "
        f"rho {metrics['spearman']:.2f}\ncoverage 1σ {metrics['coverage_1sigma']:.2f} "
        f"2σ {metrics['coverage_2sigma']:.2f}",
        fontsize=9,
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)

"""Uses of the predicted uncertainty beyond Alg. 1: gated execution and best-of-N selection.

The log-variance head gives, for a generated chunk, ``s_0 = f_s(a, s, t=0)`` per entry
``[B, H, A]``; drawing ``N`` chunks for the same observation gives a second, model-free measure:
their spread. Two ways to act on either:

- **Uncertainty-gated execution** (:func:`gate_horizon`): execute a chunk only up to the first
  step whose uncertainty exceeds a threshold, then re-plan
  (:class:`~sureflow_rl.modules.gated_execution.GatedChunkWrapper` executes the horizon the actor
  writes). Re-planning more often helps by itself, so the control that matters is a fixed
  ``replan_interval`` with the same number of planning calls.
- **Best of N** (:func:`select_candidates`): draw ``N`` chunks in one batched call and execute
  the one with the lowest predicted uncertainty; the controls are the first candidate (drawn
  with the noise a single-chunk policy draws: it *is* that policy) and the candidate closest to
  the candidates' mean.

Scores are per step of the chunk (``[B, H]``), so that a gate can stop inside a chunk:

- :func:`step_logvar`: the mean over action dimensions of ``s_0`` (the head's log-variance);
- :func:`sample_spread`: the log of the mean over action dimensions of the variance across the
  ``N`` candidates (a log-variance as well, of the actions rather than of the velocity).

Examples:
    >>> logvar = torch.tensor([[[0.0, 0.2], [1.0, 1.4], [3.0, 3.0]]])  # [B=1, H=3, A=2]
    >>> step_logvar(logvar)
    tensor([[0.1000, 1.2000, 3.0000]])
    >>> gate_horizon(step_logvar(logvar), threshold=1.0)  # step 1 exceeds: execute step 0
    tensor([1])
"""
from __future__ import annotations

import math

import torch

__all__ = [
    "GATES",
    "SELECTIONS",
    "check_gate",
    "check_selection",
    "gate_horizon",
    "sample_spread",
    "select_candidates",
    "step_logvar",
]

#: What gates execution: nothing (the whole chunk or ``replan_interval``), the head's
#: log-variance, or the spread of the candidates.
GATES = ("none", "logvar", "spread")
#: Which of ``N`` candidates is executed: the first (the noise a single draw uses), the one of
#: lowest mean predicted log-variance, or the one closest to the candidates' mean.
SELECTIONS = ("first", "lowest_logvar", "closest_to_mean")


def check_gate(name: str) -> str:
    """Returns ``name`` if it is one of :data:`GATES`, else raises naming them.

    Examples:
        >>> check_gate("spread")
        'spread'
    """
    return _check_name(name, GATES, "gate")


def check_selection(name: str) -> str:
    """Returns ``name`` if it is one of :data:`SELECTIONS`, else raises naming them.

    Examples:
        >>> check_selection("first")
        'first'
    """
    return _check_name(name, SELECTIONS, "candidate selection")


def _check_name(name: str, valid: tuple[str, ...], what: str) -> str:
    if name not in valid:
        raise ValueError(f"Unknown {what} {name!r}; valid: {list(valid)}.")
    return name


def step_logvar(logvar: torch.Tensor) -> torch.Tensor:
    """Per-step uncertainty of a chunk from the head: ``s_0`` ``[*B, H, A]`` -> ``[*B, H]``,
    the mean over action dimensions."""
    return logvar.mean(-1)


def sample_spread(candidates: torch.Tensor) -> torch.Tensor:
    """Per-step spread of ``N`` candidate chunks ``[N, B, H, A]`` -> ``[B, H]``.

    ``log(mean_A var_N(a))``: the log of the variance across candidates (normalized action
    space, the population variance over the ``N`` draws), averaged over action dimensions. A
    floor of ``1e-12`` keeps identical candidates finite.

    Raises:
        ValueError: fewer than two candidates.

    Examples:
        >>> c = torch.tensor([[[[0.0], [0.0]]], [[[2.0], [0.0]]]])  # N=2, B=1, H=2, A=1
        >>> sample_spread(c).exp()  # variance 1 at step 0, none at step 1
        tensor([[1.0000e+00, 1.0000e-12]])
    """
    if candidates.ndim != 4 or candidates.shape[0] < 2:
        raise ValueError(
            f"sample_spread needs [N >= 2, B, H, A] candidates, got {tuple(candidates.shape)}."
        )
    var = candidates.var(0, unbiased=False).mean(-1)  # [B, H]
    return var.clamp_min(1e-12).log()


def gate_horizon(step_scores: torch.Tensor, threshold: float, min_steps: int = 1) -> torch.Tensor:
    """How many steps of each chunk to execute: up to the first step whose score exceeds
    ``threshold``, that step excluded, and at least ``min_steps``.

    Args:
        step_scores: ``[B, H]`` per-step uncertainty (:func:`step_logvar`,
            :func:`sample_spread`).
        threshold: the gate; ``inf`` executes every step.
        min_steps: the fewest steps executed (``1``: a chunk whose first step is already
            uncertain still moves the robot one step, so the next plan sees a new observation).

    Returns:
        ``[B]`` int64 in ``[min_steps, H]``.

    Examples:
        >>> gate_horizon(torch.tensor([[0.0, 2.0, 0.0], [2.0, 2.0, 2.0], [0.0, 0.0, 0.0]]), 1.0)
        tensor([1, 1, 3])
    """
    horizon = step_scores.shape[-1]
    if not 1 <= min_steps <= horizon:
        raise ValueError(f"min_steps must be in [1, {horizon}], got {min_steps}.")
    if math.isnan(threshold):
        raise ValueError("gate threshold is NaN.")
    over = step_scores > threshold  # [B, H]
    # index of the first step over the threshold; H where none is
    first = torch.where(over.any(-1), over.int().argmax(-1), torch.full_like(over[:, 0], horizon,
                                                                            dtype=torch.long))
    return first.clamp(min=min_steps).long()


def select_candidates(
    candidates: torch.Tensor, rule: str, logvar: torch.Tensor | None = None
) -> torch.Tensor:
    """The index ``[B]`` of the executed candidate of each row.

    Args:
        candidates: ``[N, B, H, A]`` chunks drawn for the same observations.
        rule: one of :data:`SELECTIONS`: ``"first"`` (index 0), ``"lowest_logvar"`` (the lowest
            mean of ``logvar`` over the chunk), ``"closest_to_mean"`` (the smallest squared
            distance to the candidates' mean chunk).
        logvar: ``[N, B, H, A]`` the head's ``s_0`` of every candidate (``"lowest_logvar"``).

    Raises:
        ValueError: an unknown rule, or ``"lowest_logvar"`` without ``logvar``.

    Examples:
        >>> c = torch.tensor([[[[1.0]]], [[[0.0]]], [[[-0.5]]]])  # N=3, B=1, H=1, A=1
        >>> s = torch.tensor([[[[2.0]]], [[[1.0]]], [[[-1.0]]]])
        >>> [int(select_candidates(c, r, s)) for r in SELECTIONS]
        [0, 2, 1]
    """
    check_selection(rule)
    n, batch = candidates.shape[:2]
    if rule == "first" or n == 1:
        return torch.zeros(batch, dtype=torch.long, device=candidates.device)
    if rule == "lowest_logvar":
        if logvar is None:
            raise ValueError("select_candidates('lowest_logvar') needs the log-variance head.")
        return logvar.flatten(2).mean(-1).argmin(0)  # [N, B] -> [B]
    mean = candidates.mean(0, keepdim=True)
    return (candidates - mean).pow(2).flatten(2).sum(-1).argmin(0)

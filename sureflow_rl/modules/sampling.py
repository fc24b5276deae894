"""Euler sampling of the flow and URFlow's uncertainty-guided refinement (Alg. 1, lines 10-17)."""
from __future__ import annotations

import math
from collections.abc import Callable

import torch

__all__ = ["euler_sample", "urflow_refine"]

VelocityField = Callable[
    [torch.Tensor, torch.Tensor, torch.Tensor], tuple[torch.Tensor, "torch.Tensor | None"]
]


def euler_sample(
    velocity: VelocityField, noise: torch.Tensor, context: torch.Tensor, steps: int
) -> torch.Tensor:
    """Integrates ``dx/dt = v_hat(x, t)`` from ``t = 1`` (noise) to ``t = 0`` (actions).

    With ``x_t = (1 - t) a + t z`` and ``v = z - a``, an Euler step of size ``dt = -1/N`` is
    ``x <- x - v_hat / N``.

    Args:
        velocity: ``(x_t [B, H, A], t [B], context) -> (v_hat, s_hat)``.
        noise: ``[B, H, A]`` starting point at ``t = 1``.
        context: encoded observation passed through to ``velocity``.
        steps: number of Euler steps ``N``.

    Returns:
        ``[B, H, A]`` sample at ``t = 0``.
    """
    if steps <= 0:
        raise ValueError(f"flow steps must be positive, got {steps}.")
    x = noise
    batch = x.shape[0]
    dt = 1.0 / steps
    for k in range(steps):
        t = torch.full((batch,), 1.0 - k * dt, device=x.device, dtype=x.dtype)
        v, _ = velocity(x, t, context)
        x = x - dt * v
    return x


def urflow_refine(
    velocity: VelocityField,
    actions: torch.Tensor,
    context: torch.Tensor,
    steps: int,
    tau: float,
    eta: float,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Uncertainty-guided refinement (Alg. 1, lines 10-17).

    For ``k = 1..K``: ``(v_0, s_0) = f(a, s, t=0)``; ``M = {i : s_0,i > tau}`` (recomputed each
    iteration, per element of the chunk); ``a_i <- a_i - eta * v_0,i`` for ``i`` in ``M``.
    ``tau = inf`` (or ``K = 0``) leaves the actions unchanged; one evaluation at ``t = 0`` is
    still made to report the log-variance of the generated chunk.

    Args:
        velocity: the velocity field (must return a log-variance).
        actions: ``[B, H, A]`` generated chunk (normalized action space).
        context: encoded observation.
        steps: ``K``.
        tau: log-variance threshold.
        eta: step size.

    Returns:
        ``(refined actions, stats)``; ``stats`` holds per-sample ``[B]`` tensors: ``fraction``
        (mean over iterations of the fraction of entries refined), and ``logvar_min``,
        ``logvar_mean``, ``logvar_max`` of ``s_0`` for the generated (unrefined) chunk.
    """
    batch = actions.shape[0]
    t0 = torch.zeros(batch, device=actions.device, dtype=actions.dtype)
    fraction = torch.zeros(batch, device=actions.device)
    stats: dict[str, torch.Tensor] = {}
    n_iter = steps if math.isfinite(tau) else 0
    for k in range(max(n_iter, 1)):
        v0, s0 = velocity(actions, t0, context)
        if s0 is None:
            raise ValueError("URFlow refinement needs a log-variance head (config.use_urflow).")
        if k == 0:
            # statistics only: no gradient flows into them
            flat = s0.detach().reshape(batch, -1)  # [B, H * A]
            stats = {
                "logvar_min": flat.min(-1).values,
                "logvar_mean": flat.mean(-1),
                "logvar_max": flat.max(-1).values,
            }
        if n_iter == 0:
            break
        mask = s0 > tau
        fraction = fraction + mask.reshape(batch, -1).float().mean(-1)  # [B]
        actions = torch.where(mask, actions - eta * v0, actions)
    stats["fraction"] = fraction / max(n_iter, 1)
    return actions, stats

"""Euler sampling of the flow and URFlow's uncertainty-guided refinement.

Two refinements are selectable by name (:data:`REFINE_METHODS`): ``"paper"`` is Alg. 1
(lines 10-17) as written (:func:`urflow_refine`); ``"renoise"`` (:func:`renoise_refine`)
re-noises the uncertain entries to a small flow time and integrates them back along the flow,
which is consistent with the path ``x_t = (1 - t) a + t z`` (docs/evaluation.md, "Refinement
consistent with the flow").
"""
from __future__ import annotations

import math
from collections.abc import Callable

import torch

__all__ = [
    "REFINE_METHODS", "check_refine_method", "euler_sample", "renoise_refine", "urflow_refine"
]

#: Names of the refinements: Alg. 1 as written, and re-noising along the flow.
REFINE_METHODS = ("paper", "renoise")

VelocityField = Callable[
    [torch.Tensor, torch.Tensor, torch.Tensor], tuple[torch.Tensor, "torch.Tensor | None"]
]


def check_refine_method(name: str) -> str:
    """Returns ``name`` if it is one of :data:`REFINE_METHODS`, else raises naming them.

    Examples:
        >>> check_refine_method("renoise")
        'renoise'
    """
    if name not in REFINE_METHODS:
        raise ValueError(
            f"Unknown refinement method {name!r}; valid: {list(REFINE_METHODS)}."
        )
    return name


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
        ``logvar_mean``, ``logvar_max`` of ``s_0`` for the generated (unrefined) chunk; and
        ``log_variance``, that ``s_0`` itself (``[B, H, A]``, detached).
    """
    def step(k, a, v0, mask):
        return torch.where(mask, a - eta * v0, a)

    return _refine_loop(velocity, actions, context, steps, tau, step)


def _refine_loop(velocity, actions, context, steps, tau, update):
    """The loop both refinements share: ``K`` iterations of ``(v_0, s_0) = f(a, s, t=0)``,
    ``M = {i : s_0,i > tau}``, ``a <- update(k, a, v_0, M)``; the statistics of ``s_0`` of the
    generated chunk and the mean refined fraction (see :func:`urflow_refine`)."""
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
                "log_variance": s0.detach(),
            }
        if n_iter == 0:
            break
        mask = s0 > tau
        fraction = fraction + mask.reshape(batch, -1).float().mean(-1)  # [B]
        actions = update(k, actions, v0, mask)
    stats["fraction"] = fraction / max(n_iter, 1)
    return actions, stats


def renoise_refine(
    velocity: VelocityField,
    actions: torch.Tensor,
    context: torch.Tensor,
    steps: int,
    tau: float,
    noise: torch.Tensor | None,
    time: float = 0.2,
    flow_steps: int = 4,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Refinement along the flow: re-noise the uncertain entries and integrate them back.

    For ``k = 1..K``: ``(_, s_0) = f(a, s, t=0)`` and ``M = {i : s_0,i > tau}`` (the mask of
    Alg. 1, recomputed each iteration, so the two methods refine the same entries of a chunk);
    with fresh noise ``z' = noise[k]``, start at ``x = (1 - t0) a + t0 z'`` (``t0 = time``) and
    take ``flow_steps`` Euler steps of ``f`` from ``t0`` to ``0``; after every step the entries
    outside ``M`` are reset to their own path value ``(1 - t) a + t z'`` (inpainting), so the
    network sees a consistent point of the path; finally ``a_i <- x_i`` for ``i`` in ``M`` only.
    Entries never in ``M`` come back bitwise unchanged. ``tau = inf`` (or ``K = 0``) leaves
    the actions unchanged; one evaluation at ``t = 0`` still reports the log-variance of the
    generated chunk.

    Args:
        velocity: the velocity field (must return a log-variance).
        actions: ``[B, H, A]`` generated chunk (normalized action space).
        context: encoded observation.
        steps: ``K``.
        tau: log-variance threshold.
        noise: ``[K, B, H, A]`` the fresh noise ``z'`` of every iteration (drawn by the caller
            so that per-row generators stay per row); may be ``None`` when nothing is refined
            (``K = 0`` or ``tau = inf``).
        time: the re-noising flow time ``t0`` in ``(0, 1]``.
        flow_steps: Euler steps from ``t0`` back to ``0``.

    Returns:
        ``(refined actions, stats)`` with the statistics of :func:`urflow_refine`:
        ``fraction`` (mean over iterations of the fraction of entries re-noised),
        ``logvar_min``, ``logvar_mean``, ``logvar_max`` of ``s_0`` for the generated chunk and
        ``log_variance``, that ``s_0`` (``[B, H, A]``).

    Examples:
        >>> a_star = torch.tensor([[[0.5, -0.5]]])
        >>> def field(x, t, context):  # the exact field of the data a = a_star (a point mass)
        ...     t = t.clamp_min(1e-6).view(-1, 1, 1)
        ...     return (x - a_star) / t, torch.tensor([[[2.0, -2.0]]]).expand_as(x)
        >>> a = torch.tensor([[[1.5, 0.0]]])  # entry 0 is off and marked uncertain
        >>> out, stats = renoise_refine(field, a, None, 1, 0.9, torch.zeros(1, 1, 1, 2))
        >>> out  # entry 0 returns to the data, entry 1 is kept
        tensor([[[0.5000, 0.0000]]])
        >>> stats["fraction"]
        tensor([0.5000])
    """
    if not 0.0 < time <= 1.0:
        raise ValueError(f"renoise time must be in (0, 1], got {time}.")
    if flow_steps <= 0:
        raise ValueError(f"renoise flow steps must be positive, got {flow_steps}.")
    n_iter = steps if math.isfinite(tau) else 0
    if n_iter and (noise is None or noise.shape[0] < n_iter):
        raise ValueError(f"renoise refinement needs {n_iter} noise chunks ([K, B, H, A]).")
    dt = time / flow_steps

    def step(k, a, _v0, mask):
        z = noise[k]
        x = (1.0 - time) * a + time * z
        for j in range(flow_steps):
            t = torch.full((a.shape[0],), time - j * dt, device=a.device, dtype=a.dtype)
            v, _ = velocity(x, t, context)
            t_next = time - (j + 1) * dt
            # inpainting: the certain entries stay on their own path, only M is generated
            x = torch.where(mask, x - dt * v, (1.0 - t_next) * a + t_next * z)
        return torch.where(mask, x, a)

    return _refine_loop(velocity, actions, context, steps, tau, step)

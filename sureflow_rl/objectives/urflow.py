"""URFlow training objective (Alg. 1, lines 1-8)."""
from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.objectives.common import LossModule

__all__ = ["URFlowLoss"]


class URFlowLoss(LossModule):
    """Flow matching with a heteroscedastic residual term (paper Sec. IV-C, Alg. 1).

    Per sample: ``t ~ U(0, 1)``, ``z ~ N(0, I)``, ``x_t = (1 - t) a + t z``, ``v = z - a``,
    ``(v_hat, s_hat) = f(x_t, s, t)``, ``r = v_hat - v``;
    ``L_FM = mean(r^2)``, ``L_u = mean(r^2 / exp(s) + s)`` with ``s`` clamped to
    ``[-c, c]`` (DESIGN.md §1), ``L = L_FM + lambda_u L_u``. Means run over the valid
    (non-padded, ``action_is_pad == False``) chunk entries. ``a`` is the expert chunk in the
    actor's normalized action space.

    ``lambda_u`` can be warmed up (the authors' code keeps it at 0 for some epochs then ramps
    it): ``lambda_u(step) = 0`` for ``step < warmup_steps``, then linear up to ``lambda_u``
    over ``ramp_steps``. ``step`` is a buffer (saved with the state_dict) counting forward
    calls in training mode; :meth:`set_step` sets it.

    Args:
        actor: the :class:`~sureflow_rl.modules.SUREFlowActor` to train (its parameters are
            used directly, not copied).

    Keyword Args:
        lambda_u: weight of the uncertainty term (0.001 in the paper).
        warmup_steps: steps with ``lambda_u = 0``.
        ramp_steps: steps of the linear ramp after the warm-up.
        logvar_clamp: ``c``; defaults to ``actor.config.logvar_clamp``.
        generator: ``torch.Generator`` for ``t`` and ``z``.

    Returns (forward): a TensorDict with ``loss_flow_matching``, ``loss_uncertainty``
    (already weighted by ``lambda_u``, differentiable) and detached diagnostics
    ``uncertainty_unweighted``, ``lambda_u``, ``logvar_min``, ``logvar_mean``, ``logvar_max``,
    ``residual_norm`` (mean per-chunk L2 norm of ``r``).

    Examples:
        >>> from sureflow_rl.modules import SUREFlowActor, SUREFlowConfig
        >>> cfg = SUREFlowConfig.preset("tiny", cameras=(), use_language=False)
        >>> actor = SUREFlowActor(cfg)
        >>> loss = URFlowLoss(actor)
        >>> data = TensorDict({
        ...     ("observation", "state"): torch.randn(4, 9),
        ...     ("vla_action", "chunk"): torch.rand(4, 10, 7),
        ...     "action_is_pad": torch.zeros(4, 10, dtype=torch.bool),
        ... }, batch_size=[4])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_flow_matching', 'loss_uncertainty']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            action: the expert action chunk ``[B, H, A]``. Defaults to ``("vla_action", "chunk")``.
            action_is_pad: ``[B, H]`` mask of padded chunk entries (``True`` = padded).
                Defaults to ``"action_is_pad"``; a missing entry means no padding.
        """

        action: NestedKey = ("vla_action", "chunk")
        action_is_pad: NestedKey = "action_is_pad"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    out_keys = [
        "loss_flow_matching",
        "loss_uncertainty",
        "uncertainty_unweighted",
        "lambda_u",
        "logvar_min",
        "logvar_mean",
        "logvar_max",
        "residual_norm",
    ]

    def __init__(
        self,
        actor,
        *,
        lambda_u: float = 1e-3,
        warmup_steps: int = 0,
        ramp_steps: int = 0,
        logvar_clamp: float | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        if lambda_u < 0:
            raise ValueError(f"lambda_u must be >= 0, got {lambda_u}.")
        self.actor = actor
        self.lambda_u = float(lambda_u)
        self.warmup_steps = int(warmup_steps)
        self.ramp_steps = int(ramp_steps)
        self.logvar_clamp = float(
            actor.config.logvar_clamp if logvar_clamp is None else logvar_clamp
        )
        self.generator = generator
        self.register_buffer("step", torch.zeros((), dtype=torch.long))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        return [*self.actor.in_keys, self.tensor_keys.action, self.tensor_keys.action_is_pad]

    def set_step(self, step: int) -> None:
        """Sets the optimization step used by the ``lambda_u`` warm-up."""
        self.step.fill_(int(step))

    def lambda_u_at(self, step: int) -> float:
        """``lambda_u`` after the warm-up schedule at ``step``."""
        if step < self.warmup_steps:
            return 0.0
        if self.ramp_steps <= 0:
            return self.lambda_u
        return self.lambda_u * min(1.0, (step - self.warmup_steps + 1) / self.ramp_steps)

    def _expert_chunk(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.actor.config
        key = self.tensor_keys.action
        chunk = tensordict.get(key, None)
        if chunk is None:
            raise KeyError(f"URFlowLoss: missing expert action chunk at {key!r}.")
        expected = (cfg.chunk, cfg.action_dim)
        if chunk.ndim != 3 or tuple(chunk.shape[1:]) != expected:
            raise ValueError(
                f"Expert chunk {key!r} must be [B, {cfg.chunk}, {cfg.action_dim}], got "
                f"{tuple(chunk.shape)}."
            )
        if not torch.isfinite(chunk).all():
            raise ValueError(f"Expert chunk {key!r} contains NaN or inf.")
        pad = tensordict.get(self.tensor_keys.action_is_pad, None)
        if pad is None:
            valid = torch.ones(chunk.shape[:2], dtype=torch.bool, device=chunk.device)
        else:
            if tuple(pad.shape) != tuple(chunk.shape[:2]):
                raise ValueError(
                    f"{self.tensor_keys.action_is_pad!r} must be [B, {cfg.chunk}], got "
                    f"{tuple(pad.shape)}."
                )
            valid = ~pad.bool()
        return chunk, valid

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.ndim != 1:
            raise ValueError(
                f"URFlowLoss expects a 1-D batch of training samples, got batch_size "
                f"{tuple(tensordict.batch_size)}."
            )
        actor = self.actor
        chunk, valid = self._expert_chunk(tensordict)
        actor.validate(tensordict)
        a = actor.action_normalizer.normalize(chunk.float())  # [B, H, A]
        batch = a.shape[0]
        context = actor.encode(tensordict)
        # Alg. 1 lines 2-3: t ~ U(0, 1) per sample, x_t = (1 - t) a + t z, v = z - a.
        t = torch.rand(batch, device=a.device, generator=self.generator)
        z = torch.randn(a.shape, device=a.device, generator=self.generator)
        t_ = t.view(batch, 1, 1)
        x_t = (1 - t_) * a + t_ * z
        target = z - a
        v_hat, s_hat = actor.velocity(x_t, t, context)  # line 4
        residual = v_hat - target  # line 5
        weight = valid.unsqueeze(-1).expand_as(residual).to(residual.dtype)
        denom = weight.sum().clamp_min(1.0)
        sq = residual.pow(2)
        loss_fm = (sq * weight).sum() / denom  # line 6
        step = int(self.step)
        lam = self.lambda_u_at(step)
        if s_hat is not None:
            s = s_hat.clamp(-self.logvar_clamp, self.logvar_clamp)
            loss_u = ((sq * torch.exp(-s) + s) * weight).sum() / denom  # line 7
            s_valid = s_hat.detach()[valid]
            s_stats = (s_valid.min(), s_valid.mean(), s_valid.max())
        else:
            loss_u = torch.zeros((), device=a.device)
            s_stats = (torch.full((), float("nan")),) * 3
        if self.training:
            self.step.add_(1)
        res_norm = (residual.detach() * weight).pow(2).sum((-2, -1)).sqrt().mean()
        return TensorDict(
            {
                "loss_flow_matching": loss_fm,
                "loss_uncertainty": lam * loss_u,  # line 8: L = L_FM + lambda_u L_u
                "uncertainty_unweighted": loss_u.detach(),
                "lambda_u": torch.tensor(lam),
                "logvar_min": s_stats[0],
                "logvar_mean": s_stats[1],
                "logvar_max": s_stats[2],
                "residual_norm": res_norm,
            },
            batch_size=[],
        )

"""URFlow training objective (Alg. 1, lines 1-8)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torchrl.data.vla import ACTION_CHUNK_KEY, ACTION_IS_PAD_KEY, validate_vla_tensordict
from torchrl.objectives.common import LossModule

__all__ = ["URFlowLoss"]

_REDUCTIONS = ("mean", "sum", "none")


class URFlowLoss(LossModule):
    """Flow matching with a heteroscedastic residual term (paper Sec. IV-C, Alg. 1).

    Per sample: ``t ~ U(0, 1)``, ``z ~ N(0, I)``, ``x_t = (1 - t) a + t z``, ``v = z - a``,
    ``(v_hat, s_hat) = f(x_t, s, t)``, ``r = v_hat - v`` (:meth:`flow_residuals`);
    ``L_FM = mean(r^2)``, ``L_u = mean(r^2 / exp(s) + s)`` with ``s`` clamped to
    ``[-c, c]`` (docs/design.md, "Loss"), ``L = L_FM + lambda_u L_u``. Means run over the valid
    (non-padded: ``pad_mask == False``) chunk entries of the whole batch. ``a`` is the expert
    chunk in the actor's normalized action space. The batch may have any shape ``[*B]``.

    As TorchRL's ``BCLoss`` and ``ACTLoss``, the actor is converted to a functional module
    (``convert_to_functional``): its parameters and buffers live in
    :attr:`actor_network_params` (the very tensors of the actor: an optimizer over
    ``actor.parameters()`` or over ``loss.parameters()`` trains the same weights) and
    ``forward`` calls the actor with them. ``torch.nn.parallel.DistributedDataParallel`` can
    wrap the loss module itself (:func:`sureflow_rl.training.distributed.wrap_ddp`).

    ``lambda_u`` can be warmed up (the authors' code keeps it at 0 for some epochs then ramps
    it): ``lambda_u(step) = 0`` for ``step < warmup_steps``, then linear up to ``lambda_u``
    over ``ramp_steps``. ``step`` is a buffer (saved with the state_dict) counting forward
    calls in training mode; :meth:`set_step` sets it. The schedule is evaluated with tensor
    operations on that buffer, so ``forward`` never waits for the device: it compiles with
    ``torch.compile(fullgraph=True)`` when ``generator`` is ``None`` (dynamo cannot trace an
    explicit ``torch.Generator``; with one, the graph breaks at the two draws of ``t`` and
    ``z``). The optional value checks (``check_values``) are the one host synchronization and
    are skipped inside ``torch.compile``.

    Args:
        actor_network: the :class:`~sureflow_rl.modules.SUREFlowActor` to train.

    Keyword Args:
        lambda_u: weight of the uncertainty term (0.001 in the paper).
        warmup_steps: steps with ``lambda_u = 0``.
        ramp_steps: steps of the linear ramp after the warm-up.
        logvar_clamp: ``c``; defaults to ``actor.config.logvar_clamp``.
        generator: ``torch.Generator`` for ``t`` and ``z``.
        reduction: ``"mean"`` (default: over the valid entries), ``"sum"`` (over the valid
            entries) or ``"none"`` (the per-entry terms ``[*B, H, A]``, zero at padded
            entries: the shape of the input batch is kept, as TorchRL's ``_reduce_loss``
            does for masks read from the input).
        check_values: check that the expert chunk and the observation are finite. It costs a
            host synchronization per call, so it is off by default (and never runs inside
            ``torch.compile``); shapes are always checked.

    Returns (forward): a TensorDict with ``loss_flow_matching``, ``loss_uncertainty``
    (already weighted by ``lambda_u``, differentiable) and detached diagnostics
    ``uncertainty_unweighted``, ``lambda_u``, ``logvar_min``, ``logvar_mean``, ``logvar_max``
    (over the valid entries), ``residual_norm`` (mean per-chunk L2 norm of ``r``).

    Examples:
        >>> from sureflow_rl.modules import SUREFlowActor, SUREFlowConfig
        >>> cfg = SUREFlowConfig.preset("tiny", cameras=(), use_language=False)
        >>> actor = SUREFlowActor(cfg)
        >>> loss = URFlowLoss(actor)
        >>> data = TensorDict({
        ...     ("observation", "state"): torch.randn(2, 3, 9),
        ...     ("vla_action", "chunk"): torch.rand(2, 3, 10, 7),
        ...     "action_is_pad": torch.zeros(2, 3, 10, dtype=torch.bool),
        ... }, batch_size=[2, 3])
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_flow_matching', 'loss_uncertainty']
        >>> out["loss_flow_matching"].requires_grad
        True
        >>> loss.flow_residuals(data)["residual"].shape
        torch.Size([2, 3, 10, 7])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (field names follow ``BCLoss``).

        Attributes:
            action: the expert action chunk ``[*B, H, A]``. Defaults to
                ``torchrl.data.vla.ACTION_CHUNK_KEY``.
            pad_mask: ``[*B, H]`` mask of padded chunk entries (``True`` = padded), excluded
                from the loss. Defaults to ``torchrl.data.vla.ACTION_IS_PAD_KEY``; a missing
                entry (or ``None``) means no padding.
        """

        action: NestedKey = ACTION_CHUNK_KEY
        pad_mask: NestedKey | None = ACTION_IS_PAD_KEY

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

    actor_network: torch.nn.Module
    actor_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams

    def __init__(
        self,
        actor_network,
        *,
        lambda_u: float = 1e-3,
        warmup_steps: int = 0,
        ramp_steps: int = 0,
        logvar_clamp: float | None = None,
        generator: torch.Generator | None = None,
        reduction: Literal["mean", "sum", "none"] | None = None,
        check_values: bool = False,
    ) -> None:
        if reduction is None:
            reduction = "mean"
        if reduction not in _REDUCTIONS:
            raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}.")
        if lambda_u < 0:
            raise ValueError(f"lambda_u must be >= 0, got {lambda_u}.")
        super().__init__()
        self._in_keys = None
        self.convert_to_functional(actor_network, "actor_network")
        self.reduction = reduction
        self.check_values = bool(check_values)
        self.lambda_u = float(lambda_u)
        self.warmup_steps = int(warmup_steps)
        self.ramp_steps = int(ramp_steps)
        self.logvar_clamp = float(
            actor_network.config.logvar_clamp if logvar_clamp is None else logvar_clamp
        )
        self.generator = generator
        self.register_buffer("step", torch.zeros((), dtype=torch.long))

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def set_keys(self, **kwargs) -> None:
        super().set_keys(**kwargs)
        self._in_keys = None  # recomputed from the new keys

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            keys = [*self.actor_network.in_keys, self.tensor_keys.action]
            if self.tensor_keys.pad_mask is not None:
                keys.append(self.tensor_keys.pad_mask)
            self._in_keys = list(dict.fromkeys(keys))
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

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

    def _lambda_u(self) -> torch.Tensor:
        """:meth:`lambda_u_at` of the ``step`` buffer, with tensor operations (no host sync).

        Computed in float64 like the Python float of :meth:`lambda_u_at`, so the value cast to
        the loss's dtype is the same.
        """
        step = self.step.to(torch.float64)
        if self.ramp_steps <= 0:
            lam = torch.full_like(step, self.lambda_u)
        else:
            ramp = ((step - self.warmup_steps + 1) / self.ramp_steps).clamp(max=1.0)
            lam = self.lambda_u * ramp
        return torch.where(step < self.warmup_steps, torch.zeros_like(lam), lam)

    def _expert_chunk(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(chunk [*B, H, A], valid [*B, H])``; shapes checked, values only on request."""
        cfg = self.actor_network.config
        key = self.tensor_keys.action
        batch_shape = tuple(tensordict.batch_size)
        chunk = tensordict.get(key, None)
        if chunk is None:
            raise KeyError(f"URFlowLoss: missing expert action chunk at {key!r}.")
        expected = (*batch_shape, cfg.chunk, cfg.action_dim)
        if tuple(chunk.shape) != expected:
            raise ValueError(
                f"Expert chunk {key!r} must be [*B, {cfg.chunk}, {cfg.action_dim}] = "
                f"{list(expected)}, got {tuple(chunk.shape)}."
            )
        if self.check_values and not torch.compiler.is_compiling():
            # TorchRL's schema check: the instruction is present when the actor reads one, the
            # expert chunk is finite (the actor checks its own inputs' keys and values)
            actor_keys = self.actor_network.tensor_keys
            validate_vla_tensordict(
                tensordict,
                instruction_key=actor_keys.instruction,
                action_key=key,
                state_key=actor_keys.state,
                require_instruction=self.actor_network.task_encoder is not None,
                require_perception=False,
                check_finite=True,
            )
        pad_key = self.tensor_keys.pad_mask
        pad = None if pad_key is None else tensordict.get(pad_key, None)
        if pad is None:
            valid = torch.ones(chunk.shape[:-1], dtype=torch.bool, device=chunk.device)
        else:
            if tuple(pad.shape) != (*batch_shape, cfg.chunk):
                raise ValueError(
                    f"{pad_key!r} must be [*B, {cfg.chunk}] = {[*batch_shape, cfg.chunk]}, got "
                    f"{tuple(pad.shape)}."
                )
            valid = ~pad.bool()
        return chunk, valid

    def flow_residuals(
        self, tensordict: TensorDictBase, generator: torch.Generator | None = None
    ) -> TensorDictBase:
        """Alg. 1 lines 2-5 on a batch ``[*B]``: the one place the residuals are computed.

        Draws ``t`` and ``z`` (from ``generator``, default the loss's), calls the actor with
        :attr:`actor_network_params` and returns a TensorDict of batch ``[*B]`` with
        ``"residual"`` ``[*B, H, A]`` (``v_hat - (z - a)``), ``"log_variance"``
        ``[*B, H, A]`` (absent without the log-variance head), ``"valid"`` ``[*B, H]``
        (``True`` = not padded) and ``"t"`` ``[*B]``. The draws are made for the flattened
        batch (row-major), so a ``[*B]`` batch gets the draws of its flattened ``[prod(B)]``
        batch.
        """
        actor = self.actor_network
        cfg = actor.config
        chunk, valid = self._expert_chunk(tensordict)
        actor.validate(tensordict, check_values=self.check_values)
        batch_shape = tensordict.batch_size
        gen = self.generator if generator is None else generator
        with self.actor_network_params.to_module(actor, preserve_module_state=False):
            a = actor.action_normalizer.normalize(chunk.float())
            a = a.reshape(-1, cfg.chunk, cfg.action_dim)  # [*B, H, A] -> [N, H, A]
            n = a.shape[0]
            context = actor.encode(tensordict.reshape(-1))  # [N, C, d]
            # Alg. 1 lines 2-3: t ~ U(0, 1) per sample, x_t = (1 - t) a + t z, v = z - a.
            t = torch.rand(n, device=a.device, generator=gen)
            z = torch.randn(a.shape, device=a.device, generator=gen)
            t_ = t.view(n, 1, 1)
            x_t = (1 - t_) * a + t_ * z
            target = z - a
            v_hat, s_hat = actor.velocity(x_t, t, context)  # line 4
        shape = (*batch_shape, cfg.chunk, cfg.action_dim)
        out = TensorDict(
            {
                "residual": (v_hat - target).reshape(shape),  # line 5
                "valid": valid,
                "t": t.reshape(batch_shape),
            },
            batch_size=batch_shape,
            device=a.device,
        )
        if s_hat is not None:
            out.set("log_variance", s_hat.reshape(shape))
        return out

    def _reduce(self, value: torch.Tensor, mask: torch.Tensor, count: torch.Tensor):
        """``value`` ``[*B, H, A]`` over the valid entries (``mask``), per :attr:`reduction`."""
        # select rather than multiply: a padded entry may hold a non-finite value
        value = torch.where(mask, value, torch.zeros_like(value))
        if self.reduction == "none":
            return value
        total = value.sum()
        return total if self.reduction == "sum" else total / count

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        res = self.flow_residuals(tensordict)
        residual, s_hat = res.get("residual"), res.get("log_variance", None)
        mask = res.get("valid").unsqueeze(-1).expand_as(residual)  # [*B, H] -> [*B, H, A]
        count = mask.sum().clamp_min(1).to(residual.dtype)
        sq = residual.pow(2)
        loss_fm = self._reduce(sq, mask, count)  # line 6
        lam = self._lambda_u().to(residual.dtype)
        if s_hat is not None:
            s = s_hat.clamp(-self.logvar_clamp, self.logvar_clamp)
            loss_u = self._reduce(sq * torch.exp(-s) + s, mask, count)  # line 7
            s_det = s_hat.detach()
            inf = torch.full_like(s_det, float("inf"))
            s_stats = (
                torch.where(mask, s_det, inf).amin(),
                torch.where(mask, s_det, torch.zeros_like(s_det)).sum() / count,
                torch.where(mask, s_det, -inf).amax(),
            )
        else:
            loss_u = torch.zeros_like(loss_fm)
            nan = torch.full((), float("nan"), device=residual.device)
            s_stats = (nan, nan, nan)
        if self.training:
            self.step.add_(1)
        res_det = torch.where(mask, residual.detach(), torch.zeros_like(sq))
        # mean over the [*B] chunks of the L2 norm of each chunk's valid residuals
        res_norm = res_det.pow(2).sum((-2, -1)).sqrt().mean()
        out = TensorDict(
            {
                "loss_flow_matching": loss_fm,
                "loss_uncertainty": lam * loss_u,  # line 8: L = L_FM + lambda_u L_u
                "uncertainty_unweighted": loss_u.detach(),
                "lambda_u": lam,
                "logvar_min": s_stats[0],
                "logvar_mean": s_stats[1],
                "logvar_max": s_stats[2],
                "residual_norm": res_norm,
            },
            batch_size=[],
        )
        self._clear_weakrefs(tensordict, out, "actor_network_params")
        return out

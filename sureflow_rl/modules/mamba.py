"""Mamba-1 mixer and backbone, parameter-compatible with ``mamba_ssm``.

:class:`Mamba` mirrors ``mamba_ssm.modules.mamba_simple.Mamba`` (same constructor, parameter names,
shapes and initialization), and :class:`MambaBackbone` mirrors ``mamba_ssm.models.mixer_seq_simple.
MixerModel`` without the token embedding (its input is already a ``[B, L, d_model]`` sequence), so
``mamba_ssm`` checkpoints load with ``strict=True`` (after dropping ``embedding.weight``).

Written by hand because ``mamba_ssm`` only installs with CUDA (its modules import the CUDA kernels
at import time), while SUREFlow trains and runs on CPU as well; on CUDA with ``mamba_ssm``
installed the scan dispatches to its kernel (see :mod:`sureflow_rl.ops`). The
non-fused path of ``mamba_ssm`` is reproduced (``nn.LayerNorm``/``nn.RMSNorm`` instead of the
Triton fused add+norm, and :func:`~sureflow_rl.ops.causal_conv1d_fn`, which uses
``causal_conv1d`` on CUDA and a fused kernel on CPU), which is numerically the same model.
"""
from __future__ import annotations

import math
from functools import partial

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from sureflow_rl.ops import causal_conv1d_fn_pair, selective_scan_dt_proj_fn

__all__ = ["Mamba", "GatedMLP", "Block", "MambaBackbone"]


class _LinearChunk2(torch.autograd.Function):
    """``F.linear(x, weight, bias).chunk(2, dim=-1)`` whose backward concatenates nothing.

    Why: the backward of ``chunk`` copies both output gradients into a fresh [..., 2 D] tensor
    before ``linear``'s backward (at [64, 15, 1024] that copy was ~3 % of the backbone's training
    step). Here the two halves of the weight gradient are two GEMMs into one buffer and the input
    gradient is ``dx W_x + dz W_z``: the same products, summed in another order.
    """

    @staticmethod
    def forward(ctx, x, weight, bias):
        ctx.save_for_backward(x, weight)
        ctx.has_bias = bias is not None
        return tuple(F.linear(x, weight, bias).chunk(2, dim=-1))

    @staticmethod
    def backward(ctx, d1, d2):
        x, weight = ctx.saved_tensors
        half = weight.shape[0] // 2
        x2 = x.reshape(-1, x.shape[-1])  # [K, d_in]
        d1, d2 = d1.reshape(-1, half), d2.reshape(-1, half)  # [K, D] each
        dx = dw = db = None
        if ctx.needs_input_grad[0]:
            dx = torch.mm(d1, weight[:half]).addmm_(d2, weight[half:]).view(x.shape)
        if ctx.needs_input_grad[1]:
            dw = torch.empty_like(weight)
            torch.mm(d1.t(), x2, out=dw[:half])
            torch.mm(d2.t(), x2, out=dw[half:])
        if ctx.has_bias and ctx.needs_input_grad[2]:
            db = torch.cat([d1.sum(0), d2.sum(0)])
        return dx, dw, db


def _linear_chunk2(x: Tensor, linear: nn.Linear) -> tuple[Tensor, Tensor]:
    """``linear(x).chunk(2, dim=-1)``; through :class:`_LinearChunk2` when it is trained on the
    CPU (without autocast)."""
    if (
        x.device.type == "cpu"
        and torch.is_grad_enabled()
        and not torch.is_autocast_enabled("cpu")
    ):
        return _LinearChunk2.apply(x, linear.weight, linear.bias)
    return linear(x).chunk(2, dim=-1)


class Mamba(nn.Module):
    """One Mamba-1 mixer (selective SSM block), same signature and parameters as mamba_ssm's.

    Args:
        d_model: model width.
        d_state: SSM state size N.
        d_conv: depthwise causal convolution width.
        expand: ``d_inner = expand * d_model``.
        dt_rank: rank of the ``dt`` projection (``"auto"``: ``ceil(d_model / 16)``).
        dt_min, dt_max, dt_init, dt_scale, dt_init_floor: ``dt_proj`` initialization, as mamba_ssm.
        conv_bias: bias in ``conv1d``.
        bias: bias in ``in_proj`` / ``out_proj``.
        use_fast_path: kept for signature compatibility (the fused CUDA ``mamba_inner_fn`` path
            is not used; the scan itself still dispatches to the CUDA kernel when available).
        layer_idx: layer index (kept for compatibility).

    Examples:
        >>> import torch
        >>> m = Mamba(d_model=32, d_state=8)
        >>> m(torch.randn(2, 5, 32)).shape
        torch.Size([2, 5, 32])
    """

    def __init__(
        self,
        d_model: int,
        d_state: int = 16,
        d_conv: int = 4,
        expand: int = 2,
        dt_rank: int | str = "auto",
        dt_min: float = 0.001,
        dt_max: float = 0.1,
        dt_init: str = "random",
        dt_scale: float = 1.0,
        dt_init_floor: float = 1e-4,
        conv_bias: bool = True,
        bias: bool = False,
        use_fast_path: bool = True,
        layer_idx: int | None = None,
        device=None,
        dtype=None,
    ):
        factory_kwargs = {"device": device, "dtype": dtype}
        super().__init__()
        self.d_model = d_model
        self.d_state = d_state
        self.d_conv = d_conv
        self.expand = expand
        self.d_inner = int(self.expand * self.d_model)
        self.dt_rank = math.ceil(self.d_model / 16) if dt_rank == "auto" else dt_rank
        self.use_fast_path = use_fast_path
        self.layer_idx = layer_idx

        self.in_proj = nn.Linear(self.d_model, self.d_inner * 2, bias=bias, **factory_kwargs)
        self.conv1d = nn.Conv1d(
            in_channels=self.d_inner,
            out_channels=self.d_inner,
            bias=conv_bias,
            kernel_size=d_conv,
            groups=self.d_inner,
            padding=d_conv - 1,
            **factory_kwargs,
        )
        self.activation = "silu"
        self.act = nn.SiLU()
        self.x_proj = nn.Linear(
            self.d_inner, self.dt_rank + self.d_state * 2, bias=False, **factory_kwargs
        )
        self.dt_proj = nn.Linear(self.dt_rank, self.d_inner, bias=True, **factory_kwargs)

        # Initialize special dt projection to preserve variance at initialization
        dt_init_std = self.dt_rank**-0.5 * dt_scale
        if dt_init == "constant":
            nn.init.constant_(self.dt_proj.weight, dt_init_std)
        elif dt_init == "random":
            nn.init.uniform_(self.dt_proj.weight, -dt_init_std, dt_init_std)
        else:
            raise ValueError(f"dt_init must be 'constant' or 'random', got {dt_init!r}")

        # Initialize dt bias so that F.softplus(dt_bias) is between dt_min and dt_max
        dt = torch.exp(
            torch.rand(self.d_inner, **factory_kwargs) * (math.log(dt_max) - math.log(dt_min))
            + math.log(dt_min)
        ).clamp(min=dt_init_floor)
        # Inverse of softplus: https://github.com/pytorch/pytorch/issues/72759
        inv_dt = dt + torch.log(-torch.expm1(-dt))
        with torch.no_grad():
            self.dt_proj.bias.copy_(inv_dt)
        # MambaBackbone's _init_weights zeros Linear biases; this one is marked _no_reinit
        self.dt_proj.bias._no_reinit = True

        # S4D real initialization
        A = torch.arange(1, self.d_state + 1, dtype=torch.float32, device=device)
        A = A.repeat(self.d_inner, 1).contiguous()  # (d_inner, d_state)
        self.A_log = nn.Parameter(torch.log(A))  # Keep A_log in fp32
        self.A_log._no_weight_decay = True

        # D "skip" parameter
        self.D = nn.Parameter(torch.ones(self.d_inner, device=device))  # Keep in fp32
        self.D._no_weight_decay = True

        self.out_proj = nn.Linear(self.d_inner, self.d_model, bias=bias, **factory_kwargs)

    def forward(self, hidden_states: Tensor, inference_params=None) -> Tensor:
        """Mix a sequence.

        Args:
            hidden_states: [B, L, d_model].
            inference_params: must be ``None`` (step-wise decoding cache is not supported).

        Returns:
            [B, L, d_model].
        """
        if inference_params is not None:
            raise ValueError("inference_params (decoding cache) is not supported by this Mamba")
        if hidden_states.dim() != 3 or hidden_states.shape[-1] != self.d_model:
            raise ValueError(
                f"hidden_states must be [batch, seqlen, d_model={self.d_model}], "
                f"got shape {tuple(hidden_states.shape)}"
            )
        # in_proj on the token rows; x, z as [B, D, L] views of the [B, L, 2 D] output (the
        # kernels read these strides as they are; the backward needs no [B, L, 2 D] concatenation)
        x, z = _linear_chunk2(hidden_states, self.in_proj)  # (B, L, d_inner) each
        x, z = x.transpose(1, 2), z.transpose(1, 2)  # (B, d_inner, L)
        A = -torch.exp(self.A_log.float())  # (d_inner, d_state)
        # depthwise causal conv + SiLU (fused kernel on CPU / causal_conv1d on CUDA); its output
        # feeds x_proj and the scan, whose two gradients the CPU kernel sums itself
        x_in, x = causal_conv1d_fn_pair(
            x, self.conv1d.weight.squeeze(1), self.conv1d.bias, activation="silu"
        )  # (B, d_inner, L) each
        x_dbl = self.x_proj(x_in.transpose(1, 2))  # (B, L, dt_rank + 2 N)
        dt, B, C = torch.split(x_dbl, [self.dt_rank, self.d_state, self.d_state], dim=-1)
        # delta = dt_proj(dt) without its bias (the scan adds it before the softplus); on the
        # CPU the kernel computes it per channel block
        y = selective_scan_dt_proj_fn(
            x,
            dt,
            self.dt_proj.weight,
            A,
            B.transpose(1, 2),
            C.transpose(1, 2),
            self.D.float(),
            z=z,
            delta_bias=self.dt_proj.bias.float(),
            delta_softplus=True,
        )
        return self.out_proj(y.transpose(1, 2))


class GatedMLP(nn.Module):
    """``mamba_ssm.modules.mlp.GatedMLP``: ``fc2(a * silu(gate))`` with ``[a, gate] = fc1(x)``.

    ``hidden_features`` is rounded up to a multiple of ``multiple_of``, as in mamba_ssm.
    """

    def __init__(
        self,
        in_features: int,
        hidden_features: int | None = None,
        out_features: int | None = None,
        activation=F.silu,
        bias: bool = False,
        multiple_of: int = 128,
        device=None,
        dtype=None,
    ):
        factory_kwargs = {"device": device, "dtype": dtype}
        super().__init__()
        out_features = out_features if out_features is not None else in_features
        hidden_features = (
            hidden_features if hidden_features is not None else int(8 * in_features / 3)
        )
        hidden_features = (hidden_features + multiple_of - 1) // multiple_of * multiple_of
        self.fc1 = nn.Linear(in_features, 2 * hidden_features, bias=bias, **factory_kwargs)
        self.activation = activation
        self.fc2 = nn.Linear(hidden_features, out_features, bias=bias, **factory_kwargs)

    def forward(self, x: Tensor) -> Tensor:
        y, gate = _linear_chunk2(x, self.fc1)
        return self.fc2(y * self.activation(gate))


class Block(nn.Module):
    """``mamba_ssm.modules.block.Block`` (non-fused path).

    Add -> Norm -> Mixer [-> Add -> Norm -> MLP].

    ``forward(hidden_states, residual)`` returns ``(hidden_states, residual)``.
    """

    def __init__(
        self,
        dim: int,
        mixer_cls,
        mlp_cls,
        norm_cls=nn.LayerNorm,
        fused_add_norm: bool = False,
        residual_in_fp32: bool = False,
    ):
        super().__init__()
        if fused_add_norm:
            raise ValueError("fused_add_norm needs mamba_ssm's Triton kernels; use False")
        self.residual_in_fp32 = residual_in_fp32
        self.fused_add_norm = fused_add_norm
        self.norm = norm_cls(dim)
        self.mixer = mixer_cls(dim)
        if mlp_cls is not nn.Identity:
            self.norm2 = norm_cls(dim)
            self.mlp = mlp_cls(dim)
        else:
            self.mlp = None

    def forward(
        self, hidden_states: Tensor, residual: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        residual = (hidden_states + residual) if residual is not None else hidden_states
        hidden_states = self.norm(residual.to(dtype=self.norm.weight.dtype))
        if self.residual_in_fp32:
            residual = residual.to(torch.float32)
        hidden_states = self.mixer(hidden_states)
        if self.mlp is not None:
            residual = hidden_states + residual
            hidden_states = self.norm2(residual.to(dtype=self.norm2.weight.dtype))
            if self.residual_in_fp32:
                residual = residual.to(torch.float32)
            hidden_states = self.mlp(hidden_states)
        return hidden_states, residual


def _init_weights(
    module: nn.Module,
    n_layer: int,
    initializer_range: float = 0.02,
    rescale_prenorm_residual: bool = True,
    n_residuals_per_layer: int = 1,
) -> None:
    """``mamba_ssm.models.mixer_seq_simple._init_weights`` (GPT-2 style residual rescaling)."""
    if isinstance(module, nn.Linear):
        if module.bias is not None and not getattr(module.bias, "_no_reinit", False):
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, std=initializer_range)
    if rescale_prenorm_residual:
        for name, p in module.named_parameters():
            if name in ["out_proj.weight", "fc2.weight"]:
                nn.init.kaiming_uniform_(p, a=math.sqrt(5))
                with torch.no_grad():
                    p /= math.sqrt(n_residuals_per_layer * n_layer)


class MambaBackbone(nn.Module):
    """mamba_ssm's ``MixerModel`` without the token embedding: ``[B, L, d] -> [B, L, d]``.

    ``layers.{i}`` are :class:`Block` (Mamba mixer, optional :class:`GatedMLP` of width
    ``d_intermediate``, pre-norm residual), followed by ``norm_f``. Parameter names match
    ``MixerModel`` so its checkpoints load (minus ``embedding.weight``).

    Args:
        d_model: width.
        n_layer: number of blocks.
        d_intermediate: GatedMLP hidden width (0: no MLP sub-block).
        ssm_cfg: extra :class:`Mamba` kwargs (e.g. ``{"d_state": 64}``); ``"layer"`` may only be
            ``"Mamba1"``.
        norm_epsilon: norm epsilon.
        rms_norm: RMSNorm instead of LayerNorm.
        residual_in_fp32: keep the residual stream in float32.
        initializer_cfg: kwargs of ``_init_weights``.

    Examples:
        >>> import torch
        >>> net = MambaBackbone(d_model=32, n_layer=2, d_intermediate=64, ssm_cfg={"d_state": 8})
        >>> net(torch.randn(2, 5, 32)).shape
        torch.Size([2, 5, 32])
    """

    def __init__(
        self,
        d_model: int,
        n_layer: int,
        d_intermediate: int = 0,
        ssm_cfg: dict | None = None,
        norm_epsilon: float = 1e-5,
        rms_norm: bool = False,
        residual_in_fp32: bool = True,
        initializer_cfg: dict | None = None,
        device=None,
        dtype=None,
    ):
        factory_kwargs = {"device": device, "dtype": dtype}
        super().__init__()
        self.d_model = d_model
        self.residual_in_fp32 = residual_in_fp32
        ssm_cfg = dict(ssm_cfg) if ssm_cfg is not None else {}
        layer = ssm_cfg.pop("layer", "Mamba1")
        if layer != "Mamba1":
            raise ValueError(f"ssm_cfg['layer'] must be 'Mamba1', got {layer!r}")
        norm_cls = partial(
            nn.LayerNorm if not rms_norm else nn.RMSNorm, eps=norm_epsilon, **factory_kwargs
        )
        if d_intermediate == 0:
            mlp_cls = nn.Identity
        else:
            mlp_cls = partial(
                GatedMLP, hidden_features=d_intermediate, out_features=d_model, **factory_kwargs
            )
        layers = []
        for i in range(n_layer):
            block = Block(
                d_model,
                partial(Mamba, layer_idx=i, **ssm_cfg, **factory_kwargs),
                mlp_cls,
                norm_cls=norm_cls,
                residual_in_fp32=residual_in_fp32,
            )
            block.layer_idx = i
            layers.append(block)
        self.layers = nn.ModuleList(layers)
        self.norm_f = (nn.LayerNorm if not rms_norm else nn.RMSNorm)(
            d_model, eps=norm_epsilon, **factory_kwargs
        )
        self.apply(
            partial(
                _init_weights,
                n_layer=n_layer,
                **(initializer_cfg if initializer_cfg is not None else {}),
                n_residuals_per_layer=1 if d_intermediate == 0 else 2,
            )
        )

    def forward(self, hidden_states: Tensor) -> Tensor:
        """[B, L, d_model] -> [B, L, d_model]."""
        if hidden_states.dim() != 3 or hidden_states.shape[-1] != self.d_model:
            raise ValueError(
                f"hidden_states must be [batch, seqlen, d_model={self.d_model}], "
                f"got shape {tuple(hidden_states.shape)}"
            )
        residual = None
        for layer in self.layers:
            hidden_states, residual = layer(hidden_states, residual)
        residual = (hidden_states + residual) if residual is not None else hidden_states
        return self.norm_f(residual.to(dtype=self.norm_f.weight.dtype))

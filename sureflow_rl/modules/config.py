"""Configuration of the SUREFlow network (paper Sec. IV; defaults: docs/design.md)."""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from .sampling import check_refine_method

__all__ = ["LOGVAR_HEADS", "SUREFlowConfig"]

#: What the log-variance head reads: the decoded features (the paper) or the detached velocity
#: through a frozen linear map (the authors' public code; an ablation).
LOGVAR_HEADS = ("features", "authors")


@dataclass
class SUREFlowConfig:
    """Hyper-parameters of :class:`~sureflow_rl.modules.SUREFlowNetwork` and its sampler.

    Defaults are the paper's sizes (``SUREFlowConfig.preset("paper")``). Switches turn the
    components studied in the paper's ablations (Table III) on and off.

    Args:
        action_dim: size of one action (7 on LIBERO: 6-DoF delta pose + gripper).
        chunk: number of actions predicted at once (the 10 MGAD queries / action tokens).
        state_dim: size of the proprioceptive vector (LIBERO joint 7 + gripper 2).
        d_model: shared token width ``d`` (256).
        image_size: side of the square camera images the encoders are built for.
        cameras: which camera views are encoded, in token order (agent view first).
        encoder_base_width: ResNet-18 base width (64 = the standard ResNet-18).
        random_shift_pad: DrQ-style random shift augmentation padding (0 = off).
        task_embedding_dim: width of the (frozen or learned) task embedding before its
            linear projection to ``d_model`` (512 for CLIP ViT-B/32 text features).
        n_layers: number of Mamba blocks ``L``.
        d_state, d_conv, expand: Mamba-1 mixer sizes.
        d_intermediate: hidden width of the gated MLP in each block (0 = no MLP).
        mgad_heads, mgad_ffn, mgad_layers, mgad_dropout: MGAD decoder sizes.
        time_frequencies: size of the sinusoidal flow-time features fed to the time MLP.
        time_scale: flow time is multiplied by this before the sinusoidal features.
        use_fcm, use_mgad, use_urflow, use_proprio, use_language: component switches.
        flow_steps: Euler integration steps at inference.
        refine_steps: URFlow refinement iterations ``K``.
        refine_tau: log-variance threshold ``tau`` of Alg. 1 (an action entry is refined where
            the predicted log-variance ``s_0`` exceeds it). The same name everywhere: the
            sampler (``SUREFlowActor.set_sampling(refine_tau=...)``), the evaluation sweep
            (``sweep.refine_tau``) and the saved policy's ``sampling`` entry.
        refine_eta: refinement step size ``eta`` of Alg. 1; ``None`` means ``0.5 / K``
            (authors' code). Named ``refine_eta`` in the sampler and the saved policy too.
        refine_method: which refinement runs: ``"paper"`` (Alg. 1 as written, the default) or
            ``"renoise"`` (re-noise the uncertain entries to ``renoise_time`` and integrate
            them back along the flow; docs/evaluation.md, "Refinement consistent with the
            flow").
        renoise_time: the flow time ``t0`` in ``(0, 1]`` the ``"renoise"`` method re-noises to.
        renoise_steps: Euler steps of the ``"renoise"`` method from ``t0`` back to ``0``.
        logvar_clamp: the predicted log-variance is clamped to ``[-c, c]`` in the loss.
        logvar_head: what the log-variance head ``f_s`` reads (:data:`LOGVAR_HEADS`):
            ``"features"`` (the paper: a linear head on the decoded action features, trained by
            the uncertainty loss) or ``"authors"`` (the authors' public code, an ablation: a
            ``Linear(action_dim, action_dim)`` on the detached velocity whose parameters are
            frozen, so it keeps its random initialization; see
            :class:`~sureflow_rl.modules.heads.URFlowHeads`).
    """

    action_dim: int = 7
    chunk: int = 10
    state_dim: int = 9
    d_model: int = 256
    image_size: int = 128
    cameras: tuple[str, ...] = ("image", "wrist_image")
    encoder_base_width: int = 64
    random_shift_pad: int = 0
    task_embedding_dim: int = 512
    n_layers: int = 5
    d_state: int = 64
    d_conv: int = 4
    expand: int = 2
    d_intermediate: int = 256
    mgad_heads: int = 4
    mgad_ffn: int = 512
    mgad_layers: int = 1
    mgad_dropout: float = 0.0
    time_frequencies: int = 256
    time_scale: float = 1000.0
    use_fcm: bool = True
    use_mgad: bool = True
    use_urflow: bool = True
    use_proprio: bool = True
    use_language: bool = True
    flow_steps: int = 70
    refine_steps: int = 3
    refine_tau: float = 0.9
    refine_eta: float | None = None
    refine_method: str = "paper"
    renoise_time: float = 0.2
    renoise_steps: int = 4
    logvar_clamp: float = 8.0
    logvar_head: str = "features"
    extra: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        for name in ("action_dim", "chunk", "d_model", "n_layers", "flow_steps"):
            value = getattr(self, name)
            if not isinstance(value, int) or value <= 0:
                raise ValueError(f"SUREFlowConfig.{name} must be a positive int, got {value!r}.")
        if self.use_proprio and self.state_dim <= 0:
            raise ValueError("SUREFlowConfig.state_dim must be positive when use_proprio=True.")
        if self.image_size < 32 and self.cameras:
            raise ValueError(f"SUREFlowConfig.image_size must be >= 32, got {self.image_size}.")
        if self.d_model % self.mgad_heads:
            raise ValueError(
                f"d_model={self.d_model} must be divisible by mgad_heads={self.mgad_heads}."
            )
        if self.refine_steps < 0:
            raise ValueError(f"refine_steps must be >= 0, got {self.refine_steps}.")
        check_refine_method(self.refine_method)
        if self.logvar_head not in LOGVAR_HEADS:
            raise ValueError(
                f"SUREFlowConfig.logvar_head={self.logvar_head!r}; valid: {list(LOGVAR_HEADS)}."
            )
        if not 0.0 < self.renoise_time <= 1.0:
            raise ValueError(f"renoise_time must be in (0, 1], got {self.renoise_time}.")
        if not isinstance(self.renoise_steps, int) or self.renoise_steps <= 0:
            raise ValueError(f"renoise_steps must be a positive int, got {self.renoise_steps!r}.")
        if not self.cameras and not self.use_proprio and not self.use_language:
            raise ValueError("SUREFlowConfig needs at least one of cameras, proprio or language.")

    @property
    def eta(self) -> float:
        """The refinement step size (``0.5 / K`` unless given)."""
        if self.refine_eta is not None:
            return float(self.refine_eta)
        return 0.5 / max(self.refine_steps, 1)

    @property
    def num_context_tokens(self) -> int:
        """Number of observation tokens [e, z1, z2, zs] (the time token is extra)."""
        return int(self.use_language) + len(self.cameras) + int(self.use_proprio)

    @property
    def num_tokens(self) -> int:
        """Length of the token sequence [phi(t), e, z1, z2, zs, x_t(1..H)]."""
        return 1 + self.num_context_tokens + self.chunk

    def replace(self, **changes: Any) -> SUREFlowConfig:
        """Returns a copy with some fields changed (validated again)."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """A JSON/YAML-serializable dict (tuples become lists)."""
        out = dataclasses.asdict(self)
        out["cameras"] = list(self.cameras)
        if math.isinf(out["refine_tau"]):
            out["refine_tau"] = "inf"
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SUREFlowConfig:
        """Inverse of :meth:`to_dict`; unknown fields raise a ``ValueError`` naming them.

        Missing fields take their defaults (a dict without ``refine_method`` loads as
        ``"paper"``).

        Examples:
            >>> old = SUREFlowConfig.preset("tiny").to_dict()
            >>> del old["refine_method"]
            >>> SUREFlowConfig.from_dict(old).refine_method
            'paper'
        """
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"Unknown SUREFlowConfig fields: {unknown}. Valid: {sorted(names)}.")
        data = dict(data)
        if "cameras" in data:
            data["cameras"] = tuple(data["cameras"])
        if isinstance(data.get("refine_tau"), str):
            data["refine_tau"] = float(data["refine_tau"])
        return cls(**data)

    @classmethod
    def preset(cls, name: str, **overrides: Any) -> SUREFlowConfig:
        """Named configurations.

        - ``"paper"``: the paper's sizes (docs/design.md): d=256, 5 Mamba layers (d_state 64,
          intermediate 256), full-width ResNet-18-GN per view at 128x128, MGAD 4x64 heads with
          FFN 512, action_dim 7, chunk 10, 70 Euler steps, K=3, tau=0.9, CLIP-width task
          embedding (512).
        - ``"cpu"``: the main job's CPU preset: half-width ResNet-18-GN at 64x64, d=128,
          3 Mamba layers (d_state 16), 10 Euler steps; trains in minutes on 2 cores.
        - ``"tiny"``: for tests: 32x32 images, width-16 encoders, d=32, 2 layers.

        Args:
            name: one of ``"paper"``, ``"cpu"``, ``"tiny"``.
            **overrides: fields to change after the preset is applied.

        Examples:
            >>> cfg = SUREFlowConfig.preset("tiny", action_dim=4)
            >>> cfg.num_tokens
            15
        """
        presets: dict[str, dict[str, Any]] = {
            "paper": {},
            "cpu": dict(
                d_model=128,
                image_size=64,
                encoder_base_width=32,
                task_embedding_dim=128,
                n_layers=3,
                d_state=16,
                d_intermediate=256,
                mgad_heads=4,
                mgad_ffn=256,
                flow_steps=10,
            ),
            "tiny": dict(
                d_model=32,
                image_size=32,
                encoder_base_width=16,
                task_embedding_dim=16,
                n_layers=2,
                d_state=8,
                d_intermediate=32,
                mgad_heads=2,
                mgad_ffn=64,
                flow_steps=4,
                time_frequencies=32,
            ),
        }
        if name not in presets:
            raise ValueError(f"Unknown SUREFlowConfig preset {name!r}; valid: {sorted(presets)}.")
        fields_ = {**presets[name], **overrides}
        return cls(**fields_)

"""SUREFlowActor: the TensorDict policy that samples action chunks (Euler + URFlow refinement)."""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from torch import nn
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.nn.probabilistic import InteractionType, interaction_type
from tensordict.utils import NestedKey, unravel_key

from .config import SUREFlowConfig
from .network import SUREFlowNetwork
from .normalization import Normalizer
from .sampling import euler_sample, urflow_refine

__all__ = ["SUREFlowActor"]

_PREFIX = "_sureflow"


def _run_plan(plan, x_t: torch.Tensor, t: torch.Tensor, context: torch.Tensor):
    """Runs ``[(module, in_keys, out_keys)]`` stages on tensors; ``(velocity, log_variance)``."""
    vals = {_k("x_t"): x_t, _k("t"): t, _k("context"): context}
    for module, in_keys, out_keys in plan:
        out = module(*(vals[k] for k in in_keys))
        vals.update(zip(out_keys, out if isinstance(out, tuple) else (out,)))
    return vals[_k("velocity")], vals.get(_k("log_variance"))


def _k(*names: str) -> tuple[str, ...]:
    return (_PREFIX, *names)


def _draws_noise() -> bool:
    """Whether the current interaction type samples ``z`` (RANDOM) or starts from ``z = 0``."""
    mode = interaction_type()
    return mode not in (InteractionType.DETERMINISTIC, InteractionType.MODE, InteractionType.MEAN)


class SUREFlowActor(TensorDictModuleBase):
    """SUREFlow policy as a TorchRL actor.

    Reads the observation (DESIGN.md §2 keys, all configurable), encodes it once
    (:attr:`observation_encoder`, a ``TensorDictSequential`` of one ``TensorDictModule`` per
    encoder), integrates ``N`` Euler steps of the velocity field (:attr:`velocity_field`, a
    ``TensorDictSequential`` tokenizer -> backbone -> MGAD -> heads) from ``t=1`` (noise) to
    ``t=0``, applies the uncertainty-guided refinement of Alg. 1 and un-normalizes. Writes
    the chunk at ``chunk_key`` (``[*B, H, action_dim]``), its first action at ``action_key``
    and refinement statistics under ``stats_key`` (``fraction``: fraction of chunk entries
    refined, averaged over the K iterations; ``logvar_min/mean/max`` of the predicted
    log-variance of the generated chunk at ``t=0``).

    Noise follows :func:`tensordict.nn.interaction_type`: ``RANDOM`` (default) draws
    ``z ~ N(0, I)`` (from ``generator`` when given: the same seed gives a bit-identical
    chunk); ``DETERMINISTIC``/``MODE``/``MEAN`` start from ``z = 0`` as TorchRL's
    ``DiffusionActor`` does. ``forward`` runs under ``torch.no_grad()`` (training goes through
    :meth:`encode` and :meth:`velocity`, as :class:`~sureflow_rl.objectives.URFlowLoss` does).

    Per-row noise (:meth:`seed_noise`): row ``i`` of a batch can draw its noise from its own
    generator, so that the chunks of one episode do not depend on which other episodes share its
    batch -- nor on which rows a ``MultiStepActorWrapper`` passes on (it calls the actor on the
    rows that re-plan only). The optional integer entry at ``noise_row_key`` (``[*B]``) tells
    which generator each row uses; it travels with the rows through the wrapper's filtering.
    This is the protocol :func:`~sureflow_rl.collectors.evaluation.evaluate` uses.

    Works inside TorchRL as is: ``MultiStepActorWrapper(actor, n_steps=config.chunk)`` over a
    batched env with ``InitTracker``.

    Args:
        config: the network configuration.
        network: a :class:`SUREFlowNetwork` (built from ``config`` if omitted).
        task_encoder: a :class:`~sureflow_rl.modules.language.TaskEncoder` mapping the
            instructions to ``[B, task_embedding_dim]`` (required when ``use_language``).

    Keyword Args:
        image_keys: camera name -> observation key (default ``("observation", <camera>)``).
        state_key: proprio key. Defaults to ``("observation", "state")``.
        instruction_key: language key. Defaults to ``"language_instruction"``.
        chunk_key: output chunk key. Defaults to ``("vla_action", "chunk")``.
        action_key: output first-action key. Defaults to ``"action"``.
        stats_key: output refinement-statistics prefix. Defaults to ``"refinement"``.
        action_normalization: ``"minmax"`` (default), ``"meanstd"`` or ``"identity"``.
        state_normalization: ``"meanstd"`` (default), ``"minmax"`` or ``"identity"``.
        backbone: a ``TensorDictModuleBase`` replacing the Mamba backbone in the velocity
            field (it must read ``backbone_in_key`` and write ``backbone_out_key``).
        generator: default ``torch.Generator`` for the initial noise.
        noise_row_key: optional input entry (integer, ``[*B]``) naming the per-row generator of
            each row (:meth:`seed_noise`). Defaults to ``"noise_row"``.

    Examples:
        >>> from sureflow_rl.modules import SUREFlowConfig, SUREFlowActor, LearnedTaskEncoder
        >>> cfg = SUREFlowConfig.preset("tiny")
        >>> actor = SUREFlowActor(cfg, task_encoder=LearnedTaskEncoder(["lift"], 16)).eval()
        >>> td = TensorDict({
        ...     ("observation", "image"): torch.zeros(2, 3, 32, 32, dtype=torch.uint8),
        ...     ("observation", "wrist_image"): torch.zeros(2, 3, 32, 32, dtype=torch.uint8),
        ...     ("observation", "state"): torch.zeros(2, 9),
        ...     "language_instruction": ["lift", "lift"],
        ... }, batch_size=[2])
        >>> actor(td)["vla_action", "chunk"].shape
        torch.Size([2, 10, 7])
    """

    backbone_in_key: NestedKey = _k("tokens")
    backbone_out_key: NestedKey = _k("hidden")

    def __init__(
        self,
        config: SUREFlowConfig,
        network: SUREFlowNetwork | None = None,
        task_encoder: torch.nn.Module | None = None,
        *,
        image_keys: Mapping[str, NestedKey] | None = None,
        state_key: NestedKey = ("observation", "state"),
        instruction_key: NestedKey = "language_instruction",
        chunk_key: NestedKey = ("vla_action", "chunk"),
        action_key: NestedKey = "action",
        stats_key: NestedKey = "refinement",
        action_normalization: str = "minmax",
        state_normalization: str = "meanstd",
        backbone: TensorDictModuleBase | None = None,
        generator: torch.Generator | None = None,
        noise_row_key: NestedKey = "noise_row",
    ) -> None:
        super().__init__()
        self.config = config
        self.network = network if network is not None else SUREFlowNetwork(config)
        if self.network.config is not config and self.network.config != config:
            raise ValueError("network.config differs from the config given to SUREFlowActor.")
        if config.use_language and task_encoder is None:
            raise ValueError(
                "config.use_language=True needs a task_encoder (e.g. LearnedTaskEncoder(tasks, "
                "dim), PrecomputedTaskEncoder.from_file(path) or CLIPTextEncoder())."
            )
        if config.use_language:
            emb_dim = getattr(task_encoder, "embedding_dim", None)
            if emb_dim is not None and emb_dim != config.task_embedding_dim:
                raise ValueError(
                    f"task_encoder.embedding_dim={emb_dim} but config.task_embedding_dim="
                    f"{config.task_embedding_dim}."
                )
        self.task_encoder = task_encoder if config.use_language else None
        if image_keys is None:
            image_keys = {cam: ("observation", cam) for cam in config.cameras}
        missing = [cam for cam in config.cameras if cam not in image_keys]
        if missing:
            raise ValueError(
                f"image_keys lacks cameras {missing}; config.cameras={config.cameras}."
            )
        self.image_keys = {cam: unravel_key(image_keys[cam]) for cam in config.cameras}
        self.state_key = unravel_key(state_key)
        self.instruction_key = unravel_key(instruction_key)
        self.chunk_key = unravel_key(chunk_key)
        self.action_key = unravel_key(action_key)
        self.stats_key = unravel_key(stats_key)
        self.action_normalizer = Normalizer(config.action_dim, action_normalization, name="action")
        self.state_normalizer = (
            Normalizer(config.state_dim, state_normalization, name=str(self.state_key))
            if config.use_proprio
            else None
        )
        self.generator = generator
        self.noise_row_key = unravel_key(noise_row_key)
        # seed_noise: one seed per row, and its generator (made on the first draw, on the
        # device of that draw); None: no per-row generators
        self._row_seeds: list[int] | None = None
        self._row_generators: list[torch.Generator | None] | None = None
        # Sampling settings (sweepable at evaluation without rebuilding the actor).
        self.flow_steps = config.flow_steps
        self.refine_steps = config.refine_steps if config.use_urflow else 0
        self.refine_tau = config.refine_tau
        self.refine_eta = config.refine_eta
        self.observation_encoder = self._build_observation_encoder()
        self.velocity_field = self._build_velocity_field(backbone)
        self._stats_sum: dict[str, float] = {}
        self._stats_count = 0

    # ------------------------------------------------------------------ composition
    def _build_observation_encoder(self) -> TensorDictSequential:
        net = self.network
        modules: list[TensorDictModuleBase] = []
        token_keys: list[NestedKey] = []
        if self.task_encoder is not None:
            modules.append(
                TensorDictModule(
                    self.task_encoder,
                    in_keys=[self.instruction_key],
                    out_keys=[_k("task_embedding")],
                )
            )
            modules.append(
                TensorDictModule(
                    net.task_projection,
                    in_keys=[_k("task_embedding")],
                    out_keys=[_k("token", "task")],
                )
            )
            token_keys.append(_k("token", "task"))
        for cam, key in self.image_keys.items():
            modules.append(
                TensorDictModule(
                    net.image_encoders[cam], in_keys=[key], out_keys=[_k("token", cam)]
                )
            )
            token_keys.append(_k("token", cam))
        if self.state_normalizer is not None:
            modules.append(
                TensorDictModule(
                    self.state_normalizer, in_keys=[self.state_key], out_keys=[_k("state")]
                )
            )
            modules.append(
                TensorDictModule(
                    net.state_encoder, in_keys=[_k("state")], out_keys=[_k("token", "state")]
                )
            )
            token_keys.append(_k("token", "state"))
        modules.append(
            TensorDictModule(net.context_stack, in_keys=token_keys, out_keys=[_k("context")])
        )
        return TensorDictSequential(*modules)

    def _build_velocity_field(self, backbone: TensorDictModuleBase | None) -> TensorDictSequential:
        net = self.network
        if backbone is None:
            backbone = TensorDictModule(
                net.backbone, in_keys=[self.backbone_in_key], out_keys=[self.backbone_out_key]
            )
        heads_out = [_k("velocity"), _k("log_variance") if self.config.use_urflow else "_"]
        return TensorDictSequential(
            TensorDictModule(
                net.flow_tokenizer,
                in_keys=[_k("x_t"), _k("t"), _k("context")],
                out_keys=[self.backbone_in_key, _k("time_embedding")],
            ),
            backbone,
            TensorDictModule(
                net.action_decoder,
                in_keys=[self.backbone_out_key, _k("time_embedding")],
                out_keys=[_k("decoded")],
            ),
            TensorDictModule(net.heads, in_keys=[_k("decoded")], out_keys=heads_out),
        )

    # ------------------------------------------------------------------ keys
    @property
    def in_keys(self) -> list[NestedKey]:
        keys: list[NestedKey] = list(self.image_keys.values())
        if self.state_normalizer is not None:
            keys.append(self.state_key)
        if self.task_encoder is not None:
            keys.append(self.instruction_key)
        return keys

    @property
    def out_keys(self) -> list[NestedKey]:
        stats = [
            unravel_key((self.stats_key, name))
            for name in ("fraction", "logvar_min", "logvar_mean", "logvar_max")
        ]
        return [self.chunk_key, self.action_key, *stats]

    # ------------------------------------------------------------------ validation
    def validate(self, tensordict: TensorDictBase) -> None:
        """Raises a ``KeyError``/``ValueError`` naming the offending key on bad input."""
        present = None
        for key in self.in_keys:
            if key not in tensordict.keys(include_nested=True):
                present = present or sorted(map(str, tensordict.keys(True, True)))
                raise KeyError(
                    f"SUREFlowActor: missing input key {key!r}; present keys: {present}."
                )
        size = self.config.image_size
        for cam, key in self.image_keys.items():
            img = tensordict.get(key)
            if not (img.dtype == torch.uint8 or img.is_floating_point()):
                raise ValueError(
                    f"Image {key!r} must be uint8 or floating point, got dtype {img.dtype}."
                )
            expected = (3, size, size)
            if img.ndim < 3 or tuple(img.shape[-3:]) != expected:
                raise ValueError(
                    f"Image {key!r} must have shape [*B, 3, {size}, {size}] (channel-first, the "
                    f"policy's resolution), got {tuple(img.shape)}."
                )
            if img.is_floating_point() and not torch.isfinite(img).all():
                raise ValueError(f"Image {key!r} contains NaN or inf.")
        if self.state_normalizer is not None:
            state = tensordict.get(self.state_key)
            if state.shape[-1] != self.config.state_dim:
                raise ValueError(
                    f"State {self.state_key!r} must have last dimension {self.config.state_dim}, "
                    f"got shape {tuple(state.shape)}."
                )
            if not torch.isfinite(state).all():
                raise ValueError(f"State {self.state_key!r} contains NaN or inf.")

    # ------------------------------------------------------------------ building blocks
    def encode(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Context tokens ``[B, C, d]`` of a flat (1-D batch) observation tensordict."""
        td = tensordict.select(*self.in_keys, strict=False).copy()
        return self.observation_encoder(td).get(_k("context"))

    def velocity(
        self, x_t: torch.Tensor, t: torch.Tensor, context: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """One evaluation of the velocity field (:attr:`velocity_field`).

        When every stage of :attr:`velocity_field` is a plain ``TensorDictModule`` and no
        TensorDict-level hook is registered (the default composition, also with a replaced
        backbone of that kind; hooks on the wrapped ``nn.Module``s still run), the wrapped
        modules are called on tensors in the same order with the same keys: the result is the
        same as running the ``TensorDictSequential`` (tested), without building a TensorDict
        and writing every output through ``TensorDict.from_any`` on each of the 70+ sampler
        steps (measured ~15 % of a batch-1 step). Any other stage runs the TensorDict path.
        """
        batch = x_t.shape[0]
        if t.ndim == 0:
            t = t.expand(batch)
        plan = self._tensor_plan()
        if plan is not None:
            compiled = self.__dict__.get("_compiled_velocity")
            if compiled is not None and compiled[0] is plan:
                return compiled[1](x_t, t, context)
            return _run_plan(plan, x_t, t, context)
        td = TensorDict(
            {_k("x_t"): x_t, _k("t"): t, _k("context"): context},
            batch_size=[batch],
            device=x_t.device,
        )
        td = self.velocity_field(td)
        return td.get(_k("velocity")), td.get(_k("log_variance"), None)

    @property
    def velocity_compiled(self) -> bool:
        """Whether :meth:`compile_velocity` was called (and its compiled path still applies)."""
        compiled = self.__dict__.get("_compiled_velocity")
        return compiled is not None and compiled[0] is self._tensor_plan()

    def compile_velocity(self, **compile_kwargs) -> None:
        """Compiles the velocity field's tensor path with ``torch.compile`` (in place).

        The four stages (tokenizer, backbone, decoder, heads) become one graph; on CPU the fused
        scan and convolution are custom ops inside it (``fullgraph=True`` works, the default).
        The first call after this compiles (seconds to a minute; inductor caches the result on
        disk for later processes). Replacing :attr:`velocity_field` or registering a TensorDict
        hook afterwards falls back to the eager paths; the choice of scan backend is frozen into
        the compiled graph.

        Args:
            **compile_kwargs: passed to ``torch.compile`` (e.g. ``mode="reduce-overhead"`` on
                CUDA).

        Raises:
            ValueError: when a stage is not a plain ``TensorDictModule`` (nothing to compile
                on tensors; compile the TensorDict modules yourself).
        """
        plan = self._tensor_plan()
        if plan is None:
            raise ValueError(
                "compile_velocity needs every stage of velocity_field to be a plain "
                "TensorDictModule without TensorDict hooks."
            )
        kwargs = {"fullgraph": True, **compile_kwargs}

        def run(x_t, t, context):
            return _run_plan(plan, x_t, t, context)

        self.__dict__["_compiled_velocity"] = (plan, torch.compile(run, **kwargs))

    def _tensor_plan(self) -> list[tuple[nn.Module, list, list]] | None:
        """``[(module, in_keys, out_keys)]`` of :attr:`velocity_field`, or ``None`` (velocity)."""
        field = self.velocity_field
        stages = list(field.module) if type(field) is TensorDictSequential else None
        # hooks can be registered at any time: checked on every call (a few dict lookups)
        hooked = stages is None or any(
            m._forward_hooks or m._forward_pre_hooks or field._forward_hooks
            or field._forward_pre_hooks for m in stages
        )
        key = (id(field), tuple(id(m) for m in stages or ()), hooked)
        cached = self.__dict__.get("_plan_cache")
        if cached is not None and cached[0] == key:
            return cached[1]
        plan = None
        if not hooked and all(type(m) is TensorDictModule for m in stages):
            plan = [(m.module, list(m.in_keys), list(m.out_keys)) for m in stages]
        self.__dict__["_plan_cache"] = (key, plan)
        return plan

    def initial_noise(
        self,
        batch: int,
        device: torch.device,
        generator: torch.Generator | None = None,
        *,
        rows: Sequence[int] | None = None,
    ) -> torch.Tensor:
        """``z`` at ``t = 1``: Gaussian in RANDOM mode, zeros in deterministic modes.

        Args:
            batch: number of chunks.
            device: device of the noise.
            generator: draws all ``batch`` chunks at once (default: :attr:`generator`; ``None``
                there too: torch's global RNG).
            rows: per-row generators instead (:meth:`seed_noise`): chunk ``b`` is drawn from
                the generator of row ``rows[b]``, which advances by one chunk.
        """
        shape = (batch, self.config.chunk, self.config.action_dim)
        if not _draws_noise():
            return torch.zeros(shape, device=device)
        if rows is not None:
            if len(rows) != batch:
                raise ValueError(f"initial_noise: {len(rows)} rows for a batch of {batch}.")
            noise = torch.empty(shape, device=device)
            for b, row in enumerate(rows):
                noise[b] = torch.randn(
                    shape[1:], device=device, generator=self._row_generator(row, device)
                )
            return noise
        generator = generator if generator is not None else self.generator
        return torch.randn(shape, device=device, generator=generator)

    def seed_noise(self, seeds: Sequence[int] | None) -> SUREFlowActor:
        """Gives every batch row its own noise generator, row ``i`` seeded ``seeds[i]``.

        Until the next call, a forward call without an explicit ``generator`` / ``noise``
        draws the chunk of each row from that row's generator, which advances only when that
        row's chunk is drawn: the chunks of a row depend on its seed and on how many chunks it
        drew, never on the other rows of the batch. A row's generator is named by the input
        entry at :attr:`noise_row_key` (integer ``[*B]``); without that entry the batch must have
        exactly ``len(seeds)`` rows, row ``i`` using generator ``i``. Deterministic interaction
        modes still start from ``z = 0``. ``seed_noise(None)`` removes the per-row generators
        (back to :attr:`generator`).

        Args:
            seeds: one seed per row (e.g. per evaluation episode), or ``None``.

        Returns:
            ``self``.

        Examples:
            >>> cfg = SUREFlowConfig.preset("tiny", use_language=False)
            >>> actor = SUREFlowActor(cfg).eval().seed_noise([11, 12])
            >>> td = TensorDict({
            ...     ("observation", "image"): torch.zeros(2, 3, 32, 32, dtype=torch.uint8),
            ...     ("observation", "wrist_image"): torch.zeros(2, 3, 32, 32, dtype=torch.uint8),
            ...     ("observation", "state"): torch.zeros(2, 9),
            ... }, batch_size=[2])
            >>> both = actor(td.clone())["vla_action", "chunk"]
            >>> # only row 1 re-plans: it says which generator is its own
            >>> row1 = td[1:].clone().set("noise_row", torch.tensor([1]))
            >>> chunk = actor.seed_noise([11, 12])(row1)["vla_action", "chunk"]
            >>> torch.allclose(chunk[0], both[1], atol=1e-5)
            True
        """
        if seeds is None:
            self._row_seeds = self._row_generators = None
            return self
        seeds = [int(s) for s in seeds]
        if not seeds:
            raise ValueError("seed_noise: an empty list of seeds (pass None to remove them).")
        self._row_seeds = seeds
        self._row_generators = [None] * len(seeds)
        return self

    def _row_generator(self, row: int, device: torch.device) -> torch.Generator:
        if self._row_generators is None:
            raise RuntimeError("per-row noise requested but seed_noise() was not called.")
        if not 0 <= row < len(self._row_generators):
            raise IndexError(
                f"SUREFlowActor: {self.noise_row_key!r} entry {row} is out of range for the "
                f"{len(self._row_generators)} per-row generators set by seed_noise()."
            )
        gen = self._row_generators[row]
        if gen is None:
            gen = torch.Generator(device=device).manual_seed(self._row_seeds[row])
            self._row_generators[row] = gen
        return gen

    def _noise_rows(self, flat: TensorDictBase) -> list[int]:
        """The per-row generator of each row of a flat input (see :meth:`seed_noise`)."""
        rows = flat.get(self.noise_row_key, None)
        if rows is None:
            if flat.shape[0] != len(self._row_generators):
                raise ValueError(
                    f"SUREFlowActor: seed_noise() set {len(self._row_generators)} per-row "
                    f"generators but the input has {flat.shape[0]} rows and no "
                    f"{self.noise_row_key!r} entry naming the generator of each row."
                )
            return list(range(flat.shape[0]))
        if rows.is_floating_point() or rows.numel() != flat.shape[0]:
            raise ValueError(
                f"SUREFlowActor: {self.noise_row_key!r} must hold one integer per row "
                f"({flat.shape[0]}), got dtype {rows.dtype} and shape {tuple(rows.shape)}."
            )
        return [int(r) for r in rows.reshape(-1).tolist()]

    @torch.no_grad()
    def sample(
        self,
        context: torch.Tensor,
        *,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        flow_steps: int | None = None,
        refine_steps: int | None = None,
        tau: float | None = None,
        eta: float | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Samples a normalized chunk from encoded context (Euler integration + Alg. 1).

        Returns:
            ``(chunk [B, H, A] in normalized action space, stats)`` with per-sample
            ``fraction``, ``logvar_min``, ``logvar_mean``, ``logvar_max`` (``[B]``).
        """
        cfg = self.config
        if noise is None:
            noise = self.initial_noise(context.shape[0], context.device, generator)
        steps = self.flow_steps if flow_steps is None else flow_steps
        chunk = euler_sample(self.velocity, noise, context, steps)
        if cfg.use_urflow:
            k = self.refine_steps if refine_steps is None else refine_steps
            tau = self.refine_tau if tau is None else tau
            if eta is None:
                eta = self.refine_eta if self.refine_eta is not None else 0.5 / max(k, 1)
            chunk, stats = urflow_refine(self.velocity, chunk, context, k, tau, eta)
        else:
            nan = torch.full((chunk.shape[0],), math.nan, device=chunk.device)
            stats = {
                "fraction": torch.zeros_like(nan),
                "logvar_min": nan,
                "logvar_mean": nan,
                "logvar_max": nan,
            }
        return chunk, stats

    def set_sampling(
        self,
        *,
        flow_steps: int | None = None,
        refine_steps: int | None = None,
        tau: float | None = None,
        eta: float | None = None,
    ) -> SUREFlowActor:
        """Changes the sampler settings (``None`` keeps a setting); returns ``self``.

        ``eta=None`` with a new ``refine_steps`` keeps the ``0.5 / K`` default of the authors'
        code unless an explicit ``eta`` was set before.
        """
        if flow_steps is not None:
            if flow_steps <= 0:
                raise ValueError(f"flow_steps must be positive, got {flow_steps}.")
            self.flow_steps = int(flow_steps)
        if refine_steps is not None:
            if refine_steps < 0:
                raise ValueError(f"refine_steps must be >= 0, got {refine_steps}.")
            if refine_steps > 0 and not self.config.use_urflow:
                raise ValueError("Refinement needs the log-variance head (config.use_urflow).")
            self.refine_steps = int(refine_steps)
        if tau is not None:
            self.refine_tau = float(tau)
        if eta is not None:
            self.refine_eta = float(eta)
        return self

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        tensordict: TensorDictBase,
        *,
        generator: torch.Generator | None = None,
        **sample_kwargs,
    ) -> TensorDictBase:
        with torch.no_grad():
            return self._forward(tensordict, generator=generator, **sample_kwargs)

    def _forward(
        self, tensordict: TensorDictBase, *, generator: torch.Generator | None, **sample_kwargs
    ) -> TensorDictBase:
        self.validate(tensordict)
        batch_shape = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(batch_shape) != 1 else tensordict
        if len(batch_shape) == 0:
            flat = tensordict.unsqueeze(0)
        context = self.encode(flat)
        if (
            self._row_generators is not None
            and generator is None
            and sample_kwargs.get("noise") is None
            and _draws_noise()
        ):
            sample_kwargs["noise"] = self.initial_noise(
                flat.shape[0], context.device, rows=self._noise_rows(flat)
            )
        chunk, stats = self.sample(context, generator=generator, **sample_kwargs)
        chunk = self.action_normalizer.unnormalize(chunk)
        chunk = chunk.reshape(*batch_shape, *chunk.shape[1:])
        tensordict.set(self.chunk_key, chunk)
        tensordict.set(self.action_key, chunk[..., 0, :])
        for name, value in stats.items():
            tensordict.set(unravel_key((self.stats_key, name)), value.reshape(batch_shape))
        self._accumulate(stats)
        return tensordict

    # ------------------------------------------------------------------ statistics
    def _accumulate(self, stats: Mapping[str, torch.Tensor]) -> None:
        n = next(iter(stats.values())).numel()
        for name, value in stats.items():
            self._stats_sum[name] = self._stats_sum.get(name, 0.0) + float(value.double().sum())
        self._stats_count += n

    def refinement_summary(self) -> dict[str, float]:
        """Mean refinement statistics over all chunks sampled since the last reset."""
        if not self._stats_count:
            return {}
        return {name: total / self._stats_count for name, total in self._stats_sum.items()}

    def reset_refinement_summary(self) -> None:
        """Clears the statistics accumulated by :meth:`refinement_summary`."""
        self._stats_sum.clear()
        self._stats_count = 0

    # ------------------------------------------------------------------ normalization
    def fit_normalization(self, stats: Mapping[str, Mapping[str, torch.Tensor]]) -> None:
        """Fits the action/state normalizers.

        Args:
            stats: key -> statistics mapping (``{"action": {...}, ("observation", "state"):
                {...}}``; string keys like ``"observation.state"`` are accepted), each a mapping
                of ``min``/``max``/``mean``/``std``, or a tensor of data.
        """
        normalized = {}
        for key, value in stats.items():
            key = unravel_key(tuple(key.split(".")) if isinstance(key, str) and "." in key else key)
            normalized[key] = value
        if self.action_key not in normalized and "action" not in normalized:
            raise KeyError(
                f"Normalization statistics lack {self.action_key!r}; got {list(normalized)}."
            )
        self.action_normalizer.fit(normalized.get(self.action_key, normalized.get("action")))
        if self.state_normalizer is not None:
            if self.state_key not in normalized:
                raise KeyError(
                    f"Normalization statistics lack {self.state_key!r}; got {list(normalized)}."
                )
            self.state_normalizer.fit(normalized[self.state_key])

"""SUREFlowActor: the TensorDict policy that samples action chunks (Euler + URFlow refinement)."""
from __future__ import annotations

import copy
import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from torch import nn
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.nn.probabilistic import InteractionType, interaction_type
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Composite, Unbounded
from torchrl.data.vla import (
    ACTION_CHUNK_KEY,
    ACTION_KEY,
    IMAGE_KEY,
    INSTRUCTION_KEY,
    OBSERVATION_KEY,
    STATE_KEY,
)

from .config import SUREFlowConfig
from .network import SUREFlowNetwork
from .normalization import Normalizer
from .sampling import check_refine_method, euler_sample, renoise_refine, urflow_refine
from .uncertainty import (
    check_gate,
    check_selection,
    gate_horizon,
    sample_spread,
    select_candidates,
    step_logvar,
)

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


def _draws_noise(default: InteractionType = InteractionType.RANDOM) -> bool:
    """Whether the current interaction type samples ``z`` (RANDOM) or starts from ``z = 0``.

    ``default`` applies when no interaction type is set (the actor's
    ``default_interaction_type``).
    """
    mode = interaction_type()
    if mode is None:
        mode = default
    return mode not in (InteractionType.DETERMINISTIC, InteractionType.MODE, InteractionType.MEAN)


_STATS = (
    "fraction", "logvar_min", "logvar_mean", "logvar_max", "above_tau", "spread", "horizon",
    "candidate",
)

# the statistics refinement_summary() averages over an evaluation (the others are per call:
# the evaluation's trace records them, sureflow_rl.evaluation.refinement_trace)
_SUMMARY_STATS = _STATS[:4]

# the per-row generators of the extra candidates (sample(candidates > 1)) are seeded from the
# row's seed through this odd multiplier (a Weyl step), so that candidate 0 keeps the row's own
# stream: it draws exactly the noise a one-candidate sampler draws
_CANDIDATE_SEED_STEP = 0x9E3779B97F4A7C15


def _as_key(value) -> NestedKey:
    # keys saved through JSON come back as lists: a nested key is a tuple of strings
    if isinstance(value, list):
        value = tuple(value)
    return unravel_key(value)


_KEY_CLASSES: dict[tuple[str, ...], type] = {}


def noise_rows(flat: TensorDictBase, key: NestedKey, streams: int, owner: str) -> list[int]:
    """Which of the ``streams`` per-row noise streams set by ``seed_noise`` each row of a flat
    input ``[B]`` draws from: its integer entry at ``key``, else row ``i`` the ``i``-th stream
    (then ``B`` must equal ``streams``). ``owner`` names the caller in the errors; the range of
    the entries is the caller's to check.

    Examples:
        >>> from tensordict import TensorDict
        >>> noise_rows(TensorDict({"noise_row": torch.tensor([2, 0])}, [2]), "noise_row", 3, "x")
        [2, 0]
        >>> noise_rows(TensorDict({}, [3]), "noise_row", 3, "x")
        [0, 1, 2]
    """
    rows = flat.get(key, None)
    if rows is None:
        if flat.shape[0] != streams:
            raise ValueError(
                f"{owner}: seed_noise() set {streams} per-row noise streams but the input has "
                f"{flat.shape[0]} rows and no {key!r} entry naming the stream of each row."
            )
        return list(range(flat.shape[0]))
    if rows.is_floating_point() or rows.numel() != flat.shape[0]:
        raise ValueError(
            f"{owner}: {key!r} must hold one integer per row ({flat.shape[0]}), got dtype "
            f"{rows.dtype} and shape {tuple(rows.shape)}."
        )
    return [int(r) for r in rows.reshape(-1).tolist()]


def _rebuild_accepted_keys(cameras: tuple[str, ...], values: dict):
    """Unpickles the ``_AcceptedKeys`` of an actor with extra cameras."""
    return SUREFlowActor._make_accepted_keys(cameras)(**values)


class SUREFlowActor(TensorDictModuleBase):
    """SUREFlow policy as a TorchRL actor.

    Reads the observation (keys of :attr:`tensor_keys`, docs/design.md "Keys"; defaults from
    ``torchrl.data.vla``), encodes it once (:attr:`observation_encoder`, a
    ``TensorDictSequential`` of one ``TensorDictModule`` per encoder), integrates ``N`` Euler
    steps of the velocity field (:attr:`velocity_field`, a ``TensorDictSequential`` tokenizer
    -> backbone -> MGAD -> heads) from ``t=1`` (noise) to ``t=0``, applies the
    uncertainty-guided refinement of Alg. 1 and un-normalizes. Writes the chunk at
    ``tensor_keys.action_chunk`` (``[*B, H, action_dim]``), its first action at
    ``tensor_keys.action`` and refinement statistics under ``tensor_keys.refinement``
    (``fraction``: fraction of chunk entries refined, averaged over the K iterations;
    ``logvar_min/mean/max`` of the predicted log-variance of the generated chunk at ``t=0``).
    :attr:`spec` describes these outputs (a ``Composite``), so ``Collector`` and ``Evaluator``
    read them from the spec instead of calling the policy once to discover them.

    Keys follow :class:`torchrl.modules.vla.VLAWrapperBase`: :attr:`tensor_keys` holds them
    (fields ``image``, ``wrist_image`` -- one field per camera of ``config.cameras``, named
    after the camera --, ``state``, ``instruction``, ``action``, ``action_chunk``,
    ``refinement`` and ``noise_row``) and :meth:`set_keys` changes them after construction.
    ``in_keys`` / ``out_keys`` follow; ``select_out_keys`` works as for any
    ``TensorDictModuleBase``.

    Noise follows :func:`tensordict.nn.interaction_type` (``default_interaction_type`` when
    none is set): ``RANDOM`` draws ``z ~ N(0, I)`` (from ``generator`` when given: the same
    seed gives a bit-identical chunk); ``DETERMINISTIC``/``MODE``/``MEAN`` start from ``z = 0``
    as TorchRL's ``DiffusionActor`` does. As in ``DiffusionActor``, ``forward`` does not switch
    gradients off: under grad mode the chunk is differentiable through the whole sampling chain
    (e.g. for TorchRL's ``BCLoss``); collectors and evaluation call it under
    ``torch.no_grad()``. Training with the flow-matching loss goes through :meth:`encode` and
    :meth:`velocity`, as :class:`~sureflow_rl.objectives.URFlowLoss` does.

    Per-row noise (:meth:`seed_noise`): row ``i`` of a batch can draw its noise from its own
    generator, so that the chunks of one episode do not depend on which other episodes share its
    batch -- nor on which rows a ``MultiStepActorWrapper`` passes on (it calls the actor on the
    rows that re-plan only). The optional integer entry at ``tensor_keys.noise_row`` (``[*B]``)
    tells which generator each row uses; it travels with the rows through the wrapper's
    filtering. This is the protocol :func:`~sureflow_rl.evaluation.runner.evaluate` uses.

    Works inside TorchRL as is: ``MultiStepActorWrapper(actor, n_steps=config.chunk)`` over a
    batched env with ``InitTracker``.

    Args:
        config: the network configuration.
        network: a :class:`SUREFlowNetwork` (built from ``config`` if omitted).
        task_encoder: a :class:`~sureflow_rl.modules.language.TaskEncoder` mapping the
            instructions to ``[B, task_embedding_dim]`` (required when ``use_language``).

    Keyword Args:
        image_keys: camera name -> observation key (default ``("observation", <camera>)``).
        state_key: proprio key. Defaults to ``torchrl.data.vla.STATE_KEY``.
        instruction_key: language key. Defaults to ``torchrl.data.vla.INSTRUCTION_KEY``.
        action_chunk_key: output chunk key. Defaults to ``torchrl.data.vla.ACTION_CHUNK_KEY``.
        action_key: output first-action key. Defaults to ``torchrl.data.vla.ACTION_KEY``.
        refinement_key: output refinement-statistics prefix. Defaults to ``"refinement"``.
        noise_row_key: optional input entry (integer, ``[*B]``) naming the per-row generator of
            each row (:meth:`seed_noise`). Defaults to ``"noise_row"``.
        action_normalization: ``"minmax"`` (default), ``"meanstd"`` or ``"identity"``.
        state_normalization: ``"meanstd"`` (default), ``"minmax"`` or ``"identity"``.
        backbone: a ``TensorDictModuleBase`` replacing the Mamba backbone in the velocity
            field (it must read ``backbone_in_key`` and write ``backbone_out_key``).
        generator: default ``torch.Generator`` for the initial noise.
        default_interaction_type: the noise mode when no interaction type is set. Defaults to
            ``InteractionType.RANDOM``.
        check_values: check that float images and the state are finite on every call (a
            host synchronization; skipped inside ``torch.compile``). Shapes and dtypes are
            always checked. Defaults to ``True``: the env needs the action on the host anyway.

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
        >>> with torch.no_grad():
        ...     actor(td)["vla_action", "chunk"].shape
        torch.Size([2, 10, 7])
        >>> _ = actor.set_keys(action_chunk=("plan", "chunk"), refinement="urflow")
        >>> actor.out_keys[:2]
        [('plan', 'chunk'), 'action']
        >>> actor.spec[("plan", "chunk")].shape
        torch.Size([10, 7])
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys (field names follow ``VLAWrapperBase``).

        A camera of ``config.cameras`` not named ``image`` or ``wrist_image`` gets a field of
        its own name (added per actor).

        Attributes:
            image: the agent-view camera. Defaults to ``torchrl.data.vla.IMAGE_KEY``.
            wrist_image: the wrist camera. Defaults to ``("observation", "wrist_image")``.
            state: proprioception ``[*B, state_dim]``. Defaults to ``STATE_KEY``.
            instruction: the language instruction. Defaults to ``INSTRUCTION_KEY``.
            action: the first action of the chunk (output). Defaults to ``ACTION_KEY``.
            action_chunk: the chunk ``[*B, H, action_dim]`` (output). Defaults to
                ``ACTION_CHUNK_KEY``.
            refinement: prefix of the refinement statistics (output). Defaults to
                ``"refinement"``.
            noise_row: optional integer input ``[*B]`` naming each row's generator
                (:meth:`seed_noise`). Defaults to ``"noise_row"``.
        """

        image: NestedKey = IMAGE_KEY
        wrist_image: NestedKey = (OBSERVATION_KEY, "wrist_image")
        state: NestedKey = STATE_KEY
        instruction: NestedKey = INSTRUCTION_KEY
        action: NestedKey = ACTION_KEY
        action_chunk: NestedKey = ACTION_CHUNK_KEY
        refinement: NestedKey = "refinement"
        noise_row: NestedKey = "noise_row"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    backbone_in_key: NestedKey = _k("tokens")
    backbone_out_key: NestedKey = _k("hidden")

    def __init__(
        self,
        config: SUREFlowConfig,
        network: SUREFlowNetwork | None = None,
        task_encoder: torch.nn.Module | None = None,
        *,
        image_keys: Mapping[str, NestedKey] | None = None,
        state_key: NestedKey = STATE_KEY,
        instruction_key: NestedKey = INSTRUCTION_KEY,
        action_chunk_key: NestedKey = ACTION_CHUNK_KEY,
        action_key: NestedKey = ACTION_KEY,
        refinement_key: NestedKey = "refinement",
        noise_row_key: NestedKey = "noise_row",
        action_normalization: str = "minmax",
        state_normalization: str = "meanstd",
        backbone: TensorDictModuleBase | None = None,
        generator: torch.Generator | None = None,
        default_interaction_type: InteractionType = InteractionType.RANDOM,
        check_values: bool = True,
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
        if not isinstance(default_interaction_type, InteractionType):
            raise ValueError(
                "default_interaction_type must be an InteractionType, got "
                f"{default_interaction_type!r}."
            )
        self.default_interaction_type = default_interaction_type
        self.check_values = bool(check_values)
        # the actor checks its inputs itself (validate, under check_values): the encoders' own
        # finite checks would be a second host synchronization per call
        encoders = [getattr(self.network, "state_encoder", None)]
        encoders += list(getattr(self.network, "image_encoders", {}).values())
        for enc in encoders:
            if enc is not None and hasattr(enc, "check_finite"):
                enc.check_finite = False
        self.task_encoder = task_encoder if config.use_language else None
        if image_keys is None:
            image_keys = {cam: (OBSERVATION_KEY, cam) for cam in config.cameras}
        missing = [cam for cam in config.cameras if cam not in image_keys]
        if missing:
            raise ValueError(
                f"image_keys lacks cameras {missing}; config.cameras={config.cameras}."
            )
        self._tensor_keys = self._make_accepted_keys(config.cameras)(
            state=_as_key(state_key),
            instruction=_as_key(instruction_key),
            action=_as_key(action_key),
            action_chunk=_as_key(action_chunk_key),
            refinement=_as_key(refinement_key),
            noise_row=_as_key(noise_row_key),
            **{cam: _as_key(image_keys[cam]) for cam in config.cameras},
        )
        self.action_normalizer = Normalizer(config.action_dim, action_normalization, name="action")
        self.state_normalizer = (
            Normalizer(config.state_dim, state_normalization, name=str(self._tensor_keys.state))
            if config.use_proprio
            else None
        )
        self.generator = generator
        # seed_noise: one seed per row, and its generator (made on the first draw, on the
        # device of that draw); None: no per-row generators
        self._row_seeds: list[int] | None = None
        self._row_generators: list[torch.Generator | None] | None = None
        self._candidate_generators: list[torch.Generator | None] | None = None
        # Sampling settings (sweepable at evaluation without rebuilding the actor).
        self.flow_steps = config.flow_steps
        self.refine_steps = config.refine_steps if config.use_urflow else 0
        self.refine_tau = config.refine_tau
        self.refine_eta = config.refine_eta
        self.refine_method = config.refine_method
        self.renoise_time = config.renoise_time
        self.renoise_steps = config.renoise_steps
        # uses of the uncertainty beyond Alg. 1 (sureflow_rl.modules.uncertainty), off by default
        self.candidates = 1
        self.candidate_selection = "first"
        self.gate = "none"
        self.gate_threshold = math.inf
        self.gate_min_steps = 1
        self.observation_encoder = self._build_observation_encoder()
        self.velocity_field = self._build_velocity_field(backbone)
        # running sums of the refinement statistics, kept on the device of the chunks so
        # that accumulating them never waits for the device (refinement_summary() does)
        self._stats_sum: dict[str, torch.Tensor] = {}
        self._stats_count = 0
        self._update_keys()

    @classmethod
    def _make_accepted_keys(cls, cameras: Sequence[str]) -> type:
        """``_AcceptedKeys`` plus one field per camera without a field of its own."""
        base = cls._AcceptedKeys
        fields = {f.name for f in dataclasses.fields(base)}
        cams = {"image", "wrist_image"}
        clash = [c for c in cameras if c in fields and c not in cams]
        if clash:
            raise ValueError(
                f"camera names {clash} clash with the key fields {sorted(fields - cams)}."
            )
        extra = [c for c in cameras if c not in fields]
        if not extra:
            return base
        # one class per camera set, so that the keys of two such actors compare equal
        cached = _KEY_CLASSES.get(tuple(cameras))
        if cached is not None:
            return cached
        return _KEY_CLASSES.setdefault(tuple(cameras), dataclasses.make_dataclass(
            base.__name__,
            [(c, NestedKey, dataclasses.field(default=(OBSERVATION_KEY, c))) for c in extra],
            bases=(base,),
            # a class made at run time cannot be pickled by name: rebuild it from the cameras
            namespace={"__reduce__": lambda self: (
                _rebuild_accepted_keys, (tuple(cameras), dataclasses.asdict(self))
            )},
        ))

    # ------------------------------------------------------------------ keys
    @property
    def tensor_keys(self) -> _AcceptedKeys:
        """The configurable keys (a dataclass; ``dataclasses.asdict`` gives ``set_keys``'s
        keyword arguments)."""
        return self._tensor_keys

    @property
    def noise_row_key(self) -> NestedKey:
        """``tensor_keys.noise_row``: the entry the evaluation loops attach to re-planning rows."""
        return self._tensor_keys.noise_row

    def set_keys(self, **kwargs: NestedKey) -> SUREFlowActor:
        """Sets the tensordict keys the actor reads and writes (fields of :attr:`tensor_keys`).

        ``in_keys``, ``out_keys``, :attr:`spec` and the ``TensorDictModule`` stages of
        :attr:`observation_encoder` follow; parameters are untouched. Lists are accepted for
        nested keys (as JSON gives them back). Resets ``select_out_keys``.

        Returns:
            ``self``.

        Raises:
            ValueError: on a name that is not a field of :attr:`tensor_keys`.
        """
        names = [f.name for f in dataclasses.fields(self._tensor_keys)]
        for name, value in kwargs.items():
            if name not in names:
                raise ValueError(f"{name!r} is not an accepted key; accepted keys are {names}.")
            setattr(self._tensor_keys, name, _as_key(value))
        if self.state_normalizer is not None:
            self.state_normalizer.name = str(self._tensor_keys.state)
        self.observation_encoder = self._build_observation_encoder()
        self.reset_out_keys()  # a select_out_keys made with the old keys no longer applies
        self._update_keys()
        return self

    def _image_keys(self) -> dict[str, NestedKey]:
        return {cam: getattr(self._tensor_keys, cam) for cam in self.config.cameras}

    def _stat_keys(self) -> dict[str, NestedKey]:
        return {name: unravel_key((self._tensor_keys.refinement, name)) for name in _STATS}

    def _update_keys(self) -> None:
        keys = self._tensor_keys
        in_keys: list[NestedKey] = list(self._image_keys().values())
        if self.state_normalizer is not None:
            in_keys.append(keys.state)
        if self.task_encoder is not None:
            in_keys.append(keys.instruction)
        self.in_keys = in_keys
        self.out_keys = [keys.action_chunk, keys.action, *self._stat_keys().values()]

    @property
    def spec(self) -> Composite:
        """Spec of the outputs in :attr:`out_keys` (unbatched; the chunk is ``[H, A]``).

        Actions are un-normalized into the dataset's range, which the actor does not bound:
        the leaves are ``Unbounded``.
        """
        cfg = self.config
        dev = self.action_normalizer.loc.device
        leaves = {
            self._tensor_keys.action_chunk: Unbounded((cfg.chunk, cfg.action_dim), device=dev),
            self._tensor_keys.action: Unbounded((cfg.action_dim,), device=dev),
            **{key: Unbounded((), device=dev) for key in self._stat_keys().values()},
        }
        spec = Composite(shape=())
        for key in self.out_keys:
            spec[key] = leaves[key]
        return spec

    # ------------------------------------------------------------------ composition
    def _build_observation_encoder(self) -> TensorDictSequential:
        net = self.network
        keys = self._tensor_keys
        modules: list[TensorDictModuleBase] = []
        token_keys: list[NestedKey] = []
        if self.task_encoder is not None:
            modules.append(
                TensorDictModule(
                    self.task_encoder,
                    in_keys=[keys.instruction],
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
        for cam, key in self._image_keys().items():
            modules.append(
                TensorDictModule(
                    net.image_encoders[cam], in_keys=[key], out_keys=[_k("token", cam)]
                )
            )
            token_keys.append(_k("token", cam))
        if self.state_normalizer is not None:
            modules.append(
                TensorDictModule(
                    self.state_normalizer, in_keys=[keys.state], out_keys=[_k("state")]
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

    # ------------------------------------------------------------------ validation
    def validate(self, tensordict: TensorDictBase, *, check_values: bool | None = None) -> None:
        """Raises a ``KeyError``/``ValueError`` naming the offending key on bad input.

        Keys, shapes and dtypes are always checked (free: no device work). Values (finite
        float images and state) are checked when ``check_values`` (default:
        :attr:`check_values`) and not inside ``torch.compile``: that check waits for the
        device.
        """
        if check_values is None:
            check_values = self.check_values
        check_values = check_values and not torch.compiler.is_compiling()
        present = None
        for key in self.in_keys:
            if key not in tensordict.keys(include_nested=True):
                present = present or sorted(map(str, tensordict.keys(True, True)))
                raise KeyError(
                    f"SUREFlowActor: missing input key {key!r}; present keys: {present}."
                )
        size = self.config.image_size
        for key in self._image_keys().values():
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
            if check_values and img.is_floating_point() and not torch.isfinite(img).all():
                raise ValueError(f"Image {key!r} contains NaN or inf.")
        if self.state_normalizer is not None:
            state_key = self._tensor_keys.state
            state = tensordict.get(state_key)
            if state.shape[-1] != self.config.state_dim:
                raise ValueError(
                    f"State {state_key!r} must have last dimension {self.config.state_dim}, "
                    f"got shape {tuple(state.shape)}."
                )
            if check_values and not torch.isfinite(state).all():
                raise ValueError(f"State {state_key!r} contains NaN or inf.")

    # ------------------------------------------------------------------ building blocks
    def encode(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Context tokens ``[*B, C, d]`` of an observation tensordict of batch ``[*B]``."""
        td = tensordict.select(*self.in_keys, strict=False)
        batch_shape = td.batch_size
        # the encoders take one batch dimension: [*B] -> [prod(B)] (and [] -> [1])
        flat = td.reshape(-1) if len(batch_shape) != 1 else td.copy()
        context = self.observation_encoder(flat).get(_k("context"))  # [prod(B), C, d]
        return context.reshape(*batch_shape, *context.shape[1:])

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

        Args:
            x_t: ``[*B, H, A]`` point on the path.
            t: ``[*B]`` flow time (or a scalar, broadcast).
            context: ``[*B, C, d]`` from :meth:`encode`.

        Returns:
            ``(v_hat, s_hat)``, each ``[*B, H, A]`` (``s_hat`` is ``None`` without the
            log-variance head).
        """
        batch_shape = x_t.shape[:-2]
        if len(batch_shape) != 1:
            # the network takes one batch dimension: [*B, ...] -> [prod(B), ...] and back
            t = t.expand(batch_shape).reshape(-1)
            v, s = self.velocity(
                x_t.reshape(-1, *x_t.shape[-2:]), t, context.reshape(-1, *context.shape[-2:])
            )
            return (
                v.reshape(x_t.shape),
                None if s is None else s.reshape(x_t.shape),
            )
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
        candidate: bool = False,
    ) -> torch.Tensor:
        """``z`` at ``t = 1``: Gaussian in RANDOM mode, zeros in deterministic modes.

        Args:
            batch: number of chunks.
            device: device of the noise.
            generator: draws all ``batch`` chunks at once (default: :attr:`generator`; ``None``
                there too: torch's global RNG).
            rows: per-row generators instead (:meth:`seed_noise`): chunk ``b`` is drawn from
                the generator of row ``rows[b]``, which advances by one chunk.
            candidate: with ``rows``, draw from each row's second generator, the one of its
                extra candidates (``candidates > 1``; :meth:`set_sampling`).
        """
        shape = (batch, self.config.chunk, self.config.action_dim)
        if not _draws_noise(self.default_interaction_type):
            return torch.zeros(shape, device=device)
        if rows is not None:
            if len(rows) != batch:
                raise ValueError(f"initial_noise: {len(rows)} rows for a batch of {batch}.")
            noise = torch.empty(shape, device=device)
            for b, row in enumerate(rows):
                noise[b] = torch.randn(
                    shape[1:], device=device,
                    generator=self._row_generator(row, device, candidate),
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
        entry at ``tensor_keys.noise_row`` (integer ``[*B]``); without that entry the batch must
        have exactly ``len(seeds)`` rows, row ``i`` using generator ``i``. Deterministic interaction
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
            self._row_seeds = self._row_generators = self._candidate_generators = None
            return self
        seeds = [int(s) for s in seeds]
        if not seeds:
            raise ValueError("seed_noise: an empty list of seeds (pass None to remove them).")
        self._row_seeds = seeds
        self._row_generators = [None] * len(seeds)
        self._candidate_generators = [None] * len(seeds)
        return self

    def _row_generator(
        self, row: int, device: torch.device, candidate: bool = False
    ) -> torch.Generator:
        """Row ``row``'s generator (``candidate``: the one of its extra candidates)."""
        if self._row_generators is None:
            raise RuntimeError("per-row noise requested but seed_noise() was not called.")
        if not 0 <= row < len(self._row_generators):
            raise IndexError(
                f"SUREFlowActor: {self._tensor_keys.noise_row!r} entry {row} is out of range for "
                "the "
                f"{len(self._row_generators)} per-row generators set by seed_noise()."
            )
        pool = self._candidate_generators if candidate else self._row_generators
        gen = pool[row]
        if gen is None:
            seed = self._row_seeds[row]
            if candidate:
                seed = (seed * _CANDIDATE_SEED_STEP + 1) % 2**63
            gen = torch.Generator(device=device).manual_seed(seed)
            pool[row] = gen
        return gen

    def _noise_rows(self, flat: TensorDictBase) -> list[int]:
        """The per-row generator of each row of a flat input (see :meth:`seed_noise`)."""
        return noise_rows(flat, self._tensor_keys.noise_row, len(self._row_generators),
                          "SUREFlowActor")

    def refine_draws(self, refine_steps: int | None = None,
                     refine_tau: float | None = None) -> int:
        """How many noise chunks the refinement draws per row after the initial noise (``K``
        for ``"renoise"``, ``0`` otherwise): a caller that supplies the noise (a policy server
        replaying a row's stream) draws as many. ``None`` keeps the actor's setting."""
        if not self.config.use_urflow or self.refine_method != "renoise":
            return 0
        k = self.refine_steps if refine_steps is None else refine_steps
        tau = self.refine_tau if refine_tau is None else refine_tau
        return int(k) if math.isfinite(tau) else 0

    def sample(
        self,
        context: torch.Tensor,
        *,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        flow_steps: int | None = None,
        refine_steps: int | None = None,
        refine_tau: float | None = None,
        refine_eta: float | None = None,
        refine_noise: torch.Tensor | None = None,
        candidate_noise: torch.Tensor | None = None,
        candidate_refine_noise: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """Samples a normalized chunk from encoded context (Euler integration + refinement).

        The refinement is :attr:`refine_method`: ``"paper"`` (Alg. 1, ``refine_eta`` applies) or
        ``"renoise"`` (:func:`~sureflow_rl.modules.sampling.renoise_refine`, which draws ``K``
        fresh noise chunks ``z'`` after ``noise``, from the same generator, unless
        ``refine_noise`` ``[K, B, H, A]`` is given; ``refine_eta`` is unused). ``None`` keeps
        the actor's setting (:meth:`set_sampling`): ``refine_steps`` is Alg. 1's ``K``,
        ``refine_tau`` its threshold ``tau`` on the log-variance, ``refine_eta`` its step
        size ``eta``. Differentiable under grad mode (as ``DiffusionActor``'s reverse chain);
        the statistics are detached.

        With :attr:`candidates` ``N > 1`` the ``N`` chunks of every row are generated (and
        refined) in one batched call of ``N * B`` rows: candidate 0 from ``noise`` (the chunk a
        one-candidate sampler draws), the others from ``candidate_noise`` ``[N - 1, B, H, A]``
        (and ``candidate_refine_noise`` ``[N - 1, K, B, H, A]`` for ``"renoise"``; drawn after
        ``noise`` from the same generator when omitted); :attr:`candidate_selection` picks the
        executed one (:func:`~sureflow_rl.modules.uncertainty.select_candidates`). With a
        :attr:`gate`, ``horizon`` says how many steps of the chunk to execute
        (:func:`~sureflow_rl.modules.uncertainty.gate_horizon`; a
        :class:`~sureflow_rl.modules.gated_execution.GatedChunkWrapper` executes it).

        Returns:
            ``(chunk [B, H, A] in normalized action space, stats)`` with per-sample ``[B]``
            ``fraction`` (fraction of chunk entries refined -- moved by ``eta v_0`` or
            re-noised --, averaged over the K iterations), ``logvar_min``, ``logvar_mean``,
            ``logvar_max`` (of ``s_0`` for the generated chunk, before refinement),
            ``above_tau`` (the fraction of its entries with ``s_0 > tau``, refined or not),
            ``spread`` (the mean over steps of
            :func:`~sureflow_rl.modules.uncertainty.sample_spread` of the candidates; NaN for
            one candidate), ``horizon`` (steps to execute: ``H`` without a gate) and
            ``candidate`` (the executed candidate's index), all of the executed candidate.
        """
        batch, n = context.shape[0], self.candidates
        draws = self.refine_draws(refine_steps, refine_tau)
        if noise is None:
            noise = self.initial_noise(batch, context.device, generator)
        if draws and refine_noise is None:
            # drawn right after the initial noise: a seeded generator gives the same z and z'
            refine_noise = torch.stack([
                self.initial_noise(batch, context.device, generator) for _ in range(draws)
            ])
        if n > 1:
            if candidate_noise is None:
                candidate_noise = torch.stack([
                    self.initial_noise(batch, context.device, generator) for _ in range(n - 1)
                ])
            if draws and candidate_refine_noise is None:
                candidate_refine_noise = torch.stack([torch.stack([
                    self.initial_noise(batch, context.device, generator) for _ in range(draws)
                ]) for _ in range(n - 1)])
            # candidate-major rows: [N, B, ...] -> [N * B, ...]
            noise = torch.cat([noise[None], candidate_noise]).flatten(0, 1)
            if draws:
                refine_noise = torch.cat(
                    [refine_noise[None], candidate_refine_noise]
                ).transpose(0, 1).flatten(1, 2)  # [K, N * B, H, A]
            context = context.repeat(n, *([1] * (context.ndim - 1)))
        chunk, stats = self._generate(
            context, noise, flow_steps, refine_steps, refine_tau, refine_eta, refine_noise
        )
        return self._choose(chunk, stats, n, batch, refine_tau)

    def _generate(self, context, noise, flow_steps, refine_steps, refine_tau, refine_eta,
                  refine_noise):
        """Euler integration and refinement of every row; ``(chunk, stats)`` per row, with the
        head's ``log_variance`` ``[rows, H, A]`` of the generated chunk (``None`` without it)."""
        steps = self.flow_steps if flow_steps is None else flow_steps
        chunk = euler_sample(self.velocity, noise, context, steps)
        if not self.config.use_urflow:
            nan = torch.full((chunk.shape[0],), math.nan, device=chunk.device)
            return chunk, {"fraction": torch.zeros_like(nan), "logvar_min": nan,
                           "logvar_mean": nan, "logvar_max": nan, "log_variance": None}
        k = self.refine_steps if refine_steps is None else refine_steps
        tau = self.refine_tau if refine_tau is None else refine_tau
        if self.refine_method == "renoise":
            return renoise_refine(self.velocity, chunk, context, k, tau, refine_noise,
                                  self.renoise_time, self.renoise_steps)
        eta = refine_eta
        if eta is None:
            eta = self.refine_eta if self.refine_eta is not None else 0.5 / max(k, 1)
        return urflow_refine(self.velocity, chunk, context, k, tau, eta)

    def _choose(self, chunk, stats, n, batch, refine_tau):
        """The executed candidate of each row, its statistics and its gated horizon."""
        logvar = stats.pop("log_variance")
        tau = self.refine_tau if refine_tau is None else refine_tau
        # [N * B, ...] -> [N, B, ...]
        candidates = chunk.reshape(n, batch, *chunk.shape[1:])
        logvars = None if logvar is None else logvar.reshape(candidates.shape)
        index = select_candidates(candidates, self.candidate_selection, logvars)  # [B]
        rows = torch.arange(batch, device=chunk.device)
        chosen = candidates[index, rows]  # [B, H, A]
        out = {name: value.reshape(n, batch)[index, rows] for name, value in stats.items()}
        s0 = None if logvars is None else logvars[index, rows]  # [B, H, A]
        nan = torch.full((batch,), math.nan, device=chunk.device)
        out["above_tau"] = nan if s0 is None else (s0 > tau).flatten(1).float().mean(-1)
        spread = sample_spread(candidates.detach()) if n > 1 else None  # [B, H]
        out["spread"] = nan if spread is None else spread.mean(-1)
        out["horizon"] = self._horizon(s0, spread, batch, chunk.device).float()
        out["candidate"] = index.float()
        return chosen, out

    def _horizon(self, s0, spread, batch, device) -> torch.Tensor:
        """``[B]`` steps to execute: the whole chunk, or up to the :attr:`gate`'s first
        uncertain step."""
        if self.gate == "none":
            return torch.full((batch,), self.config.chunk, dtype=torch.long, device=device)
        score = step_logvar(s0) if self.gate == "logvar" else spread
        if score is None:
            raise ValueError(
                f"gate={self.gate!r} needs "
                + ("the log-variance head" if self.gate == "logvar" else "candidates > 1")
            )
        return gate_horizon(score, self.gate_threshold, self.gate_min_steps)

    def set_sampling(
        self,
        *,
        flow_steps: int | None = None,
        refine_steps: int | None = None,
        refine_tau: float | None = None,
        refine_eta: float | None = None,
        refine_method: str | None = None,
        renoise_time: float | None = None,
        renoise_steps: int | None = None,
        candidates: int | None = None,
        candidate_selection: str | None = None,
        gate: str | None = None,
        gate_threshold: float | None = None,
        gate_min_steps: int | None = None,
    ) -> SUREFlowActor:
        """Changes the sampler settings (``None`` keeps a setting); returns ``self``.

        The names are those of :class:`~sureflow_rl.modules.SUREFlowConfig`: ``refine_steps``
        is Alg. 1's ``K``, ``refine_tau`` its threshold ``tau`` on the predicted log-variance
        (an entry is refined where ``s_0 > tau``; ``inf`` refines nothing), ``refine_eta`` its
        step size ``eta``. ``refine_eta=None`` with a new ``refine_steps`` keeps the ``0.5 / K``
        default of the authors' code unless an explicit ``refine_eta`` was set before.
        ``refine_method`` is one of ``"paper"`` (Alg. 1) and ``"renoise"`` (``renoise_time``,
        ``renoise_steps``); see :class:`~sureflow_rl.modules.SUREFlowConfig`.

        The uses of the uncertainty beyond Alg. 1 (:mod:`sureflow_rl.modules.uncertainty`; all
        off by default): ``candidates`` ``N`` chunks drawn per row in one batched call, of
        which ``candidate_selection`` (``"first"``, ``"lowest_logvar"``, ``"closest_to_mean"``)
        is executed; ``gate`` (``"none"``, ``"logvar"``: the head's per-step log-variance,
        ``"spread"``: the candidates' per-step spread, needs ``N > 1``) with ``gate_threshold``
        and ``gate_min_steps`` sets the ``horizon`` statistic, the steps a
        :class:`~sureflow_rl.modules.gated_execution.GatedChunkWrapper` executes.

        Raises:
            ValueError: a value out of range, or a setting that needs the log-variance head
                (``gate="logvar"``, ``candidate_selection="lowest_logvar"``, refinement) on a
                model without it, or ``gate="spread"`` with one candidate.

        Examples:
            >>> cfg = SUREFlowConfig.preset("tiny", use_language=False)
            >>> actor = SUREFlowActor(cfg).set_sampling(refine_method="renoise")
            >>> actor.refine_method, actor.renoise_time, actor.renoise_steps
            ('renoise', 0.2, 4)
        """
        if refine_method is not None:
            self.refine_method = check_refine_method(refine_method)
        if renoise_time is not None:
            if not 0.0 < renoise_time <= 1.0:
                raise ValueError(f"renoise_time must be in (0, 1], got {renoise_time}.")
            self.renoise_time = float(renoise_time)
        if renoise_steps is not None:
            if renoise_steps <= 0:
                raise ValueError(f"renoise_steps must be positive, got {renoise_steps}.")
            self.renoise_steps = int(renoise_steps)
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
        if refine_tau is not None:
            self.refine_tau = float(refine_tau)
        if refine_eta is not None:
            self.refine_eta = float(refine_eta)
        self._set_uncertainty_use(candidates, candidate_selection, gate, gate_threshold,
                                  gate_min_steps)
        return self

    def _set_uncertainty_use(self, candidates, selection, gate, threshold, min_steps) -> None:
        """The part of :meth:`set_sampling` for candidates and gates; checked as a whole."""
        new = {
            "candidates": self.candidates if candidates is None else int(candidates),
            "candidate_selection": (self.candidate_selection if selection is None
                                    else check_selection(selection)),
            "gate": self.gate if gate is None else check_gate(gate),
            "gate_threshold": self.gate_threshold if threshold is None else float(threshold),
            "gate_min_steps": self.gate_min_steps if min_steps is None else int(min_steps),
        }
        if new["candidates"] < 1:
            raise ValueError(f"candidates must be >= 1, got {new['candidates']}.")
        if not 1 <= new["gate_min_steps"] <= self.config.chunk:
            raise ValueError(
                f"gate_min_steps must be in [1, {self.config.chunk}], got {new['gate_min_steps']}."
            )
        if math.isnan(new["gate_threshold"]):
            raise ValueError("gate_threshold is NaN.")
        head = self.config.use_urflow
        if not head and (new["gate"] == "logvar" or new["candidate_selection"] == "lowest_logvar"):
            raise ValueError(
                "gate='logvar' and candidate_selection='lowest_logvar' need the log-variance "
                "head (config.use_urflow)."
            )
        if new["gate"] == "spread" and new["candidates"] < 2:
            raise ValueError("gate='spread' needs candidates >= 2 (the spread of several draws).")
        for name, value in new.items():
            setattr(self, name, value)

    def with_logvar_head(self, logvar_head: str, *, seed: int = 0) -> SUREFlowActor:
        """A copy of this actor whose log-variance head is ``logvar_head`` (the ablation of
        the authors' head on a trained policy).

        The copy shares nothing with ``self`` (a deep copy) and has the same velocity field,
        sampler settings and keys; only ``f_s`` differs: ``"authors"`` gives the authors'
        frozen ``Linear(action_dim, action_dim)`` on the detached velocity, drawn from ``seed``
        (:meth:`~sureflow_rl.modules.heads.URFlowHeads.reset_log_variance`); its config says
        ``logvar_head="authors"``.

        Raises:
            ValueError: the model has no log-variance head (``use_urflow=False``), or
                ``logvar_head`` is not ``"authors"`` (a trained head cannot be made up).

        Examples:
            >>> actor = SUREFlowActor(SUREFlowConfig.preset("tiny", use_language=False))
            >>> ablation = actor.with_logvar_head("authors", seed=1)
            >>> ablation.config.logvar_head, ablation.network.heads.log_variance.in_features
            ('authors', 7)
            >>> torch.equal(ablation.network.heads.velocity.weight,
            ...             actor.network.heads.velocity.weight)
            True
        """
        if not self.config.use_urflow:
            raise ValueError("with_logvar_head: the model has no log-variance head "
                             "(config.use_urflow=False).")
        if logvar_head != "authors":
            raise ValueError(
                f"with_logvar_head({logvar_head!r}): only 'authors' (an untrained head) can be "
                "put on a trained policy."
            )
        out = copy.deepcopy(self)
        config = self.config.replace(logvar_head=logvar_head)
        out.config = out.network.config = config
        out.network.heads.use_authors_head(seed)
        out.__dict__.pop("_compiled_velocity", None)  # compiled for the old head
        return out

    # ------------------------------------------------------------------ saved policies
    def save_pretrained(self, path, **kwargs):
        """Writes this actor as a saved-policy directory; returns the directory.

        The Hugging Face / LeRobot spelling of
        :func:`~sureflow_rl.training.save_policy` (the same code: ``kwargs`` are its
        ``spec`` and ``metadata``), read back by :meth:`from_pretrained` or
        :func:`~sureflow_rl.training.load_policy`.

        Examples:
            >>> import tempfile
            >>> actor = SUREFlowActor(SUREFlowConfig.preset("tiny", use_language=False))
            >>> path = actor.save_pretrained(tempfile.mkdtemp())
            >>> sorted(p.name for p in path.iterdir())
            ['config.json', 'model.safetensors']
        """
        # imported here: sureflow_rl.training imports this module
        from sureflow_rl.training.saved_policy import save_policy

        return save_policy(self, path, **kwargs)

    @classmethod
    def from_pretrained(cls, path, **kwargs) -> SUREFlowActor:
        """Loads a saved-policy directory (or a run directory holding one in ``policy/``), in
        eval mode.

        The Hugging Face / LeRobot spelling of :func:`~sureflow_rl.training.load_policy`
        (the same code: ``kwargs`` are its ``device`` and ``task_encoder``).

        Raises:
            TypeError: the saved policy is not an instance of ``cls`` (a subclass's
                ``from_pretrained`` on a plain actor's files).

        Examples:
            >>> import tempfile
            >>> actor = SUREFlowActor(SUREFlowConfig.preset("tiny", use_language=False))
            >>> loaded = SUREFlowActor.from_pretrained(actor.save_pretrained(tempfile.mkdtemp()))
            >>> loaded.config == actor.config, loaded.training
            (True, False)
        """
        from sureflow_rl.training.saved_policy import load_policy

        actor = load_policy(path, **kwargs)
        if not isinstance(actor, cls):
            raise TypeError(f"{path} holds a {type(actor).__name__}, not a {cls.__name__}.")
        return actor

    # ------------------------------------------------------------------ forward
    def forward(
        self,
        tensordict: TensorDictBase,
        *,
        generator: torch.Generator | None = None,
        **sample_kwargs,
    ) -> TensorDictBase:
        """Samples a chunk for every row of ``tensordict`` (batch ``[*B]``) and writes it.

        Keyword Args:
            generator: draws the noise of this call (instead of :attr:`generator` / the
                per-row generators).
            **sample_kwargs: passed to :meth:`sample` (``noise``, ``flow_steps``,
                ``refine_steps``, ``refine_tau``, ``refine_eta``, ``refine_noise``).

        Returns:
            ``tensordict``, with the entries of :attr:`out_keys` written.
        """
        self.validate(tensordict)
        batch_shape = tensordict.batch_size
        # sampling runs on one batch dimension: [*B] -> [prod(B)] (and [] -> [1])
        flat = tensordict.reshape(-1) if len(batch_shape) != 1 else tensordict
        context = self.encode(flat)  # [prod(B), C, d]
        if (
            self._row_generators is not None
            and generator is None
            and sample_kwargs.get("noise") is None
            and _draws_noise(self.default_interaction_type)
        ):
            rows = self._noise_rows(flat)
            sample_kwargs["noise"] = self.initial_noise(flat.shape[0], context.device, rows=rows)
            draws = self.refine_draws(sample_kwargs.get("refine_steps"),
                                       sample_kwargs.get("refine_tau"))
            if draws and sample_kwargs.get("refine_noise") is None:
                # each row's z' come from its own generator, after its z
                sample_kwargs["refine_noise"] = torch.stack([
                    self.initial_noise(flat.shape[0], context.device, rows=rows)
                    for _ in range(draws)
                ])
            if self.candidates > 1 and sample_kwargs.get("candidate_noise") is None:
                # the extra candidates come from each row's second generator, so the row's own
                # stream (candidate 0) is the one a one-candidate sampler draws
                def extra():
                    return self.initial_noise(flat.shape[0], context.device, rows=rows,
                                              candidate=True)

                per = [(extra(), [extra() for _ in range(draws)])
                       for _ in range(self.candidates - 1)]
                sample_kwargs["candidate_noise"] = torch.stack([z for z, _ in per])
                if draws:
                    sample_kwargs["candidate_refine_noise"] = torch.stack(
                        [torch.stack(zs) for _, zs in per]
                    )
        chunk, stats = self.sample(context, generator=generator, **sample_kwargs)
        chunk = self.action_normalizer.unnormalize(chunk)
        chunk = chunk.reshape(*batch_shape, *chunk.shape[1:])  # [*B, H, A]
        keys = self._tensor_keys
        out_keys = self.out_keys
        values = {keys.action_chunk: chunk, keys.action: chunk[..., 0, :]}
        for name, key in self._stat_keys().items():
            values[key] = stats[name].reshape(batch_shape)
        for key in out_keys:
            tensordict.set(key, values[key])
        self._accumulate(stats)
        return tensordict

    # ------------------------------------------------------------------ statistics
    def _accumulate(self, stats: Mapping[str, torch.Tensor]) -> None:
        # sums stay on the device (no .item()): the host waits only in refinement_summary()
        n = next(iter(stats.values())).numel()
        for name in _SUMMARY_STATS:
            value = stats[name]
            total = value.detach().double().sum()
            prev = self._stats_sum.get(name)
            self._stats_sum[name] = total if prev is None else prev + total
        self._stats_count += n

    def refinement_summary(self) -> dict[str, float]:
        """Mean refinement statistics (``fraction``, ``logvar_min/mean/max``) over all chunks
        sampled since the last reset.

        The one place the accumulated statistics are read back to the host.
        """
        if not self._stats_count:
            return {}
        return {
            name: float(total) / self._stats_count for name, total in self._stats_sum.items()
        }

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
        action_key, state_key = self._tensor_keys.action, self._tensor_keys.state
        if action_key not in normalized and ACTION_KEY not in normalized:
            raise KeyError(
                f"Normalization statistics lack {action_key!r}; got {list(normalized)}."
            )
        self.action_normalizer.fit(normalized.get(action_key, normalized.get(ACTION_KEY)))
        if self.state_normalizer is not None:
            if state_key not in normalized:
                raise KeyError(
                    f"Normalization statistics lack {state_key!r}; got {list(normalized)}."
                )
            self.state_normalizer.fit(normalized[state_key])

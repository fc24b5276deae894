"""What a served policy reads and writes: the announce message and the checking of requests.

:class:`PolicySchema` is derived from the actor: one :class:`InputSpec` per entry the actor
reads (each camera, the state, the instruction), the instruction table when the task encoder
only knows a fixed list (a learned embedding or saved embeddings), the output keys. It writes the
``hello`` message the server sends on connect (:meth:`PolicySchema.hello`) and turns a request
into the tensors of its rows (:meth:`PolicySchema.parse`), or raises :class:`RequestError` naming
the offending entry and the form it must have: the server answers with that error and keeps
serving.

A request holds one observation (each array of the announced ``shape``; the instruction a
``str``) or a batch of ``B`` rows (each array ``[B, *shape]``; the instruction a list of ``B``
``str``); all its entries must agree. Floating entries are cast to float32, the policy's dtype;
images may also be uint8 (0..255), as the cameras give them. Entries the policy does not read
are ignored, as the actor ignores them in-process.

Examples:
    >>> import numpy as np
    >>> from sureflow_rl.modules import SUREFlowActor, SUREFlowConfig
    >>> cfg = SUREFlowConfig.preset("tiny", cameras=(), use_language=False)
    >>> schema = PolicySchema.from_actor(SUREFlowActor(cfg))
    >>> [(spec.name, spec.shape, spec.dtypes) for spec in schema.inputs]
    [('observation.state', (9,), ('float32',))]
    >>> inputs = {"observation": {"state": np.zeros(9)}}
    >>> request = schema.parse({"type": "infer", "inputs": inputs})
    >>> request.rows, request.single, request.tensors[("observation", "state")].shape
    (1, True, torch.Size([1, 9]))
    >>> schema.parse({"type": "infer", "inputs": {"observation": {"state": np.zeros(8)}}})
    Traceback (most recent call last):
    ...
    sureflow_rl.serve.schema.RequestError: observation.state: expected a float32 array of \
shape [9] (one observation) or [B, 9] (B rows), got float64 [8]
"""
from __future__ import annotations

import hashlib
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from sureflow_rl.modules.language import fixed_instructions

from .noise import MAX_NOISE_INDEX, NOISE_MODES, NoiseRow
from .wire import PROTOCOL, PROTOCOL_VERSION, key_name, key_to_wire

__all__ = ["InputSpec", "PolicySchema", "Request", "RequestError", "weights_fingerprint"]

_SEED_RANGE = (-(2**63), 2**64)  # what torch.Generator.manual_seed takes
_MAX_ID_CHARS = 128


class RequestError(ValueError):
    """A request the server answers with an error reply (the message names key and form).

    Attributes:
        key: the offending entry's wire name, or ``None`` for the message as a whole.
        expected: the form it must have.
        code: ``"bad_request"``, ``"malformed"``, ``"too_many_rows"`` or
            ``"unsupported_version"``.
    """

    def __init__(self, key: str | None, expected: str, got: str, *,
                 code: str = "bad_request") -> None:
        where = f"{key}: " if key else ""
        super().__init__(f"{where}expected {expected}, got {got}")
        self.key, self.expected, self.code = key, expected, code


@dataclass(frozen=True)
class InputSpec:
    """One entry the policy reads.

    Attributes:
        key: the tensordict key (a tuple for a nested key).
        kind: ``"image"``, ``"state"`` or ``"instruction"``.
        shape: the shape of one observation's entry (``()`` for the instruction).
        dtypes: the accepted dtypes (``("str",)`` for the instruction).
    """

    key: Any
    kind: str
    shape: tuple[int, ...] = ()
    dtypes: tuple[str, ...] = ("float32",)

    @property
    def name(self) -> str:
        """The wire name (``"observation.image"``)."""
        return key_name(self.key)

    def describe(self) -> str:
        """The expected form, as error replies state it."""
        if self.kind == "instruction":
            return "a str (one observation) or a list of B str (B rows)"
        dims = ", ".join(map(str, self.shape))
        batched = f"[B, {dims}]" if dims else "[B]"
        return (f"a {' or '.join(self.dtypes)} array of shape [{dims}] (one observation) or "
                f"{batched} (B rows)")

    def to_dict(self) -> dict[str, Any]:
        return {"key": key_to_wire(self.key),
                "name": self.name, "kind": self.kind, "shape": list(self.shape),
                "dtypes": list(self.dtypes)}


@dataclass
class Request:
    """A checked request: its rows as tensors with a batch dimension.

    Attributes:
        id: the client's request id, echoed in the reply.
        rows: ``B`` (1 for one observation).
        single: one observation (the reply drops the batch dimension).
        tensors: input key -> ``[B, *shape]`` tensor (cast to float32 except uint8 images).
        instructions: the ``B`` instructions, or ``None`` for a policy without language.
        noise: one :class:`~sureflow_rl.serve.noise.NoiseRow` per row.
    """

    id: Any
    rows: int
    single: bool
    tensors: dict[Any, torch.Tensor]
    instructions: list[str] | None
    noise: list[NoiseRow]

    @property
    def signature(self) -> tuple:
        """The dtypes of the tensors: requests of one signature run as one batch."""
        return tuple((key, t.dtype) for key, t in self.tensors.items())


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"{value.dtype} {list(value.shape)}"
    if isinstance(value, (list, tuple)):
        return f"a list of {len(value)}"
    return type(value).__name__


def _lookup(inputs: Mapping[str, Any], key: Any) -> Any:
    """The entry at ``key`` (nested maps for nested keys), or ``KeyError``."""
    parts = key if isinstance(key, tuple) else (key,)
    node: Any = inputs
    for part in parts:
        if not isinstance(node, Mapping) or part not in node:
            raise KeyError(key)
        node = node[part]
    return node


def _int_list(value: Any, rows: int, key: str, lo: int, hi: int) -> list[int]:
    """``rows`` ints in ``[lo, hi)`` from an int, a list of ints or an integer array."""
    expected = f"{rows} int(s) in [{lo}, {hi}) (a list or an integer array of shape [{rows}])"
    if isinstance(value, np.ndarray) and value.dtype.kind in "iu" and value.ndim <= 1:
        value = value.reshape(-1).tolist()
    elif isinstance(value, int) and not isinstance(value, bool):
        value = [value]
    if (not isinstance(value, list) or len(value) != rows
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)):
        raise RequestError(key, expected, _describe(value))
    bad = [v for v in value if not lo <= v < hi]
    if bad:
        raise RequestError(key, expected, f"{bad[0]}")
    return value


class PolicySchema:
    """The inputs, outputs and announce message of a served actor.

    Args:
        inputs: the entries the actor reads.
        instructions: the fixed instruction table, or ``None`` (any instruction, or no language).
        outputs: ``{"action_chunk": key, "action": key, "refinement": {stat: key}}``.
        hello: the rest of the announce message (policy config, sampling, normalization).
        max_batch: the most rows one request may hold.
    """

    def __init__(self, inputs: list[InputSpec], instructions: list[str] | None,
                 outputs: dict[str, Any], hello: dict[str, Any], max_batch: int = 64) -> None:
        self.inputs = list(inputs)
        self.instructions = None if instructions is None else list(instructions)
        self._known = None if instructions is None else frozenset(instructions)
        self.outputs = outputs
        self._hello = hello
        self.max_batch = int(max_batch)

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_actor(cls, actor, *, max_batch: int = 64) -> PolicySchema:
        """The schema of a :class:`~sureflow_rl.modules.SUREFlowActor`."""
        cfg, keys = actor.config, actor.tensor_keys
        size = cfg.image_size
        inputs = [InputSpec(getattr(keys, cam), "image", (3, size, size), ("uint8", "float32"))
                  for cam in cfg.cameras]
        if actor.state_normalizer is not None:
            inputs.append(InputSpec(keys.state, "state", (cfg.state_dim,)))
        encoder = actor.task_encoder
        instructions = fixed_instructions(encoder)
        if encoder is not None:
            inputs.append(InputSpec(keys.instruction, "instruction", (), ("str",)))
        stats = [k for k in actor.out_keys if k not in (keys.action_chunk, keys.action)]
        outputs = {"action_chunk": keys.action_chunk, "action": keys.action,
                   "refinement": {k[-1] if isinstance(k, tuple) else k: k for k in stats}}
        return cls(inputs, instructions, outputs, _policy_description(actor), max_batch)

    def hello(self, **server: Any) -> dict[str, Any]:
        """The announce message (``server``: the server's limits, e.g. ``max_message_bytes``)."""
        return {
            "type": "hello", "protocol": PROTOCOL, "version": PROTOCOL_VERSION,
            **self._hello,
            "inputs": [spec.to_dict() for spec in self.inputs],
            "instructions": self.instructions,
            "outputs": {"action_chunk": key_to_wire(self.outputs["action_chunk"]),
                        "action": key_to_wire(self.outputs["action"]),
                        "refinement": {n: key_to_wire(k)
                                       for n, k in self.outputs["refinement"].items()}},
            "noise_modes": list(NOISE_MODES), "max_noise_index": MAX_NOISE_INDEX,
            "max_batch": self.max_batch, **server,
        }

    # ------------------------------------------------------------------ requests
    def parse(self, message: Any) -> Request:
        """The checked rows of an ``infer`` request.

        Raises:
            RequestError: the message or one of its entries is not of the expected form.
        """
        if not isinstance(message, Mapping):
            raise RequestError(None, "a msgpack map", _describe(message), code="malformed")
        if message.get("type") != "infer":
            raise RequestError("type", "'infer'", repr(message.get("type")), code="malformed")
        version = message.get("version", PROTOCOL_VERSION)
        if version != PROTOCOL_VERSION:
            raise RequestError("version", f"{PROTOCOL_VERSION} (this server's protocol)",
                               repr(version), code="unsupported_version")
        inputs = message.get("inputs")
        if not isinstance(inputs, Mapping):
            raise RequestError("inputs", "a map of the announced inputs", _describe(inputs))
        values = {}
        for spec in self.inputs:
            try:
                values[spec] = _lookup(inputs, spec.key)
            except KeyError:
                raise RequestError(spec.name, spec.describe(), "nothing (missing)") from None
        single, rows = self._batch_form(values)
        tensors, instructions = {}, None
        for spec, value in values.items():
            if spec.kind == "instruction":
                instructions = self._instructions(spec, value, single, rows)
            else:
                tensors[spec.key] = self._tensor(spec, value, single)
        noise = self._noise(message, rows)
        return Request(request_id(message), rows, single, tensors, instructions, noise)

    def _batch_form(self, values: dict[InputSpec, Any]) -> tuple[bool, int]:
        """``(single, rows)`` from the arrays, which must all agree."""
        forms = {}
        for spec, value in values.items():
            if spec.kind == "instruction":
                forms[spec] = (True, 1) if isinstance(value, str) else (
                    (False, len(value)) if isinstance(value, list) else None)
            elif isinstance(value, np.ndarray) and value.ndim == len(spec.shape):
                forms[spec] = (True, 1)
            elif isinstance(value, np.ndarray) and value.ndim == len(spec.shape) + 1:
                forms[spec] = (False, value.shape[0])
            else:
                forms[spec] = None
            if forms[spec] is None:
                raise RequestError(spec.name, spec.describe(), _describe(value))
        if len(set(forms.values())) > 1:
            first = next(iter(forms))
            for spec, form in forms.items():
                if form != forms[first]:
                    what = "one observation" if forms[first][0] else f"{forms[first][1]} rows"
                    raise RequestError(spec.name, f"{what}, as {first.name}",
                                       _describe(values[spec]))
        single, rows = next(iter(forms.values())) if forms else (True, 1)
        if not 1 <= rows <= self.max_batch:
            raise RequestError("inputs", f"1 to {self.max_batch} rows (the server's "
                               "max_batch)", f"{rows} rows", code="too_many_rows")
        return single, rows

    def _tensor(self, spec: InputSpec, value: np.ndarray, single: bool) -> torch.Tensor:
        shape = tuple(value.shape[0 if single else 1:])
        kind = value.dtype.kind
        accepted = kind == "f" or (kind == "u" and value.dtype.itemsize == 1
                                   and "uint8" in spec.dtypes)
        if shape != spec.shape or not accepted:
            raise RequestError(spec.name, spec.describe(), _describe(value))
        if kind == "f" and not np.isfinite(value).all():
            raise RequestError(spec.name, "finite values", "NaN or inf")
        if kind == "f" and value.dtype != np.float32:
            value = value.astype(np.float32)
        tensor = torch.from_numpy(np.ascontiguousarray(value))
        return tensor.unsqueeze(0) if single else tensor

    def _instructions(self, spec: InputSpec, value: Any, single: bool, rows: int) -> list[str]:
        items = [value] if single else value
        bad = [v for v in items if not isinstance(v, str)]
        if bad:
            raise RequestError(spec.name, spec.describe(), f"a {type(bad[0]).__name__} entry")
        if self._known is not None:
            unknown = [v for v in items if v not in self._known]
            if unknown:
                shown = ", ".join(repr(s) for s in self.instructions[:5])
                more = f", ... ({len(self.instructions)} in all)" if len(
                    self.instructions) > 5 else ""
                raise RequestError(spec.name, f"one of the announced instructions ({shown}{more})",
                                   repr(unknown[0]))
        return list(items)

    def _noise(self, message: Mapping[str, Any], rows: int) -> list[NoiseRow]:
        mode = message.get("noise", "random")
        if mode not in NOISE_MODES:
            raise RequestError("noise", f"one of {list(NOISE_MODES)}", repr(mode))
        seeds, index = message.get("noise_seed"), message.get("noise_index")
        if seeds is None:
            if index is not None:
                raise RequestError("noise_index", "no noise_index without noise_seed",
                                   _describe(index))
            return [NoiseRow(mode)] * rows
        seeds = _int_list(seeds, rows, "noise_seed", *_SEED_RANGE)
        index = ([0] * rows if index is None
                 else _int_list(index, rows, "noise_index", 0, MAX_NOISE_INDEX + 1))
        return [NoiseRow(mode, s, i) for s, i in zip(seeds, index)]


def request_id(message: Any) -> Any:
    """The request's ``id`` if it is an int or a short str (else ``None``): echoed in replies."""
    if not isinstance(message, Mapping):
        return None
    rid = message.get("id")
    if isinstance(rid, bool) or not isinstance(rid, (int, str)):
        return None
    if isinstance(rid, str) and len(rid) > _MAX_ID_CHARS:
        return None
    return rid


def _policy_description(actor) -> dict[str, Any]:
    """The ``policy``, ``sampling`` and ``normalization`` entries of the announce message."""
    def normalizer(norm):
        if norm is None:
            return None
        return {"mode": norm.mode, "fitted": bool(norm.fitted),
                "loc": [float(v) for v in norm.loc.tolist()],
                "scale": [float(v) for v in norm.scale.tolist()]}

    sampling = {name: getattr(actor, name) for name in (
        "flow_steps", "refine_steps", "refine_tau", "refine_eta", "refine_method",
        "renoise_time", "renoise_steps", "candidates", "candidate_selection", "gate",
        "gate_threshold", "gate_min_steps")}
    for name, value in sampling.items():
        if isinstance(value, float) and math.isinf(value):
            sampling[name] = "inf" if value > 0 else "-inf"  # as config.json writes it
    return {
        "policy": {"config": actor.config.to_dict(),
                   "weights_sha256": weights_fingerprint(actor),
                   "noise_row_key": key_to_wire(actor.noise_row_key)},
        "sampling": sampling,
        "normalization": {"action": normalizer(actor.action_normalizer),
                          "state": normalizer(actor.state_normalizer)},
    }


def weights_fingerprint(actor) -> str:
    """SHA-256 of the actor's tensors (names, dtypes, shapes, bytes): the same weights give the
    same hex digest, so a client can tell that a server still serves the policy it knew.

    Examples:
        >>> from sureflow_rl.modules import SUREFlowActor, SUREFlowConfig
        >>> cfg = SUREFlowConfig.preset("tiny", cameras=(), use_language=False)
        >>> actor, copy = SUREFlowActor(cfg), SUREFlowActor(cfg)
        >>> _ = copy.load_state_dict(actor.state_dict())
        >>> digest = weights_fingerprint(actor)
        >>> len(digest), digest == weights_fingerprint(copy)
        (64, True)
        >>> digest == weights_fingerprint(SUREFlowActor(cfg))  # other weights
        False
    """
    digest = hashlib.sha256()
    for name, tensor in sorted(actor.state_dict().items()):
        t = tensor.detach().cpu().contiguous().reshape(-1)
        digest.update(f"{name}:{t.dtype}:{tuple(tensor.shape)}".encode())
        digest.update(t.view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()

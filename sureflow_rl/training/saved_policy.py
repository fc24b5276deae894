"""The saved-policy format: a trained :class:`~sureflow_rl.modules.SUREFlowActor` as a directory.

A saved policy is self-describing and never unpickled when loaded::

    policy/
      config.json              format, format_version, network config, task encoder, keys,
                               normalization modes, sampler settings, instructions, metadata
      model.safetensors        every actor tensor (weights and normalization statistics; a learned
                               task embedding included), frozen text-encoder weights excluded
      instructions.safetensors only with a frozen text encoder (CLIP, MiniLM, a precomputed
                               table): ``embeddings [N, D]``, row ``i`` embeds
                               ``config.json["instructions"][i]``

:func:`save_policy` writes it, :func:`load_policy` rebuilds the actor from it in one call
(from any pipeline: nothing of the training recipe is needed). A frozen text encoder is
referenced by name or path in ``config.json`` (``task_encoder``), never embedded: the policy
loads with the saved instruction embeddings as a
:class:`~sureflow_rl.modules.PrecomputedTaskEncoder` (no CLIP needed), or with
``load_policy(path, task_encoder="original")`` rebuilds the recorded encoder to embed new
instructions.

Training checkpoints (``ckpt_<step>.pt`` of ``recipes/train.py``) are a different format: they
hold the optimizer and RNG state too. :func:`load_policy` refuses them with a message naming the
file; :func:`export_policy` converts one into a saved-policy directory (the EMA weights by
default), :func:`policy_from_checkpoint` rebuilds the actor from one in memory.

:class:`PolicySpec` is the serializable description a policy is built from (network config, task
encoder, keys, normalization): :meth:`PolicySpec.from_dataset` derives it from a demonstration
dataset, :meth:`PolicySpec.build` makes the (untrained) actor. See docs/policy.md.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from sureflow_rl.modules.actor import SUREFlowActor
from sureflow_rl.modules.config import SUREFlowConfig
from sureflow_rl.modules.language import (
    CLIPTextEncoder,
    LearnedTaskEncoder,
    MiniLMTextEncoder,
    PrecomputedTaskEncoder,
    TaskEncoder,
    fixed_instructions,
    make_task_encoder,
)
from sureflow_rl.training.checkpoint import CheckpointManager, load_checkpoint, write_atomic

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "READABLE_VERSIONS",
    "PolicyFormatError",
    "PolicySpec",
    "export_policy",
    "load_policy",
    "load_trained_policy",
    "policy_from_checkpoint",
    "read_policy_config",
    "save_policy",
]

log = logging.getLogger(__name__)

#: ``config.json["format"]`` of a saved policy.
FORMAT = "sureflow_rl.policy"
#: The saved-policy format version this module writes. Version 2 names the sampler settings
#: as :class:`~sureflow_rl.modules.SUREFlowConfig` does (``sampling.refine_tau`` /
#: ``sampling.refine_eta``; version 1 wrote ``tau`` / ``eta``).
FORMAT_VERSION = 2
#: The versions :func:`load_policy` reads (a version-1 policy loads unchanged).
READABLE_VERSIONS = (1, 2)
#: ``config.json["sampling"]`` names of a version-1 policy -> the current names.
_V1_SAMPLING_NAMES = {"tau": "refine_tau", "eta": "refine_eta"}
CONFIG_FILE = "config.json"
MODEL_FILE = "model.safetensors"
INSTRUCTIONS_FILE = "instructions.safetensors"
#: The observation key of the state-only variant (the full simulator state).
STATE_ONLY_KEY = ("observation", "env_obs")


class PolicyFormatError(ValueError):
    """A file or directory is not a saved policy this version reads (the message says why)."""


def _key(value: Any) -> Any:
    """A key read back from JSON: lists become tuples (nested keys), strings stay."""
    return tuple(value) if isinstance(value, (list, tuple)) else value


def _json_key(value: Any) -> Any:
    return list(value) if isinstance(value, tuple) else value


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"not JSON-serializable: {type(obj).__name__} {obj!r}")


# ---------------------------------------------------------------------------- the spec
@dataclasses.dataclass
class PolicySpec:
    """Everything needed to rebuild a policy except its trained tensors.

    Attributes:
        config: the network configuration.
        task_encoder: ``{"kind": ..., "kwargs": {...}}`` for
            :func:`~sureflow_rl.modules.make_task_encoder`, or ``None`` without language.
        image_keys: camera name -> observation key.
        state_key: the proprio / state observation key.
        instructions: the instructions the policy was trained with (indexed by ``task_id``).
        normalization: ``{"action": mode, "state": mode}`` of the actor's normalizers.

    Examples:
        >>> spec = PolicySpec(SUREFlowConfig.preset("tiny", cameras=(), use_language=False))
        >>> actor = spec.build()
        >>> actor.config.chunk, actor.tensor_keys.state
        (10, ('observation', 'state'))
        >>> PolicySpec.from_dict(spec.to_dict()) == spec
        True
    """

    config: SUREFlowConfig
    task_encoder: dict[str, Any] | None = None
    image_keys: dict[str, Any] = dataclasses.field(default_factory=dict)
    state_key: Any = ("observation", "state")
    instructions: list[str] = dataclasses.field(default_factory=list)
    normalization: dict[str, str] = dataclasses.field(
        default_factory=lambda: {"action": "minmax", "state": "meanstd"}
    )

    def __post_init__(self) -> None:
        self.state_key = _key(self.state_key)
        self.image_keys = {str(c): _key(k) for c, k in dict(self.image_keys).items()}
        if not self.image_keys:
            self.image_keys = {c: ("observation", c) for c in self.config.cameras}
        self.instructions = [str(s) for s in self.instructions]

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_dataset(
        cls,
        dataset,
        *,
        preset: str = "cpu",
        task_encoder: str = "learned",
        task_encoder_kwargs: Mapping[str, Any] | None = None,
        state_only: bool = False,
        overrides: Mapping[str, Any] | None = None,
    ) -> PolicySpec:
        """The spec of a policy trained on ``dataset``.

        The action / state sizes, the cameras and the image size come from the dataset: every
        camera of ``("observation", "image")`` / ``("observation", "wrist_image")`` it holds with
        ``("observation", "state")``, or (``state_only``) no camera and the full simulator state
        :data:`STATE_ONLY_KEY`. A ``"learned"`` task encoder gets the dataset's instructions as
        its vocabulary.

        Args:
            dataset: a :class:`~sureflow_rl.data.DemonstrationDataset`.

        Keyword Args:
            preset: a :meth:`SUREFlowConfig.preset` name (``"cpu"``, ``"paper"``, ``"tiny"``).
            task_encoder: ``"learned"``, ``"minilm"``, ``"clip"`` or ``"precomputed"``.
            task_encoder_kwargs: arguments of that encoder (ignored for ``"learned"``).
            state_only: read the simulator state instead of cameras + proprio.
            overrides: any :class:`SUREFlowConfig` field.

        Raises:
            ValueError: the dataset lacks the keys (named), or ``chunk`` is longer than the
                shortest demonstration.

        Examples:
            >>> from sureflow_rl.data import DemonstrationDataset
            >>> ds = DemonstrationDataset.load(f"{demo_dir}/pick")
            >>> spec = PolicySpec.from_dataset(ds, preset="tiny")
            >>> spec.config.cameras, spec.config.image_size, spec.instructions
            (('image',), 32, ['pick the goal'])
        """
        data = dataset.data
        present = set(data.keys(True, True))
        if state_only:
            if STATE_ONLY_KEY not in present:
                raise ValueError(
                    f"state_only=True needs {STATE_ONLY_KEY} in the dataset {dataset.path}."
                )
            state_key: tuple[str, ...] = STATE_ONLY_KEY
            cameras: list[str] = []
        else:
            state_key = ("observation", "state")
            cameras = [c for c in ("image", "wrist_image") if ("observation", c) in present]
            if not cameras:
                raise ValueError(f"No camera images in {dataset.path}; use state_only=True.")
            if state_key not in present:
                raise ValueError(f"The dataset {dataset.path} has no {state_key} entry.")
        if "action" not in present:
            raise ValueError(f"The dataset {dataset.path} has no 'action' entry.")
        fields: dict[str, Any] = dict(
            action_dim=int(data.get("action").shape[-1]),
            state_dim=int(data.get(state_key).shape[-1]),
            cameras=tuple(cameras),
        )
        if cameras:
            fields["image_size"] = int(data.get(("observation", cameras[0])).shape[-1])
        fields.update(dict(overrides or {}))
        config = SUREFlowConfig.preset(preset, **fields)
        shortest = min(s.stop - s.start for s in dataset.episode_slices())
        if config.chunk > shortest:
            raise ValueError(
                f"model chunk={config.chunk} is longer than the shortest demonstration "
                f"({shortest} steps) in {dataset.path}: every chunk of that episode would be "
                "mostly padding."
            )
        kwargs = dict(task_encoder_kwargs or {})
        if task_encoder == "learned":
            kwargs = {
                "vocabulary": list(dataset.instruction_list),
                "embedding_dim": config.task_embedding_dim,
            }
        return cls(
            config=config,
            task_encoder={"kind": str(task_encoder), "kwargs": kwargs},
            image_keys={c: ("observation", c) for c in cameras},
            state_key=state_key,
            instructions=list(dataset.instruction_list),
        )

    @classmethod
    def from_actor(cls, actor: SUREFlowActor) -> PolicySpec:
        """The spec of an existing actor (its task encoder described by name / path)."""
        instructions: list[str] = []
        encoder = None
        te = actor.task_encoder
        if te is not None:
            encoder = _describe_task_encoder(te)
            instructions = fixed_instructions(te)
            if instructions is None:
                # the instructions it has embedded so far
                instructions = list(te._cache) if isinstance(te, TaskEncoder) else []
        norm = {"action": actor.action_normalizer.mode}
        norm["state"] = (
            actor.state_normalizer.mode if actor.state_normalizer is not None else "meanstd"
        )
        keys = actor.tensor_keys
        return cls(
            config=actor.config,
            task_encoder=encoder,
            image_keys={cam: getattr(keys, cam) for cam in actor.config.cameras},
            state_key=keys.state,
            instructions=instructions,
            normalization=norm,
        )

    # ------------------------------------------------------------------ serialization
    def to_dict(self) -> dict[str, Any]:
        """A JSON-serializable dict (nested keys as lists)."""
        return {
            "config": self.config.to_dict(),
            "task_encoder": _jsonable(self.task_encoder),
            "image_keys": {c: _json_key(k) for c, k in self.image_keys.items()},
            "state_key": _json_key(self.state_key),
            "instructions": list(self.instructions),
            "normalization": dict(self.normalization),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PolicySpec:
        """Inverse of :meth:`to_dict`; also reads the ``policy_spec`` of a training checkpoint.

        Raises:
            ValueError: an entry is missing (named) or the network config is invalid.
        """
        if "config" not in data:
            raise ValueError(f"policy spec without a 'config' entry (keys: {sorted(data)}).")
        config = SUREFlowConfig.from_dict(dict(data["config"]))
        enc = data.get("task_encoder")
        instructions = list(data.get("instructions") or [])
        if not instructions and enc and enc.get("kind") == "learned":
            instructions = list(enc.get("kwargs", {}).get("vocabulary", []))
        return cls(
            config=config,
            task_encoder=None if enc is None else {
                "kind": enc["kind"], "kwargs": dict(enc.get("kwargs") or {})
            },
            image_keys=dict(data.get("image_keys") or {}),
            state_key=data.get("state_key", ("observation", "state")),
            instructions=instructions,
            normalization=dict(
                data.get("normalization") or {"action": "minmax", "state": "meanstd"}
            ),
        )

    def normalization_stats(self, dataset) -> dict[Any, Any]:
        """The action / state statistics of ``dataset`` in the form
        :meth:`SUREFlowActor.fit_normalization` takes."""
        from sureflow_rl.data import compute_normalization_stats

        key = self.state_key
        stats = compute_normalization_stats(dataset, keys=(("action",), key))
        name = ".".join(key) if isinstance(key, tuple) else key
        return {"action": stats["action"], key: stats[name]}

    # ------------------------------------------------------------------ building
    def build(self, task_encoder: torch.nn.Module | None = None) -> SUREFlowActor:
        """The (untrained, unfitted) actor this spec describes.

        Args:
            task_encoder: use this encoder instead of building :attr:`task_encoder` (e.g. a
                :class:`~sureflow_rl.modules.PrecomputedTaskEncoder` of saved embeddings).
        """
        config = self.config
        encoder = None
        if config.use_language:
            if task_encoder is not None:
                encoder = task_encoder
            else:
                if not self.task_encoder:
                    raise ValueError("config.use_language=True but the spec has no task_encoder.")
                encoder = make_task_encoder(
                    self.task_encoder["kind"], **dict(self.task_encoder.get("kwargs") or {})
                )
            dim = getattr(encoder, "embedding_dim", config.task_embedding_dim)
            if dim != config.task_embedding_dim:
                config = config.replace(task_embedding_dim=dim)
        return SUREFlowActor(
            config,
            task_encoder=encoder,
            image_keys=self.image_keys,
            state_key=self.state_key,
            action_normalization=self.normalization.get("action", "minmax"),
            state_normalization=self.normalization.get("state", "meanstd"),
        )


def _describe_task_encoder(encoder: torch.nn.Module) -> dict[str, Any]:
    """``{"kind", "kwargs"}`` naming ``encoder`` (frozen models by name / path, no weights)."""
    if isinstance(encoder, LearnedTaskEncoder):
        return {"kind": "learned", "kwargs": {"vocabulary": list(encoder.vocabulary),
                                              "embedding_dim": encoder.embedding_dim}}
    if isinstance(encoder, PrecomputedTaskEncoder):
        return {"kind": "precomputed", "kwargs": {}}
    if isinstance(encoder, CLIPTextEncoder):
        return {"kind": "clip", "kwargs": {
            "model_name_or_path": encoder.model_name_or_path, "backend": encoder.backend,
            "max_length": encoder.max_length, "normalize": encoder.normalize,
        }}
    if isinstance(encoder, MiniLMTextEncoder):
        return {"kind": "minilm", "kwargs": {"batch_size": encoder.batch_size}}
    cls = type(encoder)
    return {"kind": f"{cls.__module__}.{cls.__qualname__}", "kwargs": {}}


@torch.no_grad()
def _instruction_embeddings(encoder: TaskEncoder, instructions: list[str]) -> torch.Tensor:
    """``[N, D]`` embeddings of ``instructions``: the cached ones (what the policy was trained
    and evaluated with) where there are, the others encoded without touching the cache (so that
    saving changes nothing the policy computes next)."""
    cache = getattr(encoder, "_cache", None) or {}
    missing = [s for s in dict.fromkeys(instructions) if s not in cache]
    fresh: dict[str, torch.Tensor] = {}
    if missing:
        if isinstance(encoder, TaskEncoder):
            fresh = dict(zip(missing, encoder._checked_encode(missing)))
        else:
            fresh = dict(zip(missing, encoder(missing)))
    rows = [cache[s] if s in cache else fresh[s] for s in instructions]
    return torch.stack(rows).detach().float().cpu().contiguous()


def _frozen_encoder(actor: SUREFlowActor) -> bool:
    te = actor.task_encoder
    return te is not None and not getattr(te, "trainable", True)


# ---------------------------------------------------------------------------- save
def _ident(t: torch.Tensor) -> tuple:
    return (t.untyped_storage().data_ptr(), t.storage_offset(), tuple(t.shape),
            tuple(t.stride()), t.dtype)


def _actor_state(actor: SUREFlowActor, *, without_task_encoder: bool) -> dict[str, torch.Tensor]:
    """The actor's state_dict, optionally without the task encoder's tensors.

    The actor reaches its modules by two paths (``network.*`` / ``task_encoder.*`` and the
    TensorDict pipelines), so its state_dict holds aliases: the encoder's tensors are recognized
    by identity, not by name.
    """
    state = actor.state_dict()
    if without_task_encoder and actor.task_encoder is not None:
        skip = {_ident(t) for t in actor.task_encoder.state_dict().values()}
        state = {k: v for k, v in state.items() if _ident(v) not in skip}
    return state


def _unique_tensors(state: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """One entry per tensor (safetensors refuses aliases; loading fills them back)."""
    seen: set[tuple] = set()
    out: dict[str, torch.Tensor] = {}
    for name, t in state.items():
        ident = _ident(t)
        if t.numel() and ident in seen:
            continue
        seen.add(ident)
        out[name] = t.detach().cpu().contiguous()
    return out


def save_policy(
    actor: SUREFlowActor,
    directory: str | os.PathLike,
    *,
    spec: PolicySpec | Mapping[str, Any] | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> Path:
    """Writes ``actor`` as a saved-policy directory (see the module docstring for the layout).

    Args:
        actor: the trained actor (its normalizers fitted).
        directory: created when missing; existing policy files in it are replaced.

    Keyword Args:
        spec: the :class:`PolicySpec` the actor was built from (the recorded task encoder and
            instruction list come from it); derived from the actor when omitted.
        metadata: JSON-serializable extras stored under ``config.json["metadata"]`` (e.g. the
            training config and step).

    Returns:
        the directory.

    Raises:
        ValueError: a frozen text encoder but no instruction to save the embeddings of.

    Examples:
        >>> import tempfile
        >>> actor = SUREFlowActor(SUREFlowConfig.preset("tiny", cameras=(), use_language=False))
        >>> path = save_policy(actor, tempfile.mkdtemp())
        >>> sorted(p.name for p in path.iterdir())
        ['config.json', 'model.safetensors']
    """
    from safetensors.torch import save_file

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    if spec is None:
        spec = PolicySpec.from_actor(actor)
    elif not isinstance(spec, PolicySpec):
        spec = PolicySpec.from_dict(spec)
    # the config the actor was built with (a text encoder may have changed task_embedding_dim)
    spec = dataclasses.replace(spec, config=actor.config)
    if spec.task_encoder is None and actor.task_encoder is not None:
        spec = dataclasses.replace(spec, task_encoder=_describe_task_encoder(actor.task_encoder))
    frozen = _frozen_encoder(actor)
    state = _actor_state(actor, without_task_encoder=frozen)
    instructions = list(spec.instructions)
    if frozen:
        te = actor.task_encoder
        if isinstance(te, PrecomputedTaskEncoder) and not instructions:
            instructions = list(te.instructions)
        if not instructions:
            raise ValueError(
                "save_policy: the actor has a frozen text encoder but no instruction is known to "
                "save its embedding: pass spec=PolicySpec(..., instructions=[...])."
            )
        embeddings = _instruction_embeddings(te, instructions)
    config = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        **spec.to_dict(),
        "instructions": instructions,
        "frozen_task_encoder": frozen,
        "sampling": {
            "flow_steps": int(actor.flow_steps),
            "refine_steps": int(actor.refine_steps),
            "refine_tau": float(actor.refine_tau),  # JSON has no inf: written "inf" below
            "refine_eta": None if actor.refine_eta is None else float(actor.refine_eta),
            "refine_method": str(actor.refine_method),
            "renoise_time": float(actor.renoise_time),
            "renoise_steps": int(actor.renoise_steps),
        },
        "tensor_keys": _jsonable(dataclasses.asdict(actor.tensor_keys)),
        "metadata": _jsonable(dict(metadata or {})),
    }
    if config["sampling"]["refine_tau"] == float("inf"):
        config["sampling"]["refine_tau"] = "inf"
    tensors = _unique_tensors(state)
    write_atomic(directory / MODEL_FILE,
                  lambda p: save_file(tensors, str(p), metadata={"format": FORMAT}))
    if frozen:
        write_atomic(directory / INSTRUCTIONS_FILE,
                      lambda p: save_file({"embeddings": embeddings}, str(p)))
    elif (directory / INSTRUCTIONS_FILE).exists():
        (directory / INSTRUCTIONS_FILE).unlink()
    write_atomic(directory / CONFIG_FILE,
                  lambda p: p.write_text(json.dumps(config, indent=2) + "\n"))
    return directory


# ---------------------------------------------------------------------------- load
def _is_training_checkpoint(path: Path) -> bool:
    if path.is_file():
        return path.suffix == ".pt"
    if path.is_dir():
        return any(path.glob("ckpt_*.pt")) or any((path / "checkpoints").glob("ckpt_*.pt"))
    return False


def _checkpoint_refusal(path: Path) -> PolicyFormatError:
    return PolicyFormatError(
        f"{path} is a training checkpoint (recipes/train.py: ckpt_<step>.pt with optimizer and "
        "RNG state), not a saved policy. Convert it once with "
        f"sureflow_rl.export_policy({str(path)!r}, out_dir) (EMA weights by default) and "
        "load_policy(out_dir), or rebuild the actor in memory with policy_from_checkpoint(...)."
    )


def _read_config(directory: Path) -> dict[str, Any]:
    path = directory / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: {directory} is not a saved policy.")
    try:
        config = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise PolicyFormatError(f"{path} is not readable JSON: {err}") from err
    found = config.get("format") if isinstance(config, dict) else None
    if found != FORMAT:
        raise PolicyFormatError(
            f"{path} does not describe a sureflow_rl policy (format={found!r}, expected "
            f"{FORMAT!r})."
        )
    version = config.get("format_version")
    if version not in READABLE_VERSIONS or isinstance(version, bool):
        hint = (
            "it was written by a newer sureflow_rl: upgrade sureflow_rl to load it"
            if isinstance(version, int) and version > FORMAT_VERSION
            else "re-export it from its training checkpoint with export_policy(...)"
        )
        raise PolicyFormatError(
            f"{path} has format_version={version!r}; this sureflow_rl reads format_version "
            f"{', '.join(map(str, READABLE_VERSIONS))}: {hint}."
        )
    if version == 1 and isinstance(config.get("sampling"), dict):
        sampling = config["sampling"]
        config["sampling"] = {_V1_SAMPLING_NAMES.get(k, k): v for k, v in sampling.items()}
    return config


def _load_tensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing from the saved policy.")
    try:
        return load_file(str(path))
    except Exception as err:  # safetensors raises its own SafetensorError (not an OSError)
        raise PolicyFormatError(f"{path} is corrupt or not a safetensors file: {err}") from err


def _load_state(actor: SUREFlowActor, tensors: Mapping[str, torch.Tensor], path: Path,
                without_task_encoder: bool) -> None:
    expected = _actor_state(actor, without_task_encoder=without_task_encoder)
    unexpected = sorted(set(tensors) - set(expected))
    if unexpected:
        raise PolicyFormatError(f"{path} holds tensors the policy does not have: {unexpected[:5]}")
    # a missing name is fine when it aliases a loaded tensor (the same storage)
    loaded = {(v.untyped_storage().data_ptr(), v.storage_offset())
              for k, v in expected.items() if k in tensors}
    missing = [k for k, v in expected.items() if k not in tensors
               and (v.untyped_storage().data_ptr(), v.storage_offset()) not in loaded]
    if missing:
        raise PolicyFormatError(f"{path} lacks the tensors {missing[:5]} ({len(missing)} in all).")
    for name, t in tensors.items():
        if tuple(t.shape) != tuple(expected[name].shape):
            raise PolicyFormatError(
                f"{path}: tensor {name!r} has shape {tuple(t.shape)}, the policy described by "
                f"{CONFIG_FILE} expects {tuple(expected[name].shape)}."
            )
    actor.load_state_dict(dict(tensors), strict=False)


def load_policy(
    path: str | os.PathLike,
    *,
    device: str | torch.device = "cpu",
    task_encoder: str | torch.nn.Module = "saved",
) -> SUREFlowActor:
    """Rebuilds a saved policy (weights, normalization, keys, sampler settings), in eval mode.

    Nothing is unpickled: ``config.json`` is JSON and the tensors are read with
    ``safetensors.torch.load_file``.

    Args:
        path: a saved-policy directory (or a training run directory holding one in ``policy/``).

    Keyword Args:
        device: where to put the actor.
        task_encoder: with a frozen text encoder, ``"saved"`` (default) loads the saved
            instruction embeddings as a :class:`~sureflow_rl.modules.PrecomputedTaskEncoder`
            (no text model needed; only the trained instructions are known); ``"original"``
            rebuilds the recorded encoder (e.g. CLIP from its name or path) to embed new
            instructions; a module is used as given. Ignored for a learned task embedding.

    Raises:
        FileNotFoundError: a file of the policy is missing (named).
        PolicyFormatError: a training checkpoint (use :func:`export_policy`), another format
            version, or a corrupt / inconsistent file (named).

    Examples:
        >>> import tempfile
        >>> actor = SUREFlowActor(SUREFlowConfig.preset("tiny", cameras=(), use_language=False))
        >>> loaded = load_policy(save_policy(actor, tempfile.mkdtemp()))
        >>> loaded.config == actor.config
        True
    """
    path = Path(path)
    if path.is_dir() and not (path / CONFIG_FILE).exists() and (path / "policy").is_dir():
        path = path / "policy"  # a training run directory: recipes/train.py writes it there
    if not path.exists():
        raise FileNotFoundError(f"No saved policy at {path}.")
    if not (path / CONFIG_FILE).exists() and _is_training_checkpoint(path):
        raise _checkpoint_refusal(path)
    if path.is_file():
        raise PolicyFormatError(
            f"{path} is a file; a saved policy is a directory holding {CONFIG_FILE} and "
            f"{MODEL_FILE}."
        )
    config = _read_config(path)
    try:
        spec = PolicySpec.from_dict(config)
    except (ValueError, TypeError, KeyError) as err:
        raise PolicyFormatError(f"{path / CONFIG_FILE}: {err}") from err
    frozen = bool(config.get("frozen_task_encoder"))
    encoder = None
    if frozen and spec.config.use_language:
        if isinstance(task_encoder, torch.nn.Module):
            encoder = task_encoder
        elif task_encoder == "saved" or (
            task_encoder == "original" and (spec.task_encoder or {}).get("kind") == "precomputed"
        ):  # a precomputed table is its saved embeddings
            emb = _load_tensors(path / INSTRUCTIONS_FILE).get("embeddings")
            names = list(config.get("instructions") or [])
            if emb is None or emb.ndim != 2 or emb.shape[0] != len(names):
                raise PolicyFormatError(
                    f"{path / INSTRUCTIONS_FILE} must hold 'embeddings' [N, D] with one row per "
                    f"instruction of {CONFIG_FILE} ({len(names)})."
                )
            encoder = PrecomputedTaskEncoder(dict(zip(names, emb)))
        elif task_encoder == "original":
            encoder = None  # spec.build makes the recorded one
        else:
            raise ValueError(
                f"task_encoder={task_encoder!r}; valid: 'saved', 'original' or a TaskEncoder."
            )
    try:
        actor = spec.build(task_encoder=encoder)
    except ValueError as err:
        raise PolicyFormatError(f"{path / CONFIG_FILE}: {err}") from err
    if actor.config != spec.config:
        raise PolicyFormatError(
            f"the task encoder embeds into {actor.config.task_embedding_dim} dimensions, the "
            f"policy of {path} was trained with {spec.config.task_embedding_dim}."
        )
    _load_state(actor, _load_tensors(path / MODEL_FILE), path / MODEL_FILE, frozen)
    sampling = dict(config.get("sampling") or {})
    if sampling:
        tau = sampling.get("refine_tau")
        try:
            actor.set_sampling(
                flow_steps=sampling.get("flow_steps"),
                refine_steps=sampling.get("refine_steps"),
                refine_tau=float(tau) if tau is not None else None,  # float("inf") from "inf"
                refine_eta=sampling.get("refine_eta"),
                # a config.json without the method was written by Alg. 1's sampler: "paper"
                refine_method=sampling.get("refine_method", "paper"),
                renoise_time=sampling.get("renoise_time"),
                renoise_steps=sampling.get("renoise_steps"),
            )
        except ValueError as err:
            raise PolicyFormatError(f"{path / CONFIG_FILE}: sampling: {err}") from err
    keys = config.get("tensor_keys")
    if keys:
        try:
            actor.set_keys(**{k: _key(v) for k, v in keys.items()})
        except ValueError as err:
            raise PolicyFormatError(f"{path / CONFIG_FILE}: tensor_keys: {err}") from err
    return actor.to(device).eval()


def read_policy_config(path: str | os.PathLike) -> dict[str, Any]:
    """``config.json`` of a saved policy (checked like :func:`load_policy` does)."""
    path = Path(path)
    if path.is_dir() and not (path / CONFIG_FILE).exists() and (path / "policy").is_dir():
        path = path / "policy"
    return _read_config(path)


# ---------------------------------------------------------------------------- checkpoints
def policy_from_checkpoint(
    checkpoint: str | os.PathLike | Mapping[str, Any],
    *,
    use_ema: bool = True,
    device: str | torch.device = "cpu",
) -> tuple[SUREFlowActor, dict[str, Any]]:
    """Rebuilds the actor of a training checkpoint (``torch.load(weights_only=True)``).

    Args:
        checkpoint: a ``ckpt_<step>.pt`` file, a run / ``checkpoints`` directory (its newest
            readable checkpoint), or an already loaded checkpoint dict.

    Keyword Args:
        use_ema: the EMA weights (what the training recipe evaluates) instead of the raw ones.
        device: where to put the actor.

    Returns:
        ``(actor in eval mode, checkpoint payload)``.

    Raises:
        FileNotFoundError: no (readable) checkpoint there.
        RuntimeError: the file is not a readable training checkpoint (names it).
    """

    if isinstance(checkpoint, Mapping):
        payload = dict(checkpoint)
    else:
        path = Path(checkpoint)
        if path.is_dir():
            directory = path / "checkpoints" if (path / "checkpoints").is_dir() else path
            payload = CheckpointManager(directory).load_latest(map_location=device)
            if payload is None:
                raise FileNotFoundError(f"No readable checkpoint in {directory}.")
        else:
            payload = load_checkpoint(path, map_location=device)
    where = payload.get("_path", "the checkpoint")
    for key in ("policy_spec", "ema" if use_ema else "actor"):
        if key not in payload:
            raise RuntimeError(f"{where} has no {key!r} entry: not a recipes/train.py checkpoint.")
    actor = PolicySpec.from_dict(payload["policy_spec"]).build()
    if use_ema:
        # torch.optim.swa_utils.AveragedModel keeps the averaged copy under "module."
        state = {k[len("module."):]: v for k, v in payload["ema"].items()
                 if k.startswith("module.")}
    else:
        state = payload["actor"]
    actor.load_state_dict(state)
    return actor.to(device).eval(), payload


def export_policy(
    checkpoint: str | os.PathLike | Mapping[str, Any],
    out_dir: str | os.PathLike,
    *,
    use_ema: bool = True,
    instructions: list[str] | None = None,
) -> Path:
    """Converts a training checkpoint into a saved-policy directory.

    Args:
        checkpoint: as :func:`policy_from_checkpoint`.
        out_dir: the saved-policy directory to write.

    Keyword Args:
        use_ema: export the EMA weights (default: what the training recipe evaluates).
        instructions: the instructions to save the embeddings of, for a frozen text encoder;
            defaults to those the checkpoint's policy spec records (checkpoints whose spec has
            none need it).

    Returns:
        ``out_dir``; its ``config.json["metadata"]`` records the checkpoint path, step, whether
        the EMA weights were exported and the training config.
    """
    actor, payload = policy_from_checkpoint(checkpoint, use_ema=use_ema)
    spec = PolicySpec.from_dict(payload["policy_spec"])
    if instructions is not None:
        spec = dataclasses.replace(spec, instructions=list(instructions))
    table = isinstance(actor.task_encoder, PrecomputedTaskEncoder)  # knows its instructions
    if _frozen_encoder(actor) and not spec.instructions and not table:
        raise ValueError(
            f"export_policy: {payload.get('_path', 'the checkpoint')} has a frozen text encoder "
            "but its policy spec records no instruction: pass instructions=[...] (the training "
            "instructions) to save their embeddings."
        )
    metadata = {
        "source_checkpoint": str(payload.get("_path", checkpoint)) if not isinstance(
            checkpoint, Mapping) else payload.get("_path"),
        "step": int(payload.get("step", -1)),
        "use_ema": bool(use_ema),
        "config": payload.get("config"),
    }
    return save_policy(actor, out_dir, spec=spec, metadata=metadata)



def load_trained_policy(
    path: str | os.PathLike, *, use_ema: bool = True, device: str | torch.device = "cpu",
    task_encoder: str | TaskEncoder = "saved",
) -> tuple[SUREFlowActor, dict[str, Any]]:
    """The actor of a saved-policy directory, a run directory or a training checkpoint, with
    the training config it was trained with.

    A saved policy (a directory holding ``config.json``) loads with :func:`load_policy`
    (``task_encoder`` as there: ``"saved"`` knows only the trained instructions,
    ``"original"`` rebuilds the frozen text encoder, which LIBERO-PRO's reworded instructions
    need); its metadata (written by the :class:`~sureflow_rl.training.Trainer` or
    :func:`export_policy`) gives the training config and step. A run directory or a
    ``ckpt_<step>.pt`` loads the (newest) training checkpoint with
    :func:`policy_from_checkpoint` (``use_ema`` picks the weights).

    Args:
        path: a saved-policy directory, a run directory or a training checkpoint file.

    Keyword Args:
        use_ema: the EMA weights of a checkpoint (a saved policy holds only those).
        device: where to put the actor.
        task_encoder: as in :func:`load_policy` (saved policies only).

    Returns:
        ``(actor in eval mode, payload)``: ``payload`` has ``config`` (the training config),
        ``step``, ``policy_spec`` and ``_path``.

    Raises:
        ValueError: ``use_ema=False`` for a saved policy.
        PolicyFormatError: a saved policy without ``metadata.config``.

    Examples:
        >>> import tempfile
        >>> actor = SUREFlowActor(SUREFlowConfig.preset("tiny", cameras=(), use_language=False))
        >>> path = save_policy(actor, tempfile.mkdtemp(),
        ...                    metadata={"step": 4, "config": {"seed": 0}})
        >>> loaded, payload = load_trained_policy(path)
        >>> payload["step"], payload["config"], loaded.training
        (4, {'seed': 0}, False)
    """
    p = Path(path)
    if (p / CONFIG_FILE).is_file():
        if not use_ema:
            raise ValueError(
                f"use_ema=False: {p} is a saved policy (one set of weights); give the run's "
                "checkpoints directory or a checkpoint file to load the raw weights."
            )
        actor = load_policy(p, device=device, task_encoder=task_encoder)
        meta = read_policy_config(p).get("metadata") or {}
        if not meta.get("config"):
            raise PolicyFormatError(
                f"{p / CONFIG_FILE} has no metadata.config (the training config the policy was "
                "trained with): load the run's checkpoint instead."
            )
        payload = {"config": meta["config"], "step": int(meta.get("step", -1)),
                   "policy_spec": PolicySpec.from_actor(actor).to_dict(), "_path": str(p)}
        return actor, payload
    return policy_from_checkpoint(p, use_ema=use_ema, device=device)

"""The wire format of :mod:`sureflow_rl.serve`: msgpack messages, numpy arrays as plain maps.

Every message is one binary websocket frame holding one msgpack map. A numpy array travels as the
map ``{"__ndarray__": True, "dtype": <numpy dtype string>, "shape": [...], "data": <bytes>}``
(the layout of openpi's ``msgpack_numpy``, with string keys), so a client needs msgpack and numpy
only. Only boolean, integer and floating dtypes are accepted (``object``, structured, sub-array and
string dtypes are refused on both ends) and nothing is ever unpickled: decoding a message builds
dicts, lists, strings, numbers and numpy arrays, nothing else.

The optional dependencies (``msgpack``, ``websockets``) are imported when first needed, through
:func:`require`, so ``import sureflow_rl.serve`` works without them.

Examples:
    >>> import numpy as np
    >>> data = pack({"state": np.arange(3, dtype=np.float32), "name": "lift"})
    >>> out = unpack(data)
    >>> out["state"], out["state"].dtype, out["name"]
    (array([0., 1., 2.], dtype=float32), dtype('float32'), 'lift')
    >>> pack({"x": np.array([object()])})
    Traceback (most recent call last):
    ...
    TypeError: cannot send an array of dtype object: only bool, integer and floating arrays travel
"""
from __future__ import annotations

import importlib
import math
import re
from collections.abc import Mapping, Sequence
from types import ModuleType
from typing import Any

import numpy as np

__all__ = [
    "NDARRAY_TAG",
    "PROTOCOL",
    "PROTOCOL_VERSION",
    "ServeError",
    "WireError",
    "key_from_wire",
    "key_name",
    "key_to_wire",
    "pack",
    "require",
    "unpack",
]

#: ``hello["protocol"]``: what a server of this package speaks.
PROTOCOL = "sureflow_rl.serve"
#: ``hello["version"]``: raised on any change a client of the previous version would misread.
PROTOCOL_VERSION = 1
#: The key that marks a map as an encoded numpy array.
NDARRAY_TAG = "__ndarray__"
_ARRAY_FIELDS = frozenset({NDARRAY_TAG, "dtype", "shape", "data"})
# byte order, then kind and size: bool, signed / unsigned integers, floats; nothing else
_DTYPE = re.compile(r"^[<>|=]?(b1|[iu][1248]|f[248])$")
_MAX_DIMS = 32


def require(module: str) -> ModuleType:
    """Imports an optional dependency of :mod:`sureflow_rl.serve`.

    Raises:
        ImportError: it is not installed (the message says how to install it).
    """
    try:
        return importlib.import_module(module)
    except ImportError as err:
        top = module.split(".")[0]
        raise ImportError(
            f"sureflow_rl.serve needs {top!r}, which is not installed: "
            "pip install 'sureflow_rl[serve]'"
        ) from err


class WireError(ValueError):
    """A payload that is not a message of this protocol (not msgpack, a bad array map...)."""


class ServeError(RuntimeError):
    """An error reply of the server, raised by the client.

    Attributes:
        code: ``"malformed"``, ``"bad_request"``, ``"too_many_rows"``, ``"unsupported_version"``
            or ``"internal"``.
        key: the offending entry (``"observation.state"``, ``"noise_seed"``...), or ``None``.
        expected: the form that entry must have, or ``None``.
    """

    def __init__(self, message: str, *, code: str, key: str | None = None,
                 expected: str | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.key = key
        self.expected = expected


def key_name(key: Any) -> str:
    """The wire name of a tensordict key: its parts joined by dots.

    Examples:
        >>> key_name(("observation", "image")), key_name("language_instruction")
        ('observation.image', 'language_instruction')
    """
    return ".".join(key) if isinstance(key, tuple) else str(key)


def key_to_wire(key: Any) -> list[str]:
    """A tensordict key in the announce message's list form (one entry per part).

    Examples:
        >>> key_to_wire(("observation", "image")), key_from_wire(["noise_row"])
        (['observation', 'image'], 'noise_row')
    """
    return list(key) if isinstance(key, tuple) else [key]


def key_from_wire(parts: Sequence[str]) -> Any:
    """The tensordict key of the list form :func:`key_to_wire` writes."""
    return parts[0] if len(parts) == 1 else tuple(parts)


def _encode(obj: Any) -> Any:
    """msgpack's ``default``: numpy arrays and scalars as array maps; anything else refused."""
    if isinstance(obj, np.generic):
        obj = np.asarray(obj)
    if isinstance(obj, np.ndarray):
        dtype = obj.dtype
        if dtype.subdtype is not None or not _DTYPE.match(dtype.str):
            raise TypeError(
                f"cannot send an array of dtype {dtype}: only bool, integer and floating arrays "
                "travel"
            )
        return {NDARRAY_TAG: True, "dtype": dtype.str, "shape": list(obj.shape),
                "data": np.ascontiguousarray(obj).tobytes()}
    raise TypeError(
        f"cannot send a {type(obj).__name__}: messages hold maps, lists, str, numbers, bytes and "
        "numpy arrays"
    )


def _decode_array(obj: dict[str, Any]) -> np.ndarray:
    if set(obj) != _ARRAY_FIELDS:
        raise WireError(f"an array map must have exactly the fields {sorted(_ARRAY_FIELDS)}, got "
                        f"{sorted(obj)}.")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if not isinstance(dtype, str) or not _DTYPE.match(dtype):
        raise WireError(f"array dtype {dtype!r} is refused: only bool, integer and floating "
                        "dtypes (e.g. '<f4', '|u1') travel.")
    if (not isinstance(shape, list) or len(shape) > _MAX_DIMS
            or not all(isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape)):
        raise WireError(f"array shape {shape!r} must be a list of at most {_MAX_DIMS} "
                        "non-negative ints.")
    if not isinstance(data, bytes):
        raise WireError(f"array data must be bytes, got {type(data).__name__}.")
    dt = np.dtype(dtype)
    if len(data) != math.prod(shape) * dt.itemsize:
        raise WireError(f"array of dtype {dtype} and shape {shape} needs "
                        f"{math.prod(shape) * dt.itemsize} bytes of data, got {len(data)}.")
    # a copy: frombuffer's view is read-only (torch.from_numpy warns on it) and native-endian
    # after astype, whatever the sender's byte order
    return np.frombuffer(data, dtype=dt).reshape(shape).astype(dt.newbyteorder("="))


def _decode_map(obj: dict[str, Any]) -> Any:
    return _decode_array(obj) if NDARRAY_TAG in obj else obj


def _refuse_ext(code: int, data: bytes) -> Any:
    raise WireError(f"msgpack extension type {code} is refused: messages hold plain values only.")


def pack(message: Mapping[str, Any]) -> bytes:
    """One message as msgpack bytes (numpy arrays as array maps).

    Raises:
        TypeError: the message holds something that does not travel (an object array, a tensor,
            a custom object...).
    """
    msgpack = require("msgpack")
    return msgpack.packb(message, default=_encode, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """Decodes one message (array maps back to numpy arrays).

    Raises:
        WireError: ``data`` is not one msgpack value of this protocol (the message says why).
    """
    msgpack = require("msgpack")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"a message is a binary frame of msgpack, got {type(data).__name__} "
                        "(a text frame?).")
    try:
        return msgpack.unpackb(data, raw=False, object_hook=_decode_map, ext_hook=_refuse_ext,
                               strict_map_key=True, use_list=True)
    except WireError:
        raise
    except (ValueError, TypeError, msgpack.UnpackException) as err:
        # ExtraData, FormatError and StackError are ValueErrors; non-str map keys a TypeError
        raise WireError(f"not a msgpack message: {type(err).__name__}: {err}") from err

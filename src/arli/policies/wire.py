"""msgpack with numpy arrays in the wire format of openpi-client's `msgpack_numpy`.

An array travels as a map `{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str,
b"shape": [dims]}` and a numpy scalar as `{b"__npgeneric__": True, b"data": value, b"dtype": ...}`;
everything else is plain msgpack (binary type on). Decoding also accepts the same maps with str keys.
Object, void and complex dtypes are refused both ways (nothing is ever unpickled), and a decoded
array's byte count must match its shape and dtype exactly. Decoded arrays are read-only views of
the message.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

_REFUSED_KINDS = "VOc"


class WireError(ValueError):
    """A message that does not decode (malformed msgpack, a bad array map)."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, (np.ndarray, np.generic)) and obj.dtype.kind in _REFUSED_KINDS:
        raise TypeError(f"cannot send arrays of dtype {obj.dtype}")
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": np.ascontiguousarray(obj).tobytes(), b"dtype": obj.dtype.str,
                b"shape": list(obj.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    if hasattr(obj, "__array__"):  # jax arrays and the like
        return _encode(np.asarray(obj))
    raise TypeError(f"cannot send {type(obj).__name__}")


def _field(obj: dict, name: str) -> Any:
    for k in (name.encode(), name):
        if k in obj:
            return obj[k]
    raise WireError(f"array map without {name!r}")


def _dtype(obj: dict) -> np.dtype:
    try:
        dt = np.dtype(_field(obj, "dtype"))
    except TypeError as err:
        raise WireError(f"bad dtype in array map: {err}") from err
    if dt.kind in _REFUSED_KINDS:
        raise WireError(f"arrays of dtype {dt} are not accepted")
    return dt


def _decode(obj: dict) -> Any:
    if obj.get(b"__ndarray__", obj.get("__ndarray__")):
        dt, data, shape = _dtype(obj), _field(obj, "data"), _field(obj, "shape")
        if not isinstance(data, bytes) or not isinstance(shape, (list, tuple)) or not all(
            isinstance(n, int) and not isinstance(n, bool) and n >= 0 for n in shape
        ):
            raise WireError("array map needs bytes data and a list of non-negative int dims")
        n = int(np.prod(shape, dtype=np.int64))
        if n * dt.itemsize != len(data):
            raise WireError(f"array of shape {tuple(shape)} and dtype {dt} needs {n * dt.itemsize} bytes, got {len(data)}")
        return np.frombuffer(data, dtype=dt, count=n).reshape(shape)
    if obj.get(b"__npgeneric__", obj.get("__npgeneric__")):
        try:
            return _dtype(obj).type(_field(obj, "data"))
        except (TypeError, ValueError, OverflowError) as err:
            raise WireError(f"bad numpy scalar: {err}") from err
    return obj


def pack(obj: Any) -> bytes:
    """msgpack bytes of `obj` (dicts, lists, numbers, strings, numpy/jax arrays)."""
    return msgpack.packb(obj, default=_encode, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """Inverse of `pack`; a WireError for anything that is not a well-formed message."""
    try:
        return msgpack.unpackb(data, object_hook=_decode, raw=False, strict_map_key=False)
    except WireError:
        raise
    except Exception as err:  # msgpack raises several types for truncated or invalid input
        raise WireError(f"not a msgpack message ({type(err).__name__}: {err})") from err

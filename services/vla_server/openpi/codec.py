"""openpi's wire format, msgpack-numpy, without pickle.

An ndarray travels as ``{b"__ndarray__": True, b"data": raw bytes, b"dtype": dtype.str, b"shape": shape}``,
a numpy scalar as ``{b"__npgeneric__": True, b"data": item, b"dtype": dtype.str}``; only bool, integer
and float dtypes cross the wire, so nothing is ever unpickled.
"""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np

from services.common.errors import DecodeError

_WIRE_KINDS = "biuf"  # no object, void or complex arrays: nothing on the wire is pickled


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray | np.generic) and obj.dtype.kind not in _WIRE_KINDS:
        raise TypeError(f"unsupported dtype on the wire: {obj.dtype}")
    if isinstance(obj, np.ndarray):
        arr = np.ascontiguousarray(obj)
        return {b"__ndarray__": True, b"data": arr.tobytes(), b"dtype": arr.dtype.str, b"shape": list(arr.shape)}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    raise TypeError(f"cannot pack {type(obj).__name__}")


def _unpack_hook(obj: dict[Any, Any]) -> Any:
    if b"__ndarray__" in obj:
        dtype = _wire_dtype(obj.get(b"dtype"))
        shape = tuple(int(d) for d in obj.get(b"shape", ()))
        data = obj.get(b"data", b"")
        n = int(np.prod(shape, dtype=np.int64)) if shape else 1
        if not isinstance(data, bytes) or any(d < 0 for d in shape) or len(data) != n * dtype.itemsize:
            raise DecodeError("ndarray", f"data does not match shape {list(shape)} of {dtype}")
        return np.frombuffer(data, dtype=dtype).reshape(shape)
    if b"__npgeneric__" in obj:
        return _wire_dtype(obj.get(b"dtype")).type(obj.get(b"data"))
    return obj


def _wire_dtype(value: Any) -> np.dtype:
    try:
        dtype = np.dtype(value.decode() if isinstance(value, bytes) else str(value))
    except TypeError as exc:
        raise DecodeError("ndarray.dtype", f"bad dtype {value!r}") from exc
    if dtype.kind not in _WIRE_KINDS:
        raise DecodeError("ndarray.dtype", f"unsupported dtype {dtype}")
    return dtype


def packb(obj: Any) -> bytes:
    """msgpack with numpy arrays, byte-compatible with ``openpi_client.msgpack_numpy.packb``."""
    return msgpack.packb(obj, default=_pack_default)


def unpackb(data: bytes) -> Any:
    """Inverse of :func:`packb`; malformed input raises :class:`DecodeError`."""
    try:
        return msgpack.unpackb(data, object_hook=_unpack_hook)
    except DecodeError:
        raise
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
        raise DecodeError("frame", f"not msgpack-numpy ({type(exc).__name__}: {exc})") from None

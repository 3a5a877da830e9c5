"""Tensor and image codecs for the wire (DESIGN §3): raw little-endian bytes, RGB8 or JPEG.

Every failure raises :class:`DecodeError` naming the field, so servers can answer INVALID_ARGUMENT.
"""

from __future__ import annotations

import io
import threading
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any

import numpy as np

from services.common.errors import DecodeError
from services.common.proto_gen.dexmode.v1 import tensor_pb2

# Little-endian dtypes allowed on the wire. bfloat16 travels as its raw 16 bits (decoded to uint16 view).
_DTYPES: dict[str, np.dtype] = {
    "float32": np.dtype("<f4"),
    "float16": np.dtype("<f2"),
    "float64": np.dtype("<f8"),
    "int32": np.dtype("<i4"),
    "int64": np.dtype("<i8"),
    "uint8": np.dtype("u1"),
    "bool": np.dtype("?"),
    "bfloat16": np.dtype("<u2"),
}
MAX_TENSOR_ELEMENTS = 1 << 26


def encode_tensor(array: np.ndarray, dtype: str | None = None) -> tensor_pb2.Tensor:
    """Encode an array as a ``Tensor`` (C order, little endian)."""
    arr = np.asarray(array)
    name = dtype or arr.dtype.name
    if name not in _DTYPES:
        raise DecodeError("tensor.dtype", f"unsupported dtype {name!r}; expected one of {sorted(_DTYPES)}")
    wire = np.ascontiguousarray(arr, dtype=_DTYPES[name])
    return tensor_pb2.Tensor(shape=list(wire.shape), dtype=name, data=wire.tobytes())


def decode_tensor(
    msg: tensor_pb2.Tensor,
    field: str = "tensor",
    *,
    shape: Sequence[int | None] | None = None,
    dtype: str | None = None,
    finite: bool = False,
) -> np.ndarray:
    """Decode a ``Tensor``; optionally check its shape (None = any size), dtype and finiteness.

    Returns a writable array that owns its memory.
    """
    if msg.dtype not in _DTYPES:
        raise DecodeError(f"{field}.dtype", f"unsupported dtype {msg.dtype!r}; expected one of {sorted(_DTYPES)}")
    if dtype is not None and msg.dtype != dtype:
        raise DecodeError(f"{field}.dtype", f"expected {dtype}, got {msg.dtype}")
    dims = tuple(int(d) for d in msg.shape)
    if any(d < 0 for d in dims):
        raise DecodeError(f"{field}.shape", f"negative dimension in {list(dims)}")
    n = int(np.prod(dims, dtype=np.int64)) if dims else 1
    if n > MAX_TENSOR_ELEMENTS:
        raise DecodeError(f"{field}.shape", f"{n} elements exceeds the limit of {MAX_TENSOR_ELEMENTS}")
    dt = _DTYPES[msg.dtype]
    data = msg.data  # every read of a bytes field copies it out of the message: read it once
    if len(data) != n * dt.itemsize:
        raise DecodeError(
            f"{field}.data", f"{len(data)} bytes do not match shape {list(dims)} of {msg.dtype} ({n * dt.itemsize})"
        )
    if shape is not None and not _shape_matches(shape, dims):
        want = ["*" if s is None else s for s in shape]
        raise DecodeError(f"{field}.shape", f"expected {want}, got {list(dims)}")
    arr = np.frombuffer(data, dtype=dt).reshape(dims).astype(dt.newbyteorder("="), copy=True)
    if finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise DecodeError(field, "contains NaN or Inf")
    return arr


def _shape_matches(want: Sequence[int | None], dims: tuple[int, ...]) -> bool:
    return len(want) == len(dims) and all(w is None or w == d for w, d in zip(want, dims, strict=True))


def encode_image(rgb: np.ndarray, encoding: str = "raw", quality: int = 90) -> tensor_pb2.Image:
    """Encode an ``[H, W, 3]`` uint8 frame as raw RGB8 or JPEG."""
    msg = tensor_pb2.Image()
    encode_images_into({"image": msg}, {"image": rgb}, encoding, quality)
    return msg


def encode_images_into(dst: Any, frames: Mapping[str, np.ndarray], encoding: str = "raw", quality: int = 90) -> None:
    """Encode ``frames`` into the ``Image`` messages ``dst[name]`` (a proto map or a dict of messages), in place.

    In place, because a message passed to a constructor is copied whole (450 KB for three raw 224² frames).
    JPEG frames are encoded in parallel on a small shared pool (PIL releases the GIL while it compresses).
    """
    if encoding not in ("raw", "jpeg"):
        raise DecodeError("image.encoding", f"unknown encoding {encoding!r}; expected 'raw' or 'jpeg'")
    arrays: dict[str, np.ndarray] = {}
    for name, rgb in frames.items():
        arr = np.asarray(rgb)
        if arr.dtype != np.uint8 or arr.ndim != 3 or arr.shape[2] != 3:
            raise DecodeError(f"images[{name}]", f"expected [H, W, 3] uint8, got {list(arr.shape)} {arr.dtype}")
        arrays[name] = arr
    if encoding == "jpeg":
        kind = tensor_pb2.Image.JPEG
        todo = list(arrays.values())
        rest = [codec_pool().submit(encode_jpeg, a, quality) for a in todo[1:]]
        payloads = [encode_jpeg(todo[0], quality)] if todo else []  # the caller's thread takes one frame
        payloads += [f.result() for f in rest]
    else:
        kind = tensor_pb2.Image.RGB8
        payloads = [np.ascontiguousarray(a).tobytes() for a in arrays.values()]
    for (name, arr), data in zip(arrays.items(), payloads, strict=True):
        msg = dst[name]
        msg.height, msg.width, msg.encoding, msg.data = arr.shape[0], arr.shape[1], kind, data


def decode_images(
    msgs: Mapping[str, tensor_pb2.Image], prefix: str = "images", *, parallel: bool = True
) -> dict[str, np.ndarray]:
    """Decode a map of frames; JPEG frames in parallel on the shared pool when there are several."""
    items = list(msgs.items())
    if parallel and len(items) > 1 and any(m.encoding == tensor_pb2.Image.JPEG for _, m in items):
        rest = [codec_pool().submit(decode_image, m, f"{prefix}[{k}]") for k, m in items[1:]]
        k0, m0 = items[0]
        first = decode_image(m0, f"{prefix}[{k0}]")  # the caller's thread takes one frame
        return {k0: first} | {k: f.result() for (k, _), f in zip(items[1:], rest, strict=True)}
    return {k: decode_image(m, f"{prefix}[{k}]") for k, m in items}


_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def codec_pool() -> ThreadPoolExecutor:
    """The process-wide pool of JPEG workers (4 threads, created on first use)."""
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(4, thread_name_prefix="jpeg")
        return _POOL


def decode_image(msg: tensor_pb2.Image, field: str = "image") -> np.ndarray:
    """Decode an ``Image`` to ``[H, W, 3]`` uint8, checking its declared size.

    RGB8 frames come back as a read-only view of the received bytes (no copy: a 224² frame is 150 KB and the
    model only reads it).
    """
    h, w = int(msg.height), int(msg.width)
    if h <= 0 or w <= 0 or h * w > 4096 * 4096:
        raise DecodeError(f"{field}.height/width", f"invalid size {h}x{w}")
    data = msg.data  # one copy out of the message; each further read of the field would copy again
    if msg.encoding == tensor_pb2.Image.RGB8:
        if len(data) != h * w * 3:
            raise DecodeError(f"{field}.data", f"{len(data)} bytes do not match RGB8 {h}x{w} ({h * w * 3})")
        return np.frombuffer(data, dtype=np.uint8).reshape(h, w, 3)
    if msg.encoding == tensor_pb2.Image.JPEG:
        rgb = decode_jpeg(data, field=f"{field}.data")
        if rgb.shape[:2] != (h, w):
            raise DecodeError(f"{field}.data", f"JPEG is {rgb.shape[0]}x{rgb.shape[1]}, header says {h}x{w}")
        return rgb
    raise DecodeError(f"{field}.encoding", f"unsupported encoding {msg.encoding}; expected RGB8 or JPEG")


def encode_jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    from PIL import Image as PILImage

    buf = io.BytesIO()
    PILImage.fromarray(np.ascontiguousarray(rgb), mode="RGB").save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def decode_jpeg(data: bytes, field: str = "jpeg") -> np.ndarray:
    from PIL import Image as PILImage

    try:
        with PILImage.open(io.BytesIO(data)) as im:
            if im.format != "JPEG":
                raise DecodeError(field, f"not a JPEG (found {im.format})")
            rgb = im if im.mode == "RGB" else im.convert("RGB")
            return np.asarray(rgb, dtype=np.uint8)
    except DecodeError:
        raise
    except Exception as exc:  # PIL raises many types for corrupt data
        raise DecodeError(field, f"malformed JPEG ({type(exc).__name__}: {exc})") from None

"""Tensor and image codecs for the wire (DESIGN §3): raw little-endian bytes, RGB8 or JPEG.

Every failure raises :class:`DecodeError` naming the field, so servers can answer INVALID_ARGUMENT.
"""

from __future__ import annotations

import io
from collections.abc import Sequence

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
    if len(msg.data) != n * dt.itemsize:
        raise DecodeError(
            f"{field}.data", f"{len(msg.data)} bytes do not match shape {list(dims)} of {msg.dtype} ({n * dt.itemsize})"
        )
    if shape is not None and not _shape_matches(shape, dims):
        want = ["*" if s is None else s for s in shape]
        raise DecodeError(f"{field}.shape", f"expected {want}, got {list(dims)}")
    arr = np.frombuffer(msg.data, dtype=dt).reshape(dims).astype(dt.newbyteorder("="), copy=True)
    if finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise DecodeError(field, "contains NaN or Inf")
    return arr


def _shape_matches(want: Sequence[int | None], dims: tuple[int, ...]) -> bool:
    return len(want) == len(dims) and all(w is None or w == d for w, d in zip(want, dims, strict=True))


def encode_image(rgb: np.ndarray, encoding: str = "raw", quality: int = 90) -> tensor_pb2.Image:
    """Encode an ``[H, W, 3]`` uint8 frame as raw RGB8 or JPEG."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise DecodeError("image", f"expected [H, W, 3] uint8, got {list(rgb.shape)} {rgb.dtype}")
    h, w = rgb.shape[:2]
    if encoding == "raw":
        return tensor_pb2.Image(
            height=h, width=w, encoding=tensor_pb2.Image.RGB8, data=np.ascontiguousarray(rgb).tobytes()
        )
    if encoding == "jpeg":
        return tensor_pb2.Image(height=h, width=w, encoding=tensor_pb2.Image.JPEG, data=encode_jpeg(rgb, quality))
    raise DecodeError("image.encoding", f"unknown encoding {encoding!r}; expected 'raw' or 'jpeg'")


def decode_image(msg: tensor_pb2.Image, field: str = "image") -> np.ndarray:
    """Decode an ``Image`` to ``[H, W, 3]`` uint8, checking its declared size."""
    h, w = int(msg.height), int(msg.width)
    if h <= 0 or w <= 0 or h * w > 4096 * 4096:
        raise DecodeError(f"{field}.height/width", f"invalid size {h}x{w}")
    if msg.encoding == tensor_pb2.Image.RGB8:
        if len(msg.data) != h * w * 3:
            raise DecodeError(f"{field}.data", f"{len(msg.data)} bytes do not match RGB8 {h}x{w} ({h * w * 3})")
        return np.frombuffer(msg.data, dtype=np.uint8).reshape(h, w, 3).copy()
    if msg.encoding == tensor_pb2.Image.JPEG:
        rgb = decode_jpeg(msg.data, field=f"{field}.data")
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
            return np.asarray(im.convert("RGB"), dtype=np.uint8).copy()
    except DecodeError:
        raise
    except Exception as exc:  # PIL raises many types for corrupt data
        raise DecodeError(field, f"malformed JPEG ({type(exc).__name__}: {exc})") from None

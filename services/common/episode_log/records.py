"""Typed records of the episode log: ``Frame``, ``Event``, ``ImageRecord``, with their msgpack form.

Validation happens on construction, so a bad record fails in the caller's thread before anything is
queued. Arrays are stored as raw little-endian float32 bytes, so a frame reads back bit for bit.

NaN policy: ``state``, ``action``, ``force``, ``tactile``, ``trigger`` and the times must be finite.
``vla_action`` may hold NaN (it is all-NaN on ticks with no VLA chunk), but never ±Inf.
Arrays must be floating point (float16/32/64); they are stored as float32, so pass float32 for a
lossless round trip of your own values.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Final

import msgpack
import numpy as np

from services.common import embodiment as emb
from services.common.episode_log.schema import EVENT_KINDS
from services.common.errors import ValidationError

_F32 = np.dtype("<f4")
MAX_JPEG_BYTES = 16 << 20
_NO_CHUNK = np.full(emb.ACTION_DIM, np.nan, dtype=_F32)
_NO_CHUNK.flags.writeable = False


def _f32(name: str, value: Any, dim: int) -> np.ndarray:
    """``value`` as an ``[dim]`` floating-point array (not yet cast), or ValidationError."""
    arr = value if type(value) is np.ndarray else np.asarray(value)
    if arr.shape != (dim,):
        raise ValidationError(name, f"expected shape [{dim}], got {list(arr.shape)}")
    if arr.dtype.kind != "f":
        raise ValidationError(name, f"expected a floating-point array (float32), got dtype {arr.dtype}")
    return arr


_LAYOUT: Final = (
    ("state", emb.STATE_DIM),
    ("action", emb.ACTION_DIM),
    ("force", emb.FORCE_DIM),
    ("tactile", emb.TACTILE_DIM),
    ("vla_action", emb.ACTION_DIM),  # last: the one part allowed to hold NaN
)
_OFFSETS: Final = np.cumsum([0] + [d for _, d in _LAYOUT]).tolist()
_FINITE_END: Final = _OFFSETS[-2]
_BYTE_OFFSETS: Final = tuple(4 * o for o in _OFFSETS)


def _frame_buffer(values: list[np.ndarray], no_chunk: bool) -> tuple[bytes, np.ndarray]:
    """The frame's arrays as one float32 byte string and a read-only view of it, checked against the NaN policy.

    The common case costs one ``isfinite``; the per-field checks only run to name an offender.
    """
    if all(a.dtype == _F32 for a in values):
        raw = b"".join([a.tobytes() for a in values])
    else:
        with np.errstate(over="ignore", invalid="ignore"):  # an overflow to Inf is reported below, by name
            raw = b"".join([a.astype(_F32).tobytes() for a in values])
    buf = np.frombuffer(raw, dtype=_F32)  # read-only: it views immutable bytes
    if not np.isfinite(buf[:_FINITE_END] if no_chunk else buf).all():
        for (name, _), lo, hi in zip(_LAYOUT[:-1], _OFFSETS, _OFFSETS[1:], strict=False):
            if not np.isfinite(buf[lo:hi]).all():
                raise ValidationError(name, "contains NaN or Inf")
        if np.isinf(buf[_FINITE_END:]).any():
            raise ValidationError("vla_action", "contains Inf (NaN is allowed here, Inf is not)")
    return raw, buf


def _step(value: Any, name: str = "step") -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValidationError(name, f"expected an int, got {type(value).__name__}")
    if not 0 <= int(value) < 2**53:
        raise ValidationError(name, f"expected 0 <= step < 2**53, got {value}")
    return int(value)


def _finite(name: str, value: Any) -> float:
    try:
        out = float(value)
    except (TypeError, ValueError):
        raise ValidationError(name, f"expected a real number, got {type(value).__name__}") from None
    if not math.isfinite(out):
        raise ValidationError(name, f"must be finite, got {out}")
    return out


def _arr(data: bytes, dim: int, name: str) -> np.ndarray:
    if len(data) != 4 * dim:
        raise ValidationError(name, f"stored {len(data)} bytes, expected {4 * dim}")
    return np.frombuffer(data, dtype=_F32)  # read-only view of immutable bytes


@dataclass(frozen=True, eq=False)
class Frame:
    """One control tick as logged (DESIGN §5).

    Attributes:
        step: control tick, >= 0; strictly increasing within an episode.
        state: ``[63]`` measured joint positions.
        action: ``[64]`` the command actually sent, after the safety layer (trigger at 63).
        force: ``[14]`` measured arm joint torques.
        tactile: ``[60]`` fingertip wrenches.
        vla_action: ``[64]`` the VLA's action for this tick; all NaN (the default, or None) when there was
            no chunk.
        hand_source: who commanded (left, right) hand: ``vla|copilot|teleop|hold``.
        trigger: IMCopilot trigger ``c`` in [0, 1] as the arbiter used it.
        sim_time: seconds of simulated time (0 on hardware).
        wall_time: unix seconds when the tick was composed.

    Frames compare by identity; use :meth:`equals` for bit-for-bit equality.
    """

    step: int
    state: np.ndarray
    action: np.ndarray
    force: np.ndarray
    tactile: np.ndarray
    vla_action: np.ndarray = field(default_factory=lambda: _NO_CHUNK)
    hand_source: tuple[emb.HandSource, emb.HandSource] = ("hold", "hold")
    trigger: float = 0.0
    sim_time: float = 0.0
    wall_time: float = 0.0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "step", _step(self.step))
        vla = _NO_CHUNK if self.vla_action is None else self.vla_action  # type: ignore[comparison-overlap]
        given = [self.state, self.action, self.force, self.tactile, vla]
        arrays = [_f32(name, v, dim) for (name, dim), v in zip(_LAYOUT, given, strict=True)]
        raw, buf = _frame_buffer(arrays, no_chunk=vla is _NO_CHUNK)
        for (name, _), lo, hi in zip(_LAYOUT, _OFFSETS, _OFFSETS[1:], strict=False):
            set_(self, name, buf[lo:hi])  # read-only views of one byte string this frame owns
        set_(self, "_raw", raw)
        src = tuple(self.hand_source)
        if len(src) != 2 or src[0] not in emb.HAND_SOURCES or src[1] not in emb.HAND_SOURCES:
            raise ValidationError("hand_source", f"expected (left, right) from {list(emb.HAND_SOURCES)}, got {src}")
        set_(self, "hand_source", src)
        trig = _finite("trigger", self.trigger)
        if not 0.0 <= trig <= 1.0:
            raise ValidationError("trigger", f"expected c in [0, 1], got {trig}")
        set_(self, "trigger", trig)
        set_(self, "sim_time", _finite("sim_time", self.sim_time))
        set_(self, "wall_time", _finite("wall_time", self.wall_time))

    def to_msgpack(self) -> bytes:
        """The stored form: a msgpack map, arrays as raw float32 bytes."""
        raw: bytes = self.__dict__.get("_raw") or b"".join(getattr(self, n).tobytes() for n, _ in _LAYOUT)
        b = _BYTE_OFFSETS
        return msgpack.packb(
            {
                "step": self.step,
                "sim_time": self.sim_time,
                "wall_time": self.wall_time,
                "state": raw[b[0] : b[1]],
                "action": raw[b[1] : b[2]],
                "vla_action": raw[b[4] : b[5]],
                "hand_source": self.hand_source,
                "trigger": self.trigger,
                "force": raw[b[2] : b[3]],
                "tactile": raw[b[3] : b[4]],
            }
        )

    @classmethod
    def from_msgpack(cls, data: bytes) -> Frame:
        """Decode a stored frame (sizes checked; values were validated when written)."""
        d = msgpack.unpackb(data)
        f = object.__new__(cls)
        set_ = object.__setattr__
        set_(f, "step", int(d["step"]))
        for name, dim in (("state", emb.STATE_DIM), ("action", emb.ACTION_DIM), ("vla_action", emb.ACTION_DIM)):
            set_(f, name, _arr(d[name], dim, name))
        set_(f, "force", _arr(d["force"], emb.FORCE_DIM, "force"))
        set_(f, "tactile", _arr(d["tactile"], emb.TACTILE_DIM, "tactile"))
        set_(f, "hand_source", tuple(d["hand_source"]))
        for name in ("trigger", "sim_time", "wall_time"):
            set_(f, name, float(d[name]))
        return f

    def equals(self, other: Frame) -> bool:
        """Bit-for-bit equality (NaN payloads included), unlike ``==`` on arrays."""
        return self.to_msgpack() == other.to_msgpack()


@dataclass(frozen=True)
class Event:
    """Something that happened in an episode: a lifecycle change, an input, a fault.

    Attributes:
        kind: one of ``schema.EVENT_KINDS``.
        step: control tick it belongs to; non-decreasing within an episode.
        payload: free msgpack-able data (str keys; tuples read back as lists).
        wall_time: unix seconds.
        sim_time: simulated seconds.
        seq: position among the events of its step; assigned by the writer (read back from the id).
    """

    kind: str
    step: int
    payload: Mapping[str, Any] = field(default_factory=dict)
    wall_time: float = 0.0
    sim_time: float = 0.0
    seq: int = 0

    def __post_init__(self) -> None:
        if self.kind not in EVENT_KINDS:
            raise ValidationError("kind", f"unknown event kind {self.kind!r}; expected one of {list(EVENT_KINDS)}")
        object.__setattr__(self, "step", _step(self.step))
        if not isinstance(self.payload, Mapping) or not all(isinstance(k, str) for k in self.payload):
            raise ValidationError("payload", "expected a mapping with str keys")
        payload = dict(self.payload)
        try:
            msgpack.packb(payload)
        except (TypeError, ValueError, OverflowError) as exc:
            raise ValidationError("payload", f"not msgpack-serializable ({exc}); use plain lists, not arrays") from None
        object.__setattr__(self, "payload", MappingProxyType(payload))
        object.__setattr__(self, "wall_time", _finite("wall_time", self.wall_time))
        object.__setattr__(self, "sim_time", _finite("sim_time", self.sim_time))

    def to_msgpack(self) -> bytes:
        """The stored form (``seq`` lives in the entry id, not here)."""
        d = {"kind": self.kind, "step": self.step, "wall_time": self.wall_time, "sim_time": self.sim_time}
        return msgpack.packb({**d, "payload": dict(self.payload)})

    @classmethod
    def from_msgpack(cls, data: bytes, seq: int = 0) -> Event:
        """Decode a stored event; ``seq`` comes from its entry id."""
        d = msgpack.unpackb(data)
        return cls(d["kind"], d["step"], d["payload"], d["wall_time"], d["sim_time"], seq)


@dataclass(frozen=True)
class ImageRecord:
    """One JPEG camera frame.

    Attributes:
        camera: a name from ``embodiment.CAMERAS`` (aliases such as ``base`` are resolved).
        step: control tick it was taken at; per episode, (step, camera index) strictly increases.
        jpeg: the JPEG bytes.
        wall_time: unix seconds.
    """

    camera: str
    step: int
    jpeg: bytes
    wall_time: float = 0.0

    def __post_init__(self) -> None:
        cam = emb.CAMERA_ALIASES.get(self.camera, self.camera)
        if cam not in emb.CAMERAS:
            raise ValidationError("camera", f"unknown camera {self.camera!r}; expected one of {list(emb.CAMERAS)}")
        object.__setattr__(self, "camera", cam)
        object.__setattr__(self, "step", _step(self.step))
        if not isinstance(self.jpeg, bytes | bytearray | memoryview):
            raise ValidationError("jpeg", f"expected bytes, got {type(self.jpeg).__name__}")
        data = bytes(self.jpeg)
        if not data.startswith(b"\xff\xd8\xff") or len(data) > MAX_JPEG_BYTES:
            raise ValidationError("jpeg", f"not a JPEG (no SOI marker) or larger than {MAX_JPEG_BYTES} bytes")
        object.__setattr__(self, "jpeg", data)
        object.__setattr__(self, "wall_time", _finite("wall_time", self.wall_time))

    @classmethod
    def from_rgb(
        cls, camera: str, step: int, rgb: np.ndarray, quality: int = 90, wall_time: float = 0.0
    ) -> ImageRecord:
        """Encode an ``[H, W, 3]`` uint8 frame as JPEG."""
        from services.common.codec import encode_jpeg

        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise ValidationError("rgb", f"expected [H, W, 3] uint8, got {list(rgb.shape)} {rgb.dtype}")
        return cls(camera, step, encode_jpeg(rgb, quality), wall_time)

    def rgb(self) -> np.ndarray:
        """Decode to ``[H, W, 3]`` uint8."""
        from services.common.codec import decode_jpeg

        return decode_jpeg(self.jpeg, field=f"images[{self.camera}]")

    def to_msgpack(self) -> bytes:
        """The stored form."""
        return msgpack.packb({"camera": self.camera, "step": self.step, "wall_time": self.wall_time, "jpeg": self.jpeg})

    @classmethod
    def from_msgpack(cls, data: bytes) -> ImageRecord:
        """Decode a stored image."""
        d = msgpack.unpackb(data)
        return cls(d["camera"], d["step"], d["jpeg"], d["wall_time"])

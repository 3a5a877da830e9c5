"""The device protocol's messages (``PROTOCOL.md``): msgpack frames <-> typed :class:`Hello` and :class:`Reading`.

Everything a device sends passes :func:`parse_message`; a failure is one :class:`DecodeError` line naming the
field (``glove.left: expected 22 numbers, got 21``), which the gateway answers with an ``error`` and no robot
command. The inverse, :func:`hello_to_message` and :func:`reading_to_message`, is what a virtual operator sends.

    msg = parse_message(decode_frame(frame))
    if isinstance(msg, Reading):
        guard.check(msg.seq)
"""

from __future__ import annotations

import difflib
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Final

import msgpack
import numpy as np

from services.common import embodiment as emb
from services.common.embodiment import Side
from services.common.errors import DecodeError, ValidationError
from services.common.skills import DEFAULT_AXIS, DEFAULT_SKILL, SKILL_NAMES
from services.common.teleop import Pedals

HEAD_DIM: Final = 4
"""The headset orientation: a quaternion ``w, x, y, z`` in the tracking frame (z up)."""
SIDE_SIZES: Final[Mapping[str, int]] = {"arm": emb.ARM_DOF, "glove": emb.HAND_DOF}
"""The per-side groups of a reading and their lengths."""
HELLO_FIELDS: Final = ("type", "station", "device", "operator", "feedback", "images", "privileged")
READING_FIELDS: Final = ("type", "seq", "t", "arm", "glove", "head", "torso", "pedals")
TORSO_DIM: Final = len(emb.TORSO_JOINTS)
"""The torso's ``yaw, pitch, roll`` (rad), from a waist tracker or a bridge's own mapping."""
PEDAL_FIELDS: Final = ("left", "right", "skill", "axis")
OPERATOR_NAME: Final = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
"""An operator name is also a file name (``<operator>.json``): letters, digits, ``_ . -``, no leading dot."""


@dataclass(frozen=True)
class Hello:
    """A device's first message.

    Attributes:
        station: the operator station; one station operates a robot at a time.
        device: the device's name, unique within the station.
        operator: whose calibration applies (empty: the identity).
        feedback: send this device ``feedback`` messages.
        images: include the stereo head frames in its feedback.
        privileged: include the simulator's full state in its feedback (virtual operators, sim only).
    """

    station: str
    device: str
    operator: str = ""
    feedback: bool = False
    images: bool = False
    privileged: bool = False


@dataclass(frozen=True)
class Reading:
    """One device reading; a group the device does not measure is absent (empty map, or None).

    Attributes:
        seq: strictly increasing per device.
        t: seconds on the device's clock.
        arm: side -> ``[7]`` exoskeleton joint readings, device units, the robot arm's joint order.
        glove: side -> ``[22]`` glove joint readings, device units, the robot hand's joint order.
        head: ``[4]`` headset orientation quaternion ``w, x, y, z``, or None.
        torso: ``[3]`` torso ``yaw, pitch, roll`` targets (rad), or None (the configured pose holds).
        pedals: the pedal state, or None.
    """

    seq: int
    t: float
    arm: Mapping[Side, np.ndarray] = field(default_factory=dict)
    glove: Mapping[Side, np.ndarray] = field(default_factory=dict)
    head: np.ndarray | None = None
    pedals: Pedals | None = None
    torso: np.ndarray | None = None

    def __post_init__(self) -> None:
        for group, dim in SIDE_SIZES.items():
            for side, value in getattr(self, group).items():
                if side not in emb.SIDES:
                    raise ValidationError(f"{group}.{side}", "unknown side; expected 'left' or 'right'")
                if np.shape(value) != (dim,):
                    raise ValidationError(f"{group}.{side}", f"expected shape [{dim}], got {list(np.shape(value))}")
        if self.head is not None and np.shape(self.head) != (HEAD_DIM,):
            raise ValidationError("head", f"expected shape [{HEAD_DIM}], got {list(np.shape(self.head))}")
        if self.torso is not None and np.shape(self.torso) != (TORSO_DIM,):
            raise ValidationError("torso", f"expected shape [{TORSO_DIM}], got {list(np.shape(self.torso))}")


# --- frames ----------------------------------------------------------------------------------------------------


def decode_frame(data: bytes | bytearray | memoryview) -> dict[str, Any]:
    """One WebSocket binary frame -> the msgpack map it holds.

    Raises:
        DecodeError: the bytes are not one msgpack object, or it is not a map.
    """
    try:
        obj = msgpack.unpackb(data, raw=False)
    except msgpack.ExtraData:
        raise DecodeError("frame", "holds more than one msgpack object") from None
    except (ValueError, TypeError, msgpack.UnpackException) as exc:
        raise DecodeError("frame", f"not msgpack ({_line(exc)})") from None
    if not isinstance(obj, dict):
        raise DecodeError("frame", f"expected a msgpack map, got {_kind(obj)}")
    return obj


def encode_frame(obj: Mapping[str, Any]) -> bytes:
    """A message map -> one msgpack frame; numpy arrays and scalars travel as lists and numbers."""
    return msgpack.packb(obj, use_bin_type=True, default=_builtin)


def _builtin(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__} in a frame")


# --- parsing ---------------------------------------------------------------------------------------------------


def parse_message(obj: Mapping[str, Any]) -> Hello | Reading:
    """A decoded device message -> :class:`Hello` or :class:`Reading`, every field checked as PROTOCOL.md says.

    Raises:
        DecodeError: a missing or unknown field, a wrong type or length, a non-finite number, an unknown side,
            skill or axis; the message names the field.
    """
    if not isinstance(obj, Mapping):
        raise DecodeError("message", f"expected a map, got {_kind(obj)}")
    kind = obj.get("type")
    if kind == "reading":
        return _reading(obj)
    if kind == "hello":
        return _hello(obj)
    if kind is None:
        raise DecodeError("type", "missing; expected 'hello' or 'reading'")
    raise DecodeError("type", f"expected 'hello' or 'reading', got {kind!r}")


def _reading(obj: Mapping[str, Any]) -> Reading:
    _known_fields(obj, READING_FIELDS, "a reading")
    head = obj.get("head")
    pedals = obj.get("pedals")
    return Reading(
        seq=_int(obj, "seq"),
        t=_number(_required(obj, "t"), "t"),
        arm=_sides(obj["arm"], "arm") if "arm" in obj else {},
        glove=_sides(obj["glove"], "glove") if "glove" in obj else {},
        head=None if head is None else _quaternion(head),
        pedals=None if pedals is None else _pedals(pedals),
        torso=_numbers(obj["torso"], "torso", TORSO_DIM) if obj.get("torso") is not None else None,
    )


def _hello(obj: Mapping[str, Any]) -> Hello:
    _known_fields(obj, HELLO_FIELDS, "a hello")
    operator = obj.get("operator", "")
    if not isinstance(operator, str):
        raise DecodeError("operator", f"expected a string, got {_kind(operator)}")
    if operator and not OPERATOR_NAME.fullmatch(operator):
        raise DecodeError("operator", f"{operator!r} is not a valid name (letters, digits, '_.-', at most 64)")
    return Hello(
        station=_name(obj, "station"),
        device=_name(obj, "device"),
        operator=operator,
        feedback=_bool(obj.get("feedback", False), "feedback"),
        images=_bool(obj.get("images", False), "images"),
        privileged=_bool(obj.get("privileged", False), "privileged"),
    )


def _known_fields(obj: Mapping[str, Any], known: tuple[str, ...], what: str) -> None:
    for key in obj:
        if key not in known:
            close = difflib.get_close_matches(str(key), known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise DecodeError(str(key), f"not a field of {what}{hint}")


def _required(obj: Mapping[str, Any], key: str, name: str = "") -> Any:
    if key not in obj:
        raise DecodeError(name or key, "missing")
    return obj[key]


def _int(obj: Mapping[str, Any], name: str) -> int:
    value = _required(obj, name)
    if isinstance(value, bool) or not isinstance(value, int):
        raise DecodeError(name, f"expected an integer, got {_kind(value)}")
    return value


def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise DecodeError(name, f"expected a number, got {_kind(value)}")
    out = float(value)
    if not math.isfinite(out):
        raise DecodeError(name, f"expected a finite number, got {out}")
    return out


def _bool(value: Any, name: str) -> bool:
    if not isinstance(value, bool):
        raise DecodeError(name, f"expected true or false, got {_kind(value)}")
    return value


def _name(obj: Mapping[str, Any], name: str) -> str:
    value = _required(obj, name)
    if not isinstance(value, str) or not value:
        raise DecodeError(name, f"expected a non-empty string, got {_kind(value)}")
    return value


def _numbers(value: Any, name: str, dim: int) -> np.ndarray:
    """``dim`` finite numbers (a list; ints or floats, not bools) -> float64 ``[dim]``."""
    if not isinstance(value, list | tuple):
        raise DecodeError(name, f"expected {dim} numbers, got {_kind(value)}")
    if len(value) != dim:
        raise DecodeError(name, f"expected {dim} numbers, got {len(value)}")
    for i, x in enumerate(value):
        if isinstance(x, bool) or not isinstance(x, int | float):
            raise DecodeError(f"{name}[{i}]", f"expected a number, got {_kind(x)}")
    try:
        out = np.array(value, dtype=np.float64)
    except OverflowError:
        raise DecodeError(name, "a number is too large") from None
    finite = np.isfinite(out)
    if not finite.all():
        i = int(np.flatnonzero(~finite)[0])
        raise DecodeError(f"{name}[{i}]", f"expected a finite number, got {out[i]}")
    return out


def _sides(value: Any, group: str) -> dict[Side, np.ndarray]:
    if not isinstance(value, Mapping):
        raise DecodeError(group, f"expected a map of sides, got {_kind(value)}")
    out: dict[Side, np.ndarray] = {}
    for side, v in value.items():
        if side not in emb.SIDES:
            raise DecodeError(f"{group}.{side}", "unknown side; expected 'left' or 'right'")
        out[side] = _numbers(v, f"{group}.{side}", SIDE_SIZES[group])
    return out


def _quaternion(value: Any) -> np.ndarray:
    q = _numbers(value, "head", HEAD_DIM)
    if float(q @ q) < 1e-12:
        raise DecodeError("head", "the quaternion has zero norm")
    return q


def _pedals(value: Any) -> Pedals:
    if not isinstance(value, Mapping):
        raise DecodeError("pedals", f"expected a map, got {_kind(value)}")
    _known_fields(value, PEDAL_FIELDS, "the pedals")
    skill = value.get("skill", DEFAULT_SKILL)
    if skill not in SKILL_NAMES:
        raise DecodeError("pedals.skill", f"expected {' or '.join(map(repr, SKILL_NAMES))}, got {skill!r}")
    axis = value.get("axis", DEFAULT_AXIS)
    if axis not in emb.ROTATION_AXES:
        raise DecodeError("pedals.axis", f"expected one of {', '.join(emb.ROTATION_AXES)}, got {axis!r}")
    left = _bool(_required(value, "left", "pedals.left"), "pedals.left")
    right = _bool(_required(value, "right", "pedals.right"), "pedals.right")
    return Pedals(left=left, right=right, skill=skill, axis=axis)


def _kind(value: Any) -> str:
    """How an error names a wrong value: its wire type, and its length for a list."""
    if value is None:
        return "nil"
    if isinstance(value, list | tuple):
        return f"a list of {len(value)}"
    if isinstance(value, str):
        return f"the string {value[:40]!r}"
    return type(value).__name__


def _line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


# --- sequence numbers ------------------------------------------------------------------------------------------


class SeqGuard:
    """One device's ``seq`` check: every reading's ``seq`` must be above the device's last accepted one.

    Attributes:
        last: the last accepted ``seq``, or None before the first reading.
    """

    def __init__(self) -> None:
        self.last: int | None = None

    def check(self, seq: int) -> None:
        """Accept ``seq`` as the device's newest, or refuse it (and keep the last one).

        Raises:
            DecodeError: ``seq`` is not above the last one (``seq: 5 is not above the device's last 7``).
        """
        if self.last is not None and seq <= self.last:
            raise DecodeError("seq", f"{seq} is not above the device's last {self.last}")
        self.last = seq


# --- the inverse: what a virtual operator sends ------------------------------------------------------------------


def hello_to_message(hello: Hello) -> dict[str, Any]:
    """The wire map of a :class:`Hello`."""
    return {
        "type": "hello", "station": hello.station, "device": hello.device, "operator": hello.operator,
        "feedback": hello.feedback, "images": hello.images, "privileged": hello.privileged,
    }  # fmt: skip


def reading_to_message(reading: Reading) -> dict[str, Any]:
    """The wire map of a :class:`Reading`: only the groups it carries, numbers as plain lists."""
    msg: dict[str, Any] = {"type": "reading", "seq": int(reading.seq), "t": float(reading.t)}
    if reading.arm:
        msg["arm"] = {side: np.asarray(v, np.float64).tolist() for side, v in reading.arm.items()}
    if reading.glove:
        msg["glove"] = {side: np.asarray(v, np.float64).tolist() for side, v in reading.glove.items()}
    if reading.head is not None:
        msg["head"] = np.asarray(reading.head, np.float64).tolist()
    if reading.torso is not None:
        msg["torso"] = np.asarray(reading.torso, np.float64).tolist()
    if reading.pedals is not None:
        p = reading.pedals
        msg["pedals"] = {"left": p.left, "right": p.right, "skill": p.skill, "axis": p.axis}
    return msg


# --- the head's orientation --------------------------------------------------------------------------------------


def head_yaw_pitch(quat: np.ndarray) -> tuple[float, float]:
    """Yaw and pitch (rad) of a ``w, x, y, z`` quaternion, intrinsic z then y (then x, dropped).

    Yaw > 0 turns left (about z up), pitch > 0 looks down (about y), as the robot's neck joints.
    """
    w, x, y, z = (float(v) for v in quat)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    pitch = math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x))))
    return yaw, pitch


def head_quaternion(yaw: float, pitch: float) -> np.ndarray:
    """``[4]`` the quaternion ``w, x, y, z`` of a yaw (about z) then a pitch (about the new y); no roll."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    return np.array([cy * cp, -sy * sp, cy * sp, sy * cp])

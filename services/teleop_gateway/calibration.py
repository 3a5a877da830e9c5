"""Per-operator calibration (PROTOCOL.md, "Calibration and retargeting"): device units <-> robot units.

    q = sign * scale * (raw - offset)              per arm joint (robot radians)
    u = clip((raw - min) / (max - min), 0, 1)      per glove joint (0 at the hand joint's lower limit, 1 at its upper)

A file is ``calibration_dir()/<operator>.json``; with none the identity applies (arm readings are robot radians,
glove readings are ``u``, the head's neutral is yaw = pitch = 0). ``services.teleop_gateway.solve`` makes one from
a recorded stream of the calibration poses; ``dexmode teleop calibrate`` writes it.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from services.common import embodiment as emb
from services.common.embodiment import Side
from services.common.errors import ValidationError
from services.teleop_gateway.readings import OPERATOR_NAME

CALIBRATION_VERSION: Final = 1
"""The file format's version; a file of another version is refused."""
IDENTITY: Final = "identity"
""":attr:`Calibration.source` when no file applies."""


@dataclass(frozen=True)
class ArmMap:
    """One exoskeleton arm: ``q = sign * scale * (raw - offset)`` per joint.

    Attributes:
        offset: ``[7]`` the raw reading at robot 0 rad.
        sign: ``[7]`` +1 or -1: the device's direction against the robot joint's.
        scale: ``[7]`` > 0: robot radians per device unit.
    """

    offset: np.ndarray
    sign: np.ndarray
    scale: np.ndarray

    def __post_init__(self) -> None:
        for name in ("offset", "sign", "scale"):
            object.__setattr__(self, name, _vector(getattr(self, name), name, emb.ARM_DOF))
        if not np.all(np.abs(self.sign) == 1.0):
            raise ValidationError(f"sign[{first_index(np.abs(self.sign) != 1.0)}]", "expected +1 or -1")
        if not np.all(self.scale > 0):
            raise ValidationError(f"scale[{first_index(self.scale <= 0)}]", "expected a number above 0")

    @classmethod
    def identity(cls) -> ArmMap:
        return cls(np.zeros(emb.ARM_DOF), np.ones(emb.ARM_DOF), np.ones(emb.ARM_DOF))

    def to_robot(self, raw: np.ndarray) -> np.ndarray:
        """``[7]`` device units -> ``[7]`` robot radians."""
        return self.sign * self.scale * (raw - self.offset)

    def to_device(self, q: np.ndarray) -> np.ndarray:
        """``[7]`` robot radians -> ``[7]`` device units (the inverse of :meth:`to_robot`)."""
        return self.offset + q / (self.sign * self.scale)


@dataclass(frozen=True)
class GloveMap:
    """One glove: ``u = clip((raw - min) / (max - min), 0, 1)`` per joint.

    Attributes:
        min: ``[22]`` the raw reading at the hand joint's lower limit (u = 0).
        max: ``[22]`` the raw reading at its upper limit (u = 1); below ``min`` for a sensor that reads reversed.
    """

    min: np.ndarray
    max: np.ndarray

    def __post_init__(self) -> None:
        for name in ("min", "max"):
            object.__setattr__(self, name, _vector(getattr(self, name), name, emb.HAND_DOF))
        if np.any(self.max == self.min):
            raise ValidationError(f"max[{first_index(self.max == self.min)}]", "equals min (a joint needs a range)")

    @classmethod
    def identity(cls) -> GloveMap:
        return cls(np.zeros(emb.HAND_DOF), np.ones(emb.HAND_DOF))

    def to_unit(self, raw: np.ndarray, clip: bool = True) -> np.ndarray:
        """``[22]`` device units -> ``[22]`` u, within [0, 1] when ``clip``."""
        u = (raw - self.min) / (self.max - self.min)
        return np.clip(u, 0.0, 1.0) if clip else u

    def to_device(self, u: np.ndarray) -> np.ndarray:
        """``[22]`` u -> ``[22]`` device units (the inverse of :meth:`to_unit` within [0, 1])."""
        return self.min + u * (self.max - self.min)


@dataclass(frozen=True)
class Calibration:
    """One operator's calibration: both arms, both gloves, the head's neutral, the hand filter.

    Attributes:
        operator: whose it is (the file's name); empty for the anonymous identity.
        arm: side -> :class:`ArmMap`.
        glove: side -> :class:`GloveMap`.
        head_yaw / head_pitch: the head's yaw and pitch (rad, as :func:`~.readings.head_yaw_pitch`) when it
            looks straight ahead; the neck follows the head's angles from there.
        filter_hz: cutoff of the first-order low-pass on the hand targets (0: off).
        created: when it was solved (ISO 8601, UTC); empty for the identity.
        source: where it came from: the file's path, or ``identity`` (not saved, not compared).
    """

    operator: str
    arm: Mapping[Side, ArmMap]
    glove: Mapping[Side, GloveMap]
    head_yaw: float = 0.0
    head_pitch: float = 0.0
    filter_hz: float = 0.0
    created: str = ""
    source: str = field(default=IDENTITY, compare=False)

    def __post_init__(self) -> None:
        for group in ("arm", "glove"):
            if set(getattr(self, group)) != set(emb.SIDES):
                raise ValidationError(group, f"expected the sides left and right, got {sorted(getattr(self, group))}")
        for name in ("head_yaw", "head_pitch", "filter_hz"):
            if not math.isfinite(getattr(self, name)):
                raise ValidationError(name, "expected a finite number")
        if self.filter_hz < 0:
            raise ValidationError("filter_hz", f"expected 0 (off) or above, got {self.filter_hz}")

    @classmethod
    def identity(cls, operator: str = "") -> Calibration:
        """Arm readings are robot radians, glove readings are u, the head's neutral is straight; no filter."""
        arm = {s: ArmMap.identity() for s in emb.SIDES}
        return cls(operator, arm, {s: GloveMap.identity() for s in emb.SIDES})

    # --- the maps --------------------------------------------------------------------------------------------

    def arm_to_robot(self, side: Side, raw: np.ndarray) -> np.ndarray:
        """``[7]`` exoskeleton reading -> ``[7]`` robot joint angles (rad), unclipped."""
        return self.arm[side].to_robot(raw)

    def arm_to_device(self, side: Side, q: np.ndarray) -> np.ndarray:
        """``[7]`` robot joint angles -> ``[7]`` the exoskeleton reading that gives them."""
        return self.arm[side].to_device(q)

    def glove_to_unit(self, side: Side, raw: np.ndarray) -> np.ndarray:
        """``[22]`` glove reading -> ``[22]`` u in [0, 1]."""
        return self.glove[side].to_unit(raw)

    def unit_to_glove(self, side: Side, u: np.ndarray) -> np.ndarray:
        """``[22]`` u -> ``[22]`` the glove reading that gives it."""
        return self.glove[side].to_device(u)

    # --- files -----------------------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        """The file's JSON object (also the CLI's ``--json`` summary)."""
        return {
            "version": CALIBRATION_VERSION,
            "operator": self.operator,
            "created": self.created,
            "filter_hz": self.filter_hz,
            "head": {"yaw": self.head_yaw, "pitch": self.head_pitch},
            "arm": {s: {k: getattr(m, k).tolist() for k in ("offset", "sign", "scale")} for s, m in self.arm.items()},
            "glove": {s: {"min": m.min.tolist(), "max": m.max.tolist()} for s, m in self.glove.items()},
        }

    @classmethod
    def from_dict(cls, obj: Any, source: str = IDENTITY) -> Calibration:
        """The inverse of :meth:`to_dict`.

        Raises:
            ValidationError: a missing, unknown or malformed field, named by its path (``arm.left.scale[3]``).
        """
        obj = _fields(obj, "", ("version", "operator", "created", "filter_hz", "head", "arm", "glove"), ("created",))
        if obj["version"] != CALIBRATION_VERSION:
            raise ValidationError("version", f"expected {CALIBRATION_VERSION}, got {obj['version']!r}")
        operator = obj["operator"]
        if not isinstance(operator, str) or (operator and not OPERATOR_NAME.fullmatch(operator)):
            raise ValidationError("operator", f"expected an operator name, got {operator!r}")
        created = obj.get("created", "")
        if not isinstance(created, str):
            raise ValidationError("created", f"expected a string, got {created!r}")
        head = _fields(obj["head"], "head", ("yaw", "pitch"))
        arm = _fields(obj["arm"], "arm", emb.SIDES)
        glove = _fields(obj["glove"], "glove", emb.SIDES)
        return cls(
            operator=operator,
            arm={s: _build(ArmMap, arm[s], f"arm.{s}", ("offset", "sign", "scale")) for s in emb.SIDES},
            glove={s: _build(GloveMap, glove[s], f"glove.{s}", ("min", "max")) for s in emb.SIDES},
            head_yaw=_scalar(head["yaw"], "head.yaw"),
            head_pitch=_scalar(head["pitch"], "head.pitch"),
            filter_hz=_scalar(obj["filter_hz"], "filter_hz"),
            created=created,
            source=source,
        )

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the JSON file atomically (its directory is made); returns the path."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                json.dump(self.to_dict(), f, indent=2)
                f.write("\n")
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Calibration:
        """Read a calibration file; its :attr:`source` is the path.

        Raises:
            ValidationError: the file is missing, unreadable, not JSON, or a field is wrong; one line naming the
                path and the field (``/…/alice.json: arm.left.scale: expected 7 numbers, got 6``).
        """
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise ValidationError(str(path), "no such calibration file") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise ValidationError(str(path), f"cannot read it ({getattr(exc, 'strerror', None) or exc})") from None
        try:
            obj = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValidationError(str(path), f"not JSON (line {exc.lineno}: {exc.msg})") from None
        try:
            return cls.from_dict(obj, source=str(path))
        except ValidationError as exc:
            raise ValidationError(str(path), str(exc)) from None


def calibration_dir() -> Path:
    """``$DEXMODE_DATA_DIR/teleop/calibration`` (by default ``~/.local/share/dexmode/teleop/calibration``)."""
    from services.common.store import data_home  # the store module pulls in redis; only this helper is needed

    return data_home() / "teleop" / "calibration"


def calibration_path(operator: str, directory: str | os.PathLike[str] | None = None) -> Path:
    """``<directory>/<operator>.json`` (``directory`` defaults to :func:`calibration_dir`).

    Raises:
        ValidationError: ``operator`` is not a valid name (it is a file name).
    """
    if not OPERATOR_NAME.fullmatch(operator):
        raise ValidationError("operator", f"{operator!r} is not a valid name (letters, digits, '_.-', at most 64)")
    return Path(directory if directory is not None else calibration_dir()) / f"{operator}.json"


def load_for(operator: str, directory: str | os.PathLike[str] | None = None) -> Calibration:
    """The operator's calibration file, or the identity when there is none (``source == "identity"``).

    An empty ``operator`` is the anonymous identity.

    Raises:
        ValidationError: an invalid operator name, or a file that exists but is wrong (never silently identity).
    """
    if not operator:
        return Calibration.identity()
    path = calibration_path(operator, directory)
    if not path.exists():
        return Calibration.identity(operator)
    return Calibration.load(path)


def utc_now() -> str:
    """Now, ISO 8601 in UTC to the second (a calibration's ``created``)."""
    return datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")


# --- validation helpers -----------------------------------------------------------------------------------------


def _vector(value: Any, name: str, dim: int) -> np.ndarray:
    """``dim`` finite numbers -> float64 ``[dim]``."""
    if isinstance(value, np.ndarray):
        arr = value.astype(np.float64, copy=False)
    elif isinstance(value, list | tuple) and all(isinstance(x, int | float) and not isinstance(x, bool) for x in value):
        arr = np.array(value, dtype=np.float64)
    else:
        raise ValidationError(name, f"expected {dim} numbers, got {type(value).__name__}")
    if arr.shape != (dim,):
        raise ValidationError(name, f"expected {dim} numbers, got {list(arr.shape) if arr.ndim != 1 else len(arr)}")
    if not np.isfinite(arr).all():
        raise ValidationError(f"{name}[{first_index(~np.isfinite(arr))}]", "expected a finite number")
    return arr


def _scalar(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValidationError(name, f"expected a finite number, got {value!r}")
    return float(value)


def _fields(obj: Any, name: str, known: tuple[str, ...], optional: tuple[str, ...] = ()) -> dict[str, Any]:
    """``obj`` as a JSON object with exactly the ``known`` keys (``optional`` ones may be absent)."""
    where = f"{name}." if name else ""
    if not isinstance(obj, dict):
        raise ValidationError(name or "file", f"expected an object, got {type(obj).__name__}")
    for key in obj:
        if key not in known:
            raise ValidationError(f"{where}{key}", f"unknown field (expected {', '.join(known)})")
    for key in known:
        if key not in obj and key not in optional:
            raise ValidationError(f"{where}{key}", "missing")
    return obj


def _build(cls: Any, obj: Any, name: str, keys: tuple[str, ...]) -> Any:
    values = _fields(obj, name, keys)
    try:
        return cls(**values)
    except ValidationError as exc:
        raise ValidationError(f"{name}.{exc.field}", exc.problem) from None


def first_index(mask: np.ndarray) -> int:
    """The index of the first true entry of ``mask`` (it has one)."""
    return int(np.flatnonzero(mask)[0])

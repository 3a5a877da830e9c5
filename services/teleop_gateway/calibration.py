"""Per-operator calibration (PROTOCOL.md, "Calibration and retargeting"): device units <-> robot units.

    q = sign * scale * (raw - offset)              per arm joint (robot radians)
    u = clip((raw - min) / (max - min), 0, 1)      per glove joint (0 at the hand joint's lower limit, 1 at its upper)

A file is ``calibration_dir()/<operator>.json``; with none the identity applies (arm readings are robot radians,
glove readings are ``u``, the head's neutral is yaw = pitch = 0). :func:`solve` makes one from a recorded
stream of the calibration poses (:class:`Phases`); ``dexmode teleop calibrate`` writes it.
"""

from __future__ import annotations

import datetime
import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np

from services.common import embodiment as emb
from services.common.embodiment import Side
from services.common.errors import ValidationError
from services.teleop_gateway.readings import OPERATOR_NAME, Reading, head_yaw_pitch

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
            raise ValidationError(f"sign[{_first(np.abs(self.sign) != 1.0)}]", "expected +1 or -1")
        if not np.all(self.scale > 0):
            raise ValidationError(f"scale[{_first(self.scale <= 0)}]", "expected a number above 0")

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
            raise ValidationError(f"max[{_first(self.max == self.min)}]", "equals min (a joint needs a range)")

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
        raise ValidationError(f"{name}[{_first(~np.isfinite(arr))}]", "expected a finite number")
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


def _first(mask: np.ndarray) -> int:
    return int(np.flatnonzero(mask)[0])


# --- solving from a recorded stream -----------------------------------------------------------------------------

REFERENCE_LEFT_ARM: Final = (-0.6, 0.5, 0.4, -1.2, 0.5, 0.4, 0.3)
"""The reference pose of the left arm (rad, arm joint order): every joint away from 0, inside its limits."""
MIRRORED_ARM_JOINTS: Final = ("shoulder_roll", "shoulder_yaw", "wrist_yaw", "wrist_roll")
"""The arm joints whose angle flips sign from the left arm to the right (as ``sim.robot.home_pose``)."""
_MIRROR: Final = np.array([-1.0 if j in MIRRORED_ARM_JOINTS else 1.0 for j in emb.ARM_JOINT_SUFFIXES])


def mirror_arm(q: np.ndarray | tuple[float, ...]) -> np.ndarray:
    """``[7]`` the other arm's mirror image of an arm pose."""
    return _MIRROR * np.asarray(q, dtype=np.float64)


REFERENCE_ARM: Final[Mapping[Side, np.ndarray]] = {
    "left": np.array(REFERENCE_LEFT_ARM),
    "right": mirror_arm(REFERENCE_LEFT_ARM),
}
"""Side -> ``[7]`` the robot joint angles of the reference pose; the right arm is the left's mirror image."""
DEFAULT_FILTER_HZ: Final = 8.0
"""The hand filter a solved calibration gets: fast enough for grasping, slow enough to drop glove jitter."""
NOISE_SIGMAS: Final = 10.0
"""A joint moved when its change stands this many noise deviations (from the held poses) above the noise."""
PHASES: Final = ("neutral", "reference", "range")


@dataclass(frozen=True)
class Phases:
    """The calibration protocol's time windows, in seconds from the first reading.

    The operator holds the NEUTRAL pose (robot arm joints at 0 rad, head straight), then the REFERENCE pose
    (:data:`REFERENCE_ARM`, from a jig or a displayed target), then sweeps both gloves through their RANGE
    (open hand, fist, spread). The first ``settle_s`` of each window are skipped (the operator gets there).

    Attributes:
        neutral_s / reference_s / range_s: each window's length.
        settle_s: the skipped start of each window.
    """

    neutral_s: float = 3.0
    reference_s: float = 3.0
    range_s: float = 8.0
    settle_s: float = 1.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.settle_s) and self.settle_s >= 0):
            raise ValidationError("settle_s", f"expected 0 or more seconds, got {self.settle_s}")
        for name in ("neutral_s", "reference_s", "range_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > self.settle_s):
                raise ValidationError(name, f"expected more than settle_s ({self.settle_s} s), got {value}")

    @property
    def total_s(self) -> float:
        return self.neutral_s + self.reference_s + self.range_s

    def window(self, phase: str) -> tuple[float, float]:
        """``(start, end)`` seconds of a phase's kept window (``neutral``, ``reference`` or ``range``)."""
        starts = {"neutral": 0.0, "reference": self.neutral_s, "range": self.neutral_s + self.reference_s}
        lengths = {"neutral": self.neutral_s, "reference": self.reference_s, "range": self.range_s}
        return starts[phase] + self.settle_s, starts[phase] + lengths[phase]


def solve(
    readings: Sequence[Reading],
    phases: Phases | None = None,
    *,
    operator: str = "",
    filter_hz: float = DEFAULT_FILTER_HZ,
    created: str | None = None,
) -> Calibration:
    """Solve a calibration from a stream recorded through the :class:`Phases` (one clock, time-ordered).

    Per arm joint: ``offset`` = the median reading over NEUTRAL, ``k = REFERENCE / (median over REFERENCE -
    offset)``, ``sign = sign(k)``, ``scale = |k|``. Per glove joint: ``min``/``max`` = the 1st/99th percentile
    over RANGE. The head's neutral yaw/pitch = the median over NEUTRAL. A side or the head the stream never
    carries keeps the identity.

    Raises:
        ValidationError: no readings, nothing to calibrate, a window without readings, or a joint that did not
            move (``arm.left[3] (elbow): did not move between the neutral and reference poses``).
    """
    phases = phases or Phases()
    if not readings:
        raise ValidationError("recording", "no readings")
    t0 = readings[0].t
    bounds = {p: phases.window(p) for p in PHASES}
    windows = {p: [r for r in readings if lo <= r.t - t0 < hi] for p, (lo, hi) in bounds.items()}
    solved = []  # what the stream carries: each part it never carries keeps the identity
    arm, glove = {}, {}
    for side in emb.SIDES:
        arm[side] = ArmMap.identity()
        if any(side in r.arm for r in readings):
            arm[side] = _solve_arm(side, windows, phases)
            solved.append(f"arm.{side}")
        glove[side] = GloveMap.identity()
        if any(side in r.glove for r in readings):
            glove[side] = _solve_glove(side, windows, phases)
            solved.append(f"glove.{side}")
    yaw = pitch = 0.0
    if any(r.head is not None for r in readings):
        yaw, pitch = _solve_head(windows, phases)
        solved.append("head")
    if not solved:
        raise ValidationError("recording", "no arm, glove or head readings to calibrate")
    return Calibration(operator, arm, glove, yaw, pitch, filter_hz, created or utc_now())


def _rows(readings: list[Reading], group: str, side: Side, phases: Phases, phase: str) -> np.ndarray:
    """``[n, dim]`` one side's readings of a group within a phase's window (n > 0)."""
    rows = [getattr(r, group)[side] for r in readings if side in getattr(r, group)]
    if not rows:
        lo, hi = phases.window(phase)
        raise ValidationError(f"{group}.{side}", f"no readings in the {phase} window ({lo:g}-{hi:g} s)")
    return np.stack(rows)


def _noise(x: np.ndarray) -> np.ndarray:
    """Per column, a robust standard deviation (1.4826 × the median absolute deviation)."""
    return 1.4826 * np.median(np.abs(x - np.median(x, axis=0)), axis=0)


def _still(change: np.ndarray, noise: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Per joint, whether ``change`` is lost in the noise (or in float rounding of ``level``)."""
    return np.abs(change) <= np.maximum(NOISE_SIGMAS * noise, 1e-9 * np.maximum(1.0, np.abs(level)))


def _solve_arm(side: Side, windows: Mapping[str, list[Reading]], phases: Phases) -> ArmMap:
    neutral = _rows(windows["neutral"], "arm", side, phases, "neutral")
    reference = _rows(windows["reference"], "arm", side, phases, "reference")
    offset = np.median(neutral, axis=0)
    change = np.median(reference, axis=0) - offset
    still = _still(change, _noise(neutral) + _noise(reference), offset)
    if still.any():
        j = _first(still)
        raise ValidationError(
            f"arm.{side}[{j}] ({emb.ARM_JOINT_SUFFIXES[j]})", "did not move between the neutral and reference poses"
        )
    k = REFERENCE_ARM[side] / change
    return ArmMap(offset, np.sign(k), np.abs(k))


def _solve_glove(side: Side, windows: Mapping[str, list[Reading]], phases: Phases) -> GloveMap:
    sweep = _rows(windows["range"], "glove", side, phases, "range")
    held = [r.glove[side] for r in windows["neutral"] + windows["reference"] if side in r.glove]
    noise = _noise(np.stack(held)) if held else np.zeros(emb.HAND_DOF)
    lo, hi = np.percentile(sweep, [1.0, 99.0], axis=0)
    still = _still(hi - lo, noise, lo)
    if still.any():
        j = _first(still)
        raise ValidationError(
            f"glove.{side}[{j}] ({emb.HAND_JOINT_SUFFIXES[j]})", "did not move over the range (open, fist, spread)"
        )
    return GloveMap(lo, hi)


def _solve_head(windows: Mapping[str, list[Reading]], phases: Phases) -> tuple[float, float]:
    quats = [r.head for r in windows["neutral"] if r.head is not None]
    if not quats:
        lo, hi = phases.window("neutral")
        raise ValidationError("head", f"no readings in the neutral window ({lo:g}-{hi:g} s)")
    angles = np.array([head_yaw_pitch(q) for q in quats])
    ref = angles[0, 0]  # the yaw median is taken around one sample, so a neutral near ±pi does not split
    yaw = ref + float(np.median(_wrap(angles[:, 0] - ref)))
    return float(_wrap(np.array(yaw))), float(np.median(angles[:, 1]))


def _wrap(a: np.ndarray) -> np.ndarray:
    """Angles into [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi

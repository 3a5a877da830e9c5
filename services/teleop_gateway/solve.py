"""Solving a calibration from a recorded stream of the calibration poses (PROTOCOL.md, "The calibration procedure").

The operator holds the neutral pose, then the reference pose, then sweeps the gloves through their range, in
time windows from the first reading (:class:`Phases`); :func:`solve` turns the readings into a
:class:`~services.teleop_gateway.calibration.Calibration`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Final

import numpy as np

from services.common import embodiment as emb
from services.common.embodiment import Side
from services.common.errors import ValidationError
from services.teleop_gateway.calibration import ArmMap, Calibration, GloveMap, first_index, utc_now
from services.teleop_gateway.readings import Reading, head_yaw_pitch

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
        j = first_index(still)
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
        j = first_index(still)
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

"""Device readings -> robot joint targets (PROTOCOL.md, "Calibration and retargeting"), and back.

Per reading, the groups it measures:

- ``arm [14]``: each exoskeleton through its :class:`~.calibration.ArmMap`, clipped to the arm's limits;
- ``hand [44]``: each glove to ``u`` in [0, 1], to ``lo + u * (hi - lo)``, low-passed at ``filter_hz`` on the
  device's timestamps;
- ``body [5]``: the head's yaw and pitch from its calibrated neutral, around the robot's neutral neck pose,
  clipped to the neck's limits; the torso from a ``torso`` reading (a waist tracker), else the configured pose.
  A reading with either sends the whole group, the other part at its last value.

A robot command carries a whole group, so a reading with one arm or one glove sends that side's new target and
the other side's last one. A side no device has driven yet takes the robot's measured joints
(:meth:`Retargeter.seed_from_state`); before either is known the group is not sent (the robot keeps it).

:meth:`Retargeter.to_reading` is the exact inverse for a virtual operator: with the filter off,
``retarget(to_reading(x)) == clip(x)`` (float32).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Final

import numpy as np

from services.common import embodiment as emb
from services.common.embodiment import Side
from services.common.errors import ValidationError
from services.common.teleop import Pedals, TeleopTargets
from services.teleop_gateway.calibration import Calibration
from services.teleop_gateway.readings import Reading, head_quaternion, head_yaw_pitch

HEAD_MARGIN: Final = 1e-6
"""A head pose can say up to half a turn of yaw and a quarter turn of pitch, less this margin (rad)."""


def _local(part: slice, group: slice) -> slice:
    """``part`` of the state vector as indices into its group's target vector."""
    return slice(part.start - group.start, part.stop - group.start)


_ARM_LOCAL: Final = {s: _local(emb.arm_slice(s), emb.ARM) for s in emb.SIDES}
_HAND_LOCAL: Final = {s: _local(emb.hand_slice(s), emb.HAND) for s in emb.SIDES}


class Retargeter:
    """One operator's readings -> :class:`TeleopTargets`, within the robot's joint limits.

    Args:
        calibration: the operator's calibration (its ``filter_hz`` sets the hand filter).
        limits_lower / limits_upper: ``[63]`` the robot's joint limits, state order.
        neck_neutral: the neck's ``yaw, pitch`` (rad) while the head is at its calibrated neutral.
        torso: the torso's ``yaw, pitch, roll`` targets (rad), within its limits.

    Attributes:
        clamped: readings so far with at least one value clipped to a limit (the feedback's ``clamped``).
        clamped_per_joint: ``[63]`` int, how often each joint was clipped.
        last_clamped: joints clipped in the latest reading.
    """

    def __init__(
        self,
        calibration: Calibration,
        limits_lower: Sequence[float] | np.ndarray,
        limits_upper: Sequence[float] | np.ndarray,
        neck_neutral: Sequence[float] = (0.0, 0.75),
        torso: Sequence[float] = (0.0, 0.0, 0.0),
    ) -> None:
        self.calibration = calibration
        self.lower = _vector(limits_lower, "limits_lower", emb.STATE_DIM)
        self.upper = _vector(limits_upper, "limits_upper", emb.STATE_DIM)
        if np.any(self.lower > self.upper):
            bad = emb.JOINT_NAMES[int(np.flatnonzero(self.lower > self.upper)[0])]
            raise ValidationError("limits", f"the lower limit of {bad} is above its upper limit")
        self.neck_neutral = _vector(neck_neutral, "neck_neutral", len(emb.NECK_JOINTS))
        self.torso = _vector(torso, "torso", len(emb.TORSO_JOINTS))
        if np.any(self.torso < self.lower[emb.TORSO]) or np.any(self.torso > self.upper[emb.TORSO]):
            raise ValidationError("torso", f"{self.torso.tolist()} is outside the torso's limits")
        self._span = self.upper - self.lower
        self._rate = 2 * math.pi * calibration.filter_hz
        self.clamped = 0
        self.clamped_per_joint = np.zeros(emb.STATE_DIM, dtype=np.int64)
        self.last_clamped = 0
        self.reset()

    def reset(self) -> None:
        """Forget the last targets and the filters (the counters stay)."""
        self._arm: dict[Side, np.ndarray | None] = dict.fromkeys(emb.SIDES)
        self._hand: dict[Side, np.ndarray | None] = dict.fromkeys(emb.SIDES)
        self._hand_t: dict[Side, float | None] = dict.fromkeys(emb.SIDES)  # None: no filter state yet
        self._driven: set[tuple[str, Side]] = set()
        self._neck_q = self.neck_neutral.astype(np.float32)
        self._torso_q = self.torso.astype(np.float32)

    def seed_from_state(self, state: Sequence[float] | np.ndarray) -> None:
        """Fill the sides no device has driven yet from the robot's measured joints ``[63]`` (clipped)."""
        q = np.clip(_vector(state, "state", emb.STATE_DIM), self.lower, self.upper)
        for side in emb.SIDES:
            if ("arm", side) not in self._driven:
                self._arm[side] = q[emb.arm_slice(side)]
            if ("hand", side) not in self._driven:
                self._hand[side] = q[emb.hand_slice(side)]

    # --- reading -> targets --------------------------------------------------------------------------------------

    def retarget(self, reading: Reading) -> TeleopTargets:
        """The targets of one reading: the groups it measures (a group with an unknown side stays None)."""
        clipped = 0
        for side, raw in reading.arm.items():
            sl = emb.arm_slice(side)
            q = self.calibration.arm_to_robot(side, raw)
            self._arm[side], n = self._clip(q, self.lower[sl], self.upper[sl], sl)
            self._driven.add(("arm", side))
            clipped += n
        for side, raw in reading.glove.items():
            sl = emb.hand_slice(side)
            u, n = self._clip(self.calibration.glove[side].to_unit(raw, clip=False), 0.0, 1.0, sl)
            target = np.minimum(self.lower[sl] + u * self._span[sl], self.upper[sl])
            self._hand[side] = self._smooth(side, target, reading.t)
            self._driven.add(("hand", side))
            clipped += n
        body = None
        if reading.head is not None:
            self._neck_q, n = self._clip(self._neck(reading.head), self.lower[emb.NECK], self.upper[emb.NECK], emb.NECK)
            clipped += n
        if reading.torso is not None:
            lo, hi = self.lower[emb.TORSO], self.upper[emb.TORSO]
            self._torso_q, n = self._clip(np.asarray(reading.torso, dtype=np.float64), lo, hi, emb.TORSO)
            clipped += n
        if reading.head is not None or reading.torso is not None:
            body = np.concatenate([self._neck_q, self._torso_q]).astype(np.float32)
        self.last_clamped = clipped
        self.clamped += int(clipped > 0)
        return TeleopTargets(
            arm=_both(self._arm) if reading.arm else None,
            hand=_both(self._hand) if reading.glove else None,
            body=body,
        )

    def _clip(self, x: np.ndarray, lo: np.ndarray | float, hi: np.ndarray | float, sl: slice) -> tuple[np.ndarray, int]:
        """``x`` clipped to ``[lo, hi]``, each clipped entry counted against the joints of ``sl``."""
        out = np.clip(x, lo, hi)
        hit = out != x
        n = int(np.count_nonzero(hit))
        if n:
            self.clamped_per_joint[sl] += hit
        return out, n

    def _smooth(self, side: Side, target: np.ndarray, t: float) -> np.ndarray:
        """First-order low-pass at ``filter_hz`` on device time; a first sample or a clock going back resets it."""
        prev, t_prev = self._hand[side], self._hand_t[side]
        self._hand_t[side] = t
        if self._rate == 0 or prev is None or t_prev is None or t < t_prev:
            return target
        alpha = 1.0 - math.exp(-self._rate * (t - t_prev))
        return prev + alpha * (target - prev)

    def _neck(self, head: np.ndarray) -> np.ndarray:
        yaw, pitch = head_yaw_pitch(head)
        d_yaw = (yaw - self.calibration.head_yaw + math.pi) % (2 * math.pi) - math.pi
        d_pitch = pitch - self.calibration.head_pitch
        return self.neck_neutral + np.array([d_yaw, d_pitch])

    # --- targets -> reading (virtual operators) -------------------------------------------------------------------

    def to_reading(self, targets: TeleopTargets, seq: int, t: float, pedals: Pedals | None = None) -> Reading:
        """The reading that retargets to ``targets`` (clipped): device units through the calibration.

        The head says the neck targets and the ``torso`` field the torso's; the head's offsets from the neutral
        are held within half a turn of yaw and a quarter turn of pitch, all a head pose can say.
        """
        arm, glove, head, torso = {}, {}, None, None
        if targets.arm is not None:
            q = np.asarray(targets.arm, dtype=np.float64)
            arm = {s: self.calibration.arm_to_device(s, q[_ARM_LOCAL[s]]) for s in emb.SIDES}
        if targets.hand is not None:
            q = np.asarray(targets.hand, dtype=np.float64)
            for s in emb.SIDES:
                sl = emb.hand_slice(s)
                span = self._span[sl]
                u = np.divide(q[_HAND_LOCAL[s]] - self.lower[sl], span, out=np.zeros(emb.HAND_DOF), where=span > 0)
                glove[s] = self.calibration.unit_to_glove(s, u)
        if targets.body is not None:
            d_yaw, d_pitch = np.asarray(targets.body[:2], dtype=np.float64) - self.neck_neutral
            cal = self.calibration
            yaw = cal.head_yaw + float(np.clip(d_yaw, HEAD_MARGIN - math.pi, math.pi - HEAD_MARGIN))
            quarter = math.pi / 2 - HEAD_MARGIN
            pitch = float(np.clip(cal.head_pitch + d_pitch, -quarter, quarter))
            head = head_quaternion(yaw, pitch)
            torso = np.asarray(targets.body[2:], dtype=np.float64)
        return Reading(seq=seq, t=t, arm=arm, glove=glove, head=head, pedals=pedals, torso=torso)


def _both(last: dict[Side, np.ndarray | None]) -> np.ndarray | None:
    """``[2 * dim]`` float32 left then right, or None while a side is unknown."""
    left, right = last["left"], last["right"]
    if left is None or right is None:
        return None
    return np.concatenate([left, right]).astype(np.float32)


def _vector(value: Sequence[float] | np.ndarray, name: str, dim: int) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (dim,):
        raise ValidationError(name, f"expected shape [{dim}], got {list(arr.shape)}")
    if not np.isfinite(arr).all():
        raise ValidationError(name, "expected finite numbers")
    return arr

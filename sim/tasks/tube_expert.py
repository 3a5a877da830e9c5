"""The scripted tube-rearranging operator: the right hand lifts the tube and turns it upright, the left takes it
in a side grip near its open end and inserts it.

Both hands hold the tube with the tripod pinch *across the fingertips*: the tube runs along the hand's ``y`` axis,
index and middle on one side of it, the thumb on the other (:func:`~sim.tasks.tube_arms.side_frame`), so the
contacts are spread along the tube and the grip does not hinge. The whole half turn (inverted to upright) is the
right's: two quarter turns about the fingers' axis, palm beside the tube, then palm down, then a handshake pose
(palm toward the midline, thumb up). The left takes the standing tube thumb down, fingers turned toward the
midline (:attr:`TubeExpertConfig.left_yaw`; thumb down with the fingers forward is past the left wrist's range),
so its thumb and palm reach at most about 22 mm below the grip inside the rack's footprint and the grip can stay
on the tube's upper 20 mm through the insertion. The right holds the lower end, its thumb up: the two hands' bulk
points away from each other along the tube.

1. Right: palm beside the tube, fingers forward, pinch the inverted tube near its closed end (the hand above the
   grip, clear of the rack). The closing pinch leans the tube in its 2 mm clearance until it jams; unless it leans
   well away from the palm, the palm turns about the tube's lower end by the lean (and shifts that end back to the
   slot's axis) so it stands free again. Then lift it out; a pick that leaves it behind or tipped is redone.
2. Right: carry it to the handover, turning palm-down, then on to the handshake pose: the tube stands upright,
   open end up; the palm then turns by the tube's observed tilt.
3. Left: from straight above (its open pinch slides down over the open end), side-pinch the tube 20 mm below
   its open end with :func:`sim.hand.tube_pinch` (the pinch that keeps squeezing past its 10 mm anchor); the
   right opens and backs away.
4. Left: carry it over the target slot, stand its axis vertical (turning the palm by the observed tilt), re-aim
   from where the tube really is, and descend slowly under a force guard: the vertical palm force from the left
   arm's torques, ``f = -(J^T)^+ (tau - tau_0)``, and the pad-load change, each against a baseline that follows
   slow drift. Resistance before the slot bottom is a jam: back off and try the next point of a sunflower spiral
   around the slot's axis; resistance near the bottom is the seat. Then open quickly (a slow opening tips the
   tube onto the rim, its lower end off the axis), back away along the palm normal and rise.
"""

from __future__ import annotations

from collections.abc import Generator, Iterator
from dataclasses import dataclass

import numpy as np

from services.common import embodiment as emb
from sim import hand as sim_hand
from sim.objects import TUBE
from sim.scenes import tubes as scene
from sim.simulator import Simulator
from sim.tasks.base import ExpertCommand
from sim.tasks.tube_arms import DT, TwoPalms, pinch, rotation, rotvec, side_frame, tube_pinch

GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))
TIP_RADIUS = 0.009  # fingertip capsule radius, m: the pinch's tip sites stop this far outside the glass
UP, LEVEL = np.array([0.0, 0.0, 1.0]), np.array([0.0, 1.0, 0.0])
RIGHT_PICK_SEED = np.array([0.0, 0.2, -0.3, 0.25, 0.1, -0.57, -2.6, 0.85, 0.38])
"""Right chain angles (torso yaw, pitch, the arm's seven) near the pick, its forearm turned the far way round
(wrist yaw near -2.6 rad): the IK's solution from home ends at the other limit (+2.8), 13-18 deg short of the
pick frame, and the half turn from there throws the tube; from this branch the pick is reached within ~1 mm and
the half turn by way of palm up stays in range (tracked within ~3 mm)."""


@dataclass(frozen=True)
class TubeExpertConfig:
    """Geometry (m), speeds (m/s), forces (N) and timing of the scripted rearrangement."""

    right_grip: float = 0.022  # the right's pinch centre this far along the axis from the closed end
    left_grip: float = 0.020  # the left's pinch centre this far below the open end
    left_yaw: float = 0.8  # rad: the left's fingers turned this far from forward toward the midline (thumb down)
    standoff: float = 0.0  # the right palm stops this much short of the pinch centre's depth (along its normal)
    left_standoff: float = -0.006  # the same for the left (thumb down, its pinch closes short of the pinch centre)
    preshape: float = 0.012  # pinch opened this far past the glass before it closes around it
    squeeze: float = 0.012  # the right's :func:`~sim.hand.tube_pinch` closed this far inside the glass at the pick
    carry_squeeze: float = 0.012  # ... and this far once the tube is out of the rack
    left_squeeze: float = 0.018  # the left's :func:`~sim.hand.tube_pinch` closed this far inside the glass
    pick_tries: int = 3
    restand: int = 2  # turns that stand the pinched tube back up in its slot before the lift
    restand_shift: float = 1.0  # ... shifting its lower end this fraction of the way back to the slot's axis
    restand_away: float = 0.008  # ... not when its closed end leans more than this away from the palm, m
    max_tilt: float = 0.5  # rad: a lifted tube tipped further than this from inverted (or presented) is a failure
    hover: float = 0.06  # the palm's approach distance before a grasp
    pick_above: float = 0.12  # the right comes down onto the tube from this far straight above the grasp
    lift: float = 0.07  # the right palm rises this far after the pinch (the slot is 40 mm deep)
    handover: tuple[float, float, float] = (0.38, -0.07, 0.95)  # right palm site at the handover
    carry: float = 0.03  # tube bottom above the rack top while carrying
    align: float = 0.005  # tube bottom above the rack top where an insertion try starts
    move_speed: float = 0.25
    turn_speed: float = 0.10  # palm path speed while a hand turns the held tube
    carry_speed: float = 0.05  # the left's palm speed carrying the hanging tube to the target
    descend_speed: float = 0.015
    jam_force: float = 3.0
    jam_tactile: float = 2.0
    baseline_rate: float = 0.05
    seat_depth: float = 0.004  # tube bottom within this of the slot bottom: resistance here is the seat
    spiral_step: float = 0.0008
    search_tries: int = 25
    insert_offset: tuple[float, float] = (0.0, 0.0)  # the expert's misjudgement of the target slot's axis
    sag_gain: float = 0.15
    release_ticks: int = 8  # the seated tube's left pinch opens this fast: slower, the fingers tip it onto the rim


class TubeExpert(TwoPalms):
    """Rearranges the tube of ``sim``'s current episode into the target slot.

    Attributes:
        log: one event per phase reached (``pick``, ``lifted``, ``regrasp``, ``present``, ``handover``,
            ``carry``, ``jam``, ``seated``, ``gave_up``, ``dropped``, ``release``).
        trace: ``(tube bottom above the slot bottom m, palm force N, pad load change N)`` per insertion tick.
    """

    cfg: TubeExpertConfig

    def __init__(self, sim: Simulator, cfg: TubeExpertConfig | None = None) -> None:
        self.log: list[str] = []
        self.trace: list[tuple[float, float, float]] = []
        super().__init__(sim, cfg or TubeExpertConfig())

    def _run(self) -> Iterator[ExpertCommand]:
        if (yield from self._pick()) and (yield from self._present()) and (yield from self._handover()):
            outcome = yield from self._insert()
            self.log.append(outcome)
            yield from self._release()
        while True:
            yield self._command()

    # --- grasping ------------------------------------------------------------------------------

    def _on_axis(self, from_closed: float) -> np.ndarray:
        """``[3]`` the point of the tube's axis ``from_closed`` m from its closed end."""
        c, u = self.tube()
        return c + u * (from_closed - TUBE.length / 2)

    def _grip_palm(self, side: emb.Side, rot: np.ndarray, point: np.ndarray) -> np.ndarray:
        """The palm site that puts ``side``'s pinch centre on ``point`` with the palm frame ``rot``."""
        cx, cy, cz = sim_hand.PINCH_CENTRE
        standoff = self.cfg.standoff if side == "right" else self.cfg.left_standoff
        return point - rot @ np.array([cx, cy if side == "right" else -cy, cz + standoff])

    def _open_pinch(self) -> np.ndarray:
        return pinch(TUBE.radius + TIP_RADIUS + self.cfg.preshape)

    def _grasp(self, side: emb.Side, rot: np.ndarray, point: float, way: np.ndarray) -> Iterator[ExpertCommand]:
        """Open ``side``'s pinch, come in along the unit direction ``way`` (frame ``rot``) to the tube ``point`` m
        from its closed end, and close the pinch."""
        arm = self.arms[side]
        yield from self._shape(side, self._open_pinch(), ticks=15)
        grasp = self._grip_palm(side, rot, self._on_axis(point))
        approach = grasp - self.cfg.hover * way
        yield from self._move(side, approach + [0, 0, self.cfg.hover], turn=rotvec(rot @ arm.rot.T))
        yield from self._move(side, approach, speed=0.1)
        yield from self._move(side, self._grip_palm(side, rot, self._on_axis(point)), speed=0.06)
        yield from self._shape(side, self._closed_pinch(side), ticks=40)

    def _closed_pinch(self, side: emb.Side) -> np.ndarray:
        """The right's pinch closed ``squeeze`` inside the glass; the left's harder :func:`~sim.hand.tube_pinch`."""
        if side == "right":
            return tube_pinch(TUBE.radius + TIP_RADIUS - self.cfg.squeeze)
        return tube_pinch(TUBE.radius + TIP_RADIUS - self.cfg.left_squeeze)

    def _lifted(self) -> bool:
        """The tube out of the rack, still hanging inverted within ``max_tilt``, and in the right hand."""
        c, u = self.tube()
        out = self.tube_ends()[1][2] > scene.RACK_TOP + 0.01
        near = self._held("right")
        return bool(out and near and -u[2] > np.cos(self.cfg.max_tilt))

    # --- the script ----------------------------------------------------------------------------

    def _pick(self) -> Generator[ExpertCommand, None, bool]:
        """Right: pinch the inverted tube near its closed end, palm beside it, and lift it out (redone on a miss)."""
        right = self.arms["right"]
        for _ in range(self.cfg.pick_tries):
            self.log.append("pick")
            top = self.tube_ends()[0][2]
            yield from self._move("right", np.array([*right.goal[:2], max(right.goal[2], top + self.cfg.pick_above)]))
            yield from self._shape("right", self._open_pinch(), ticks=15)
            # in joint space to straight above the grasp, on the branch of RIGHT_PICK_SEED, then down over the tube
            rot = side_frame(self.tube()[1], -LEVEL)
            grasp = self._grip_palm("right", rot, self._on_axis(self.cfg.right_grip))
            seed = self.solve("right", grasp, rot, RIGHT_PICK_SEED)
            yield from self._joint_move("right", grasp + [0, 0, self.cfg.pick_above], rot, seed, speed=3.0)
            yield from self._move("right", grasp, speed=0.06)
            yield from self._shape("right", self._closed_pinch("right"), ticks=40)
            for _ in range(self.cfg.restand):  # the closing pinch leans the tube in its slot: stand it back up
                yield from self._restand()
            yield from self._move("right", right.goal + [0, 0, self.cfg.lift], speed=0.1)
            if self._lifted():
                self.log.append("lifted")
                return True
            self.log.append("regrasp")
            # lower it back toward the slot before opening, so a tipped tube is not dropped from the lift height
            yield from self._move("right", right.goal - [0, 0, self.cfg.lift - 0.01], speed=0.05)
            yield from self._shape("right", self._open_pinch(), ticks=20)
            yield from self._move("right", right.goal + self.cfg.hover * LEVEL, speed=0.1)
        return False

    def _source_axis(self) -> np.ndarray:
        """``[2]`` the axis (x, y) of the source slot nearest the tube's lower end."""
        low = self.tube_ends()[1]
        axes = [scene.slot_bottom(self.sim.model, self.sim.data, i)[:2] for i in scene.SOURCE_SLOTS]
        return min(axes, key=lambda a: float(np.linalg.norm(a - low[:2])))

    def _restand(self) -> Iterator[ExpertCommand]:
        """Right, pinch closed on the tube still in its slot: turn the palm about the tube's lower end by the
        tube's lean from inverted, and shift it so the lower end comes back to the slot's axis."""
        right = self.arms["right"]
        _, u = self.tube()
        top, low = self.tube_ends()
        if (top - low) @ right.rot[:, 2] > self.cfg.restand_away:
            return  # leaning well away from the palm: the fingertips hold it, and turning it back pushes it out
        w = np.cross(u, -UP)
        turn = w / max(np.linalg.norm(w), 1e-9) * np.arccos(np.clip(-u[2], -1.0, 1.0))
        shift = np.array([*(self._source_axis() - low[:2]), 0.0]) * self.cfg.restand_shift
        goal = low + rotation(turn) @ (right.goal - low) + shift
        yield from self._move("right", goal, speed=0.02, turn=turn, settle=10)

    def _left_frame(self) -> np.ndarray:
        """The left's grasp frame at the handover: thumb down, fingers turned ``left_yaw`` toward the midline."""
        return rotation(np.array([0.0, 0.0, -self.cfg.left_yaw])) @ side_frame(UP, LEVEL)

    def _present(self) -> Generator[ExpertCommand, None, bool]:
        """Right: squeeze (``carry_squeeze``), to the handover, turning palm-up (the tube level), then to the
        handshake pose (the tube upright, open end up), then by the tube's observed tilt."""
        self.log.append("present")
        right = self.arms["right"]
        yield from self._shape("right", tube_pinch(TUBE.radius + TIP_RADIUS - self.cfg.carry_squeeze), ticks=10)
        turn = rotvec(side_frame(-LEVEL, UP) @ right.rot.T)  # by way of palm up: see RIGHT_PICK_SEED
        yield from self._move("right", np.array(self.cfg.handover), speed=self.cfg.turn_speed, turn=turn, settle=10)
        turn = rotvec(side_frame(UP, LEVEL) @ right.rot.T)
        yield from self._move("right", right.goal, speed=self.cfg.turn_speed, turn=turn, settle=25)
        for _ in range(2):  # the grip lets the tube turn a little: stand it up from where it really is
            yield from self._move("right", right.goal, speed=0.05, turn=self._tilt(), settle=15)
        return bool(self.tube()[1][2] > np.cos(self.cfg.max_tilt) and self._held("right"))

    def _handover(self) -> Generator[ExpertCommand, None, bool]:
        """Left: side-pinch the standing tube near its open end, thumb down, coming from above; right: open and
        back away."""
        self.log.append("handover")
        right = self.arms["right"]
        rot = self._left_frame()
        yield from self._grasp("left", rot, TUBE.length - self.cfg.left_grip, -UP)
        yield from self._hold(10)
        yield from self._shape("right", self._open_pinch(), ticks=20)
        yield from self._move("right", right.goal - 0.05 * right.rot[:, 2], speed=0.1, settle=0)
        yield from self._move("right", right.goal + [-0.05, -0.10, -0.05], settle=5)
        return self._held("left")

    def _over_slot(self, height: float, shift: np.ndarray) -> np.ndarray:
        """The left palm goal that puts the tube's lower end ``shift`` off the target slot, ``height`` above the top."""
        slot = scene.slot_bottom(self.sim.model, self.sim.data, scene.TARGET_SLOT)
        target = np.array([*(slot[:2] + self.cfg.insert_offset), scene.RACK_TOP + height]) + shift
        return self.arms["left"].goal + target - self.tube_ends()[1]

    def _tilt(self) -> np.ndarray:
        """The rotation vector (world, rad) that would turn the tube's axis (open end) back to vertical."""
        _, u = self.tube()
        v = np.cross(u, UP)
        return v / max(np.linalg.norm(v), 1e-9) * np.arccos(np.clip(u[2], -1.0, 1.0))

    def _insert(self) -> Generator[ExpertCommand, None, str]:
        """Left: stand the tube up, carry it over the target slot and search for the seat: ``seated``, ``dropped``,
        ``gave_up``."""
        self.log.append("carry")
        left = self.arms["left"]
        over = self._over_slot(self.cfg.carry, np.zeros(3))
        yield from self._move("left", over, speed=self.cfg.carry_speed, settle=30)
        for k in range(self.cfg.search_tries):
            if not self._held("left"):
                return "dropped"
            r = self.cfg.spiral_step * np.sqrt(k)
            shift = r * np.array([np.cos(k * GOLDEN_ANGLE), np.sin(k * GOLDEN_ANGLE), 0.0])
            for _ in range(2):  # the grip lets the tube turn a little: re-aim from where it really is
                yield from self._move("left", left.goal, speed=0.05, turn=self._tilt())
                yield from self._move("left", self._over_slot(self.cfg.align, shift), speed=0.05, settle=15)
            outcome = yield from self._descend()
            if not self._held("left"):  # a tube that fell into another slot also ends at the slots' bottom height
                return "dropped"
            if outcome == "seated":
                return "seated"
            self.log.append("jam")
            yield from self._move("left", left.goal + [0, 0, 0.004], speed=0.05, settle=5)
        return "gave_up"

    def _held(self, side: emb.Side) -> bool:
        """The tube's centre within reach of ``side``'s palm (it has not fallen out of the grip)."""
        return bool(np.linalg.norm(self.tube()[0] - self.palm(side)) < 0.09)

    def _bottom(self) -> float:
        """The tube's lower end above the target slot's bottom, m."""
        slot = scene.slot_bottom(self.sim.model, self.sim.data, scene.TARGET_SLOT)
        return float(self.tube_ends()[1][2] - slot[2])

    def _descend(self) -> Generator[ExpertCommand, None, str]:
        """Down at the insertion speed until the tube seats (``seated``) or meets resistance early (``jam``)."""
        arm = self.arms["left"]
        tau0, base = self._arm_torque("left").copy(), np.array([0.0, self.pad_load("left")])
        arm.integrate = np.array([1.0, 1.0, 0.0])
        depth = scene.DEPTH + self.cfg.align + 0.008
        try:
            for _ in range(int(depth / (self.cfg.descend_speed * DT))):
                arm.goal = arm.goal - [0.0, 0.0, self.cfg.descend_speed * DT]
                yield self._command()
                bottom = self._bottom()
                raw = np.array([self.palm_force("left", tau0), self.pad_load("left")])
                force, pads = raw[0] - base[0], abs(raw[1] - base[1])
                self.trace.append((bottom, force, pads))
                if bottom <= self.cfg.seat_depth / 2:
                    return "seated"
                if force > self.cfg.jam_force or pads > self.cfg.jam_tactile:
                    return "seated" if bottom <= self.cfg.seat_depth else "jam"
                base += self.cfg.baseline_rate * (raw - base)
            return "seated" if self._bottom() <= self.cfg.seat_depth else "jam"
        finally:
            arm.integrate = np.ones(3)

    def _release(self) -> Iterator[ExpertCommand]:
        """Left: open, back away along the palm normal and rise."""
        self.log.append("release")
        left = self.arms["left"]
        yield from self._shape("left", self._open_pinch(), ticks=self.cfg.release_ticks)
        yield from self._move("left", left.goal - 0.05 * left.rot[:, 2], speed=0.1, settle=0)
        yield from self._move("left", left.goal + [0, 0, 0.08], speed=0.1)

"""The scripted tube-rearranging operator: right hand picks and flips the tube, left hand takes it and inserts it.

The expert reads the sim (the tube's pose, the palm sites, joint torques and fingertip wrenches) and sends joint
targets only. Each palm follows Cartesian waypoints by IK on its palm site every tick (:func:`sim.tasks.ik.
solve_palm`, with an integral term against gravity sag); both arms' solves share one torso lean, pinned by
:class:`PinnedTorso`, so the two chains never fight over the torso joints. The hands use the top-down tripod
pinch (:func:`sim.hand.pinch`).

1. Right: pinch the inverted tube near its top (its closed end) and lift it out of the rack; a pick that leaves
   it behind is redone.
2. Right: carry it to the handover pose, turn the palm's fingers 45° toward the midline, then roll the palm
   half a turn about the fingers' axis: the palm faces up, the tube stands on it upright (open end up).
3. Left: pinch the tube near its open end from above; the right opens and retreats down and away.
4. Left: carry the tube over the target slot, stand its axis vertical (turning the palm by the tube's observed
   tilt), re-aim from where the tube really is, and descend slowly under a force guard: the vertical palm force
   from the left arm's torques, ``f = -(J^T)^+ (tau - tau_0)``, and the pad-load change, each against a
   baseline that follows slow drift. Resistance before the slot bottom is a jam: back off and try the next point
   of a sunflower spiral around the slot's axis; resistance near the bottom is the seat. Then release.
"""

from __future__ import annotations

from collections.abc import Generator, Iterator
from dataclasses import dataclass, field

import mujoco
import numpy as np

from services.common import embodiment as emb
from services.common.teleop import TeleopTargets
from sim import hand as sim_hand
from sim.objects import TUBE
from sim.scenes import tubes as scene
from sim.simulator import SimState, Simulator
from sim.tasks import ik
from sim.tasks.base import Expert, ExpertCommand

DT = 1.0 / emb.CONTROL_HZ
GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))
PALM_DOWN = np.diag([1.0, -1.0, -1.0])
"""The palm frame with the fingers along world +x and the palm facing down."""
TIP_RADIUS = 0.009  # fingertip capsule radius, m: the pinch's tip sites stop this far outside the glass
TORSO_PITCH = 0.2  # rad: the lean at which both palms reach the rack, the handover and a palm-up right hand


@dataclass(frozen=True)
class PinnedTorso:
    """What :func:`~sim.tasks.ik.solve_palm` reads of a simulator (``model``, ``data``), with the torso pinned.

    The model is a copy whose torso joint ranges are the single value ``lean``, so the solve's clipping keeps
    the torso there and both arms' chains agree on it.
    """

    model: mujoco.MjModel
    data: mujoco.MjData

    @classmethod
    def of(cls, sim: Simulator, lean: tuple[float, float]) -> PinnedTorso:
        m = mujoco.MjModel.from_xml_string(sim.spec.xml())
        for name, v in zip(ik.TORSO_LEAN, lean, strict=True):
            m.jnt_range[m.joint(name).id] = (v, v)
        return cls(m, sim.data)


@dataclass(frozen=True)
class TubeExpertConfig:
    """Geometry (m), speeds (m/s), forces (N) and timing of the scripted rearrangement."""

    grasp_gap: float = 0.006  # palm face beyond the tube's end at a grasp
    preshape: float = 0.012  # pinch opened this far past the glass before it closes around it
    squeeze: float = 0.010  # pinch closed this far inside the glass
    pick_tries: int = 3
    hover: float = 0.06
    lift: float = 0.07  # the right palm rises this far after the pinch (the slot is 40 mm deep)
    handover: tuple[float, float, float] = (0.37, -0.04, 0.90)  # right palm site at the handover
    finger_yaw: float = np.pi / 4  # right fingers turned toward the midline before the roll
    carry: float = 0.03  # tube bottom above the rack top while carrying
    align: float = 0.005  # tube bottom above the rack top where an insertion try starts
    move_speed: float = 0.25
    roll_speed: float = 0.08
    descend_speed: float = 0.015
    jam_force: float = 3.0
    jam_tactile: float = 2.0
    baseline_rate: float = 0.05
    seat_depth: float = 0.004  # tube bottom within this of the slot bottom: resistance here is the seat
    spiral_step: float = 0.0008
    search_tries: int = 25
    insert_offset: tuple[float, float] = (0.0, 0.0)  # the expert's misjudgement of the target slot's axis
    sag_gain: float = 0.15


@dataclass
class _Arm:
    """One arm's command state: its IK chain, palm goal (position, frame), sag bias and hand targets."""

    side: emb.Side
    idx: np.ndarray
    site: int
    q: np.ndarray
    goal: np.ndarray
    rot: np.ndarray
    hand: np.ndarray = field(default_factory=lambda: np.zeros(len(emb.HAND_JOINT_SUFFIXES)))
    bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    integrate: np.ndarray = field(default_factory=lambda: np.ones(3))


class TubeExpert(Expert):
    """Rearranges the tube of ``sim``'s current episode into the target slot.

    Attributes:
        log: one event per phase reached (``pick``, ``lifted``, ``regrasp``, ``flip``, ``handover``,
            ``carry``, ``jam``, ``seated``, ``gave_up``, ``dropped``, ``release``).
        trace: ``(tube bottom above the slot bottom m, palm force N, pad load change N)`` per insertion tick.
    """

    def __init__(self, sim: Simulator, cfg: TubeExpertConfig | None = None) -> None:
        self.sim, self.cfg = sim, cfg or TubeExpertConfig()
        self.log: list[str] = []
        self.trace: list[tuple[float, float, float]] = []
        self._view = PinnedTorso.of(sim, (0.0, TORSO_PITCH))
        self.arms = {s: self._arm(s) for s in ("left", "right")}
        self._state: SimState | None = None
        self._script = self._run()
        self._last: ExpertCommand | None = None

    def _arm(self, side: emb.Side) -> _Arm:
        idx, site = ik.chain_index(side), self.sim.model.site(ik.palm_site(side)).id
        q = self.sim.data.ctrl[idx].copy()
        q[1] = TORSO_PITCH
        pos, rot = self.sim.data.site_xpos[site].copy(), self.sim.data.site_xmat[site].reshape(3, 3).copy()
        return _Arm(side, idx, site, q, pos, rot)

    def act(self, state: SimState, step: int) -> ExpertCommand:
        self._state = state
        self._last = next(self._script, self._last)
        assert self._last is not None
        return self._last

    # --- reading the sim ---------------------------------------------------------------------

    def palm(self, side: emb.Side) -> np.ndarray:
        return self.sim.data.site_xpos[self.arms[side].site].copy()

    def tube(self) -> tuple[np.ndarray, np.ndarray]:
        """``(centre [3], unit axis toward the open end [3])``."""
        body = self.sim.model.body(TUBE.name).id
        return self.sim.data.xpos[body].copy(), self.sim.data.xmat[body].reshape(3, 3)[:, 2].copy()

    def tube_ends(self) -> tuple[np.ndarray, np.ndarray]:
        """``(upper end, lower end)`` of the tube's axis, whichever way it points."""
        c, u = self.tube()
        u = u if u[2] >= 0 else -u
        return c + u * TUBE.length / 2, c - u * TUBE.length / 2

    def palm_force(self, side: emb.Side, tau0: np.ndarray) -> float:
        """Upward force on ``side``'s palm, N, from its arm's torques relative to ``tau0``."""
        jac = np.zeros((3, self.sim.model.nv))
        mujoco.mj_jacSite(self.sim.model, self.sim.data, jac, None, self.arms[side].site)
        dofs = ik.chain_dofs(self.sim.model, emb.JOINT_NAMES[emb.arm_slice(side)])[1]
        f, *_ = np.linalg.lstsq(jac[:, dofs].T, -(self._arm_torque(side) - tau0), rcond=None)
        return float(f[2])

    def _arm_torque(self, side: emb.Side) -> np.ndarray:
        assert self._state is not None
        return self._state.force[emb.ARM_DOF :] if side == "right" else self._state.force[: emb.ARM_DOF]

    def pad_load(self, side: emb.Side) -> float:
        """Sum of ``side``'s fingertip pad forces (``fz``), N."""
        assert self._state is not None
        tips = self._state.tactile[30:] if side == "right" else self._state.tactile[:30]
        return float(tips.reshape(5, 6)[:, 2].sum())

    # --- commanding ----------------------------------------------------------------------------

    def _command(self) -> ExpertCommand:
        """Targets that bring both palm sites to their goals (torso pinned), with both hands' targets."""
        q = self.sim.data.ctrl[: emb.STATE_DIM].copy()
        for arm in self.arms.values():
            arm.bias += self.cfg.sag_gain * arm.integrate * (arm.goal - self.palm(arm.side))
            goal = ik.PalmGoal(arm.goal + arm.bias, tuple(arm.rot[:, 0]), tuple(arm.rot[:, 2]))
            arm.q = ik.solve_palm(self._view, arm.side, arm.q, goal, ik.IKConfig(iters=12))  # type: ignore[arg-type]
            q[arm.idx] = arm.q
            q[emb.hand_slice(arm.side)] = arm.hand
        return ExpertCommand(TeleopTargets(arm=q[emb.ARM], hand=q[emb.HAND], body=q[emb.BODY]))

    def _move(
        self,
        side: emb.Side,
        goal: np.ndarray,
        speed: float | None = None,
        settle: int = 10,
        turn: np.ndarray | None = None,
    ) -> Iterator[ExpertCommand]:
        """A straight path of ``side``'s palm goal to ``goal``, turning its frame by rotation vector ``turn``."""
        arm = self.arms[side]
        start, rot0 = arm.goal.copy(), arm.rot.copy()
        turn = np.zeros(3) if turn is None else turn
        dist = max(np.linalg.norm(goal - start), 0.05 * np.linalg.norm(turn))  # 0.05 m of path per radian
        n = max(1, int(dist / ((speed or self.cfg.move_speed) * DT)))
        for k in range(1, n + 1 + settle):
            a = min(k / n, 1.0)
            s = 3 * a * a - 2 * a**3
            arm.rot = rotation(s * turn) @ rot0
            arm.goal = start + s * (goal - start)
            yield self._command()

    def _shape(self, side: emb.Side, hand: np.ndarray, ticks: int = 30) -> Iterator[ExpertCommand]:
        """Move ``side``'s hand targets linearly to ``hand`` over ``ticks`` while the palms hold (no sag integral)."""
        arm = self.arms[side]
        start, integrate = arm.hand.copy(), arm.integrate.copy()
        arm.integrate = np.zeros(3)
        for k in range(1, ticks + 1):
            arm.hand = start + k / ticks * (hand - start)
            yield self._command()
        arm.integrate = integrate

    def _hold(self, ticks: int) -> Iterator[ExpertCommand]:
        for _ in range(ticks):
            yield self._command()

    # --- the script ----------------------------------------------------------------------------

    def _run(self) -> Iterator[ExpertCommand]:
        if (yield from self._pick()) and (yield from self._flip()) and (yield from self._handover()):
            outcome = yield from self._insert()
            yield from self._release("left", 0.10)
            self.log.append(outcome)
        while True:
            yield self._command()

    def _grasp_palm(self, side: emb.Side, rot: np.ndarray) -> np.ndarray:
        """The palm site that puts ``side``'s pinch centre on the tube's axis, the palm face past its upper end."""
        cx, cy, cz = sim_hand.PINCH_CENTRE
        local = np.array([cx, cy if side == "right" else -cy, cz])
        top, _ = self.tube_ends()
        return top + np.array([0.0, 0.0, self.cfg.grasp_gap - cz]) - rot @ local

    def _open_pinch(self) -> np.ndarray:
        return pinch(TUBE.radius + TIP_RADIUS + self.cfg.preshape)

    def _grasp(self, side: emb.Side, rot: np.ndarray) -> Iterator[ExpertCommand]:
        """Open ``side``'s pinch, come down over the tube's upper end with the palm frame ``rot`` and close it.

        The palm first rises to the hover height where it is, then crosses over, so it never sweeps the tube.
        """
        arm = self.arms[side]
        yield from self._shape(side, self._open_pinch(), ticks=15)
        above = self._grasp_palm(side, rot) + [0, 0, self.cfg.hover]
        yield from self._move(side, np.array([*arm.goal[:2], max(arm.goal[2], above[2])]), settle=0)
        yield from self._move(side, above, turn=rotvec(rot @ arm.rot.T))
        yield from self._move(side, self._grasp_palm(side, rot), speed=0.08)
        yield from self._shape(side, pinch(TUBE.radius + TIP_RADIUS - self.cfg.squeeze), ticks=40)

    def _pick(self) -> Generator[ExpertCommand, None, bool]:
        """Right: pinch the inverted tube near its top and lift it out of the slot (redone when it stays behind)."""
        for _ in range(self.cfg.pick_tries):
            self.log.append("pick")
            yield from self._grasp("right", PALM_DOWN)
            yield from self._move("right", self.arms["right"].goal + [0, 0, self.cfg.lift], speed=0.1)
            if self.tube_ends()[1][2] > scene.RACK_TOP + 0.01:
                self.log.append("lifted")
                return True
            self.log.append("regrasp")
            yield from self._shape("right", self._open_pinch(), ticks=20)
        return False

    def _flip(self) -> Generator[ExpertCommand, None, bool]:
        """Right: to the handover pose, fingers turned toward the midline, then rolled half a turn: palm up."""
        self.log.append("flip")
        yaw = np.array([0.0, 0.0, self.cfg.finger_yaw])
        yield from self._move("right", np.array(self.cfg.handover), turn=yaw)
        fingers = self.arms["right"].rot[:, 0]
        yield from self._move("right", self.arms["right"].goal, speed=self.cfg.roll_speed, turn=np.pi * fingers)
        yield from self._hold(25)  # the pinch lets the tube swing about its grip line: the left takes it as it leans
        _, u = self.tube()
        return bool(u[2] > np.cos(0.5) and np.linalg.norm(self.tube()[0] - self.palm("right")) < 0.12)

    def _handover(self) -> Generator[ExpertCommand, None, bool]:
        """Left: pinch the tube near its open end from above; right: open, drop away and go back toward home."""
        self.log.append("handover")
        yield from self._grasp("left", axis_frame(self.tube()[1]))
        yield from self._hold(10)
        right = self.arms["right"]
        yield from self._shape("right", self._open_pinch(), ticks=20)
        yield from self._move("right", right.goal - [0, 0, 0.06], speed=0.1, settle=0)
        yield from self._move("right", right.goal + [0.0, -0.12, 0.0], settle=0)
        yield from self._move("left", self.arms["left"].goal + [0, 0, 0.02], speed=0.1)
        return bool(np.linalg.norm(self.tube()[0] - self.palm("left")) < 0.12)

    def _over_slot(self, height: float, shift: np.ndarray) -> np.ndarray:
        """The left palm goal that puts the tube's lower end ``shift`` off the target slot, ``height`` above the top."""
        slot = scene.slot_bottom(self.sim.model, self.sim.data, scene.TARGET_SLOT)
        target = np.array([*(slot[:2] + self.cfg.insert_offset), scene.RACK_TOP + height]) + shift
        return self.arms["left"].goal + target - self.tube_ends()[1]

    def _tilt(self) -> np.ndarray:
        """The rotation vector (world, rad) that would turn the tube's axis (open end) back to vertical."""
        _, u = self.tube()
        v = np.cross(u, [0.0, 0.0, 1.0])
        return v / max(np.linalg.norm(v), 1e-9) * np.arccos(np.clip(u[2], -1.0, 1.0))

    def _insert(self) -> Generator[ExpertCommand, None, str]:
        """Left: carry the tube over the target slot and search for the seat: ``seated``, ``dropped``, ``gave_up``."""
        self.log.append("carry")
        yield from self._move("left", self._over_slot(self.cfg.carry, np.zeros(3)))
        for k in range(self.cfg.search_tries):
            r = self.cfg.spiral_step * np.sqrt(k)
            shift = r * np.array([np.cos(k * GOLDEN_ANGLE), np.sin(k * GOLDEN_ANGLE), 0.0])
            for _ in range(2):  # the pinch lets the tube swing: re-aim from where it really is
                yield from self._move("left", self.arms["left"].goal, speed=0.05, turn=self._tilt())
                yield from self._move("left", self._over_slot(self.cfg.align, shift), speed=0.05)
            outcome = yield from self._descend()
            if outcome == "seated":
                return "seated"
            if np.linalg.norm(self.tube()[0] - self.palm("left")) > 0.12:
                return "dropped"
            self.log.append("jam")
            yield from self._move("left", self.arms["left"].goal + [0, 0, 0.004], speed=0.05, settle=5)
        return "gave_up"

    def _bottom(self) -> float:
        """The tube's lower end above the target slot's bottom, m."""
        slot = scene.slot_bottom(self.sim.model, self.sim.data, scene.TARGET_SLOT)
        return float(self.tube_ends()[1][2] - slot[2])

    def _descend(self) -> Iterator[ExpertCommand]:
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

    def _release(self, side: emb.Side, up: float) -> Iterator[ExpertCommand]:
        self.log.append("release")
        yield from self._shape(side, self._open_pinch(), ticks=20)
        yield from self._move(side, self.arms[side].goal + [0, 0, up])


def axis_frame(up: np.ndarray) -> np.ndarray:
    """A palm-down frame tilted so its palm normal is ``-up`` (a pinch along the tube's axis ``up``), fingers ~ +x."""
    z = -np.asarray(up, dtype=float) / np.linalg.norm(up)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def pinch(half_aperture: float) -> np.ndarray:
    """``[22]`` hand targets of the tripod pinch (:func:`sim.hand.pinch`) at ``half_aperture`` m (either hand)."""
    shape = sim_hand.pinch(half_aperture)
    return np.array([shape[s] for s in emb.HAND_JOINT_SUFFIXES])


def rotation(v: np.ndarray) -> np.ndarray:
    """``[3, 3]`` rotation about ``v``'s direction by ``|v|`` rad."""
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    quat, mat = np.zeros(4), np.zeros(9)
    mujoco.mju_axisAngle2Quat(quat, np.asarray(v, dtype=float) / angle, angle)
    mujoco.mju_quat2Mat(mat, quat)
    return mat.reshape(3, 3)


def rotvec(rot: np.ndarray) -> np.ndarray:
    """The rotation vector (axis times angle, rad) of ``[3, 3]`` ``rot``."""
    quat, vel = np.zeros(4), np.zeros(3)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot, dtype=float).ravel())
    mujoco.mju_quat2Vel(vel, quat, 1.0)
    return vel

"""Two palms by IK on one pinned torso lean: what the tube expert's script is written in.

Each palm follows Cartesian waypoints by IK on its palm site every tick (:func:`sim.tasks.ik.solve_palm`, with
an integral term against gravity sag); both arms' solves share one torso lean, pinned by :class:`PinnedTorso`,
so the two chains never fight over the torso joints. :class:`TwoPalms` reads the sim (the tube's pose, the palm
sites, joint torques, fingertip wrenches) and yields joint targets only; it never writes the sim.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Protocol

import mujoco
import numpy as np

from services.common import embodiment as emb
from services.common.teleop import TeleopTargets
from sim import hand as sim_hand
from sim.objects import TUBE
from sim.simulator import SimState, Simulator
from sim.tasks import ik
from sim.tasks.base import Expert, ExpertCommand

DT = 1.0 / emb.CONTROL_HZ
TORSO_PITCH = 0.2  # rad: the lean at which both palms reach the rack and the handover


class MotionConfig(Protocol):
    """The settings :class:`TwoPalms` reads: the sag integral's gain per tick and the default palm speed, m/s."""

    @property
    def sag_gain(self) -> float: ...
    @property
    def move_speed(self) -> float: ...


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
    track: bool = True  # solve the IK toward ``goal`` each tick (off while a joint-space move drives ``q``)


class TwoPalms(Expert):
    """Both palms' goals, the hands' targets, and the moves a script yields (``cfg``: :class:`MotionConfig`)."""

    def __init__(self, sim: Simulator, cfg: MotionConfig) -> None:
        self.sim, self.cfg = sim, cfg
        self._view = PinnedTorso.of(sim, (0.0, TORSO_PITCH))
        self.arms = {s: self._arm(s) for s in ("left", "right")}
        self._state: SimState | None = None
        self._script = self._run()
        self._last: ExpertCommand | None = None

    def _run(self) -> Iterator[ExpertCommand]:
        """The script: the commands of one episode, tick by tick."""
        while True:
            yield self._command()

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
            if not arm.track:
                q[arm.idx] = arm.q
                q[emb.hand_slice(arm.side)] = arm.hand
                continue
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

    def solve(self, side: emb.Side, goal: np.ndarray, rot: np.ndarray, seed: np.ndarray) -> np.ndarray:
        """``[9]`` chain angles that put ``side``'s palm at ``goal`` (plus its sag bias), frame ``rot``, solved from
        ``seed`` (the pinned torso)."""
        palm_goal = ik.PalmGoal(goal + self.arms[side].bias, tuple(rot[:, 0]), tuple(rot[:, 2]))
        return ik.solve_palm(self._view, side, seed, palm_goal, ik.IKConfig(iters=300))  # type: ignore[arg-type]

    def _joint_move(
        self, side: emb.Side, goal: np.ndarray, rot: np.ndarray, seed: np.ndarray, speed: float = 1.5, settle: int = 10
    ) -> Iterator[ExpertCommand]:
        """``side``'s arm straight in joint space (smoothstep, peak ``speed`` rad/s) to the IK solution for palm
        ``goal`` and frame ``rot`` found from the chain angles ``seed``, then the palm goal there.

        The solve from ``seed`` picks the arm's branch (e.g. which way round the forearm is turned), which the
        tick-by-tick IK from the previous angles then keeps.
        """
        arm = self.arms[side]
        q1, q0 = self.solve(side, goal, rot, seed), arm.q.copy()
        n = max(1, int(1.5 * float(np.abs(q1 - q0).max()) / (speed * DT)))
        arm.track = False
        try:
            for k in range(1, n + 1):
                a = k / n
                arm.q = q0 + (3 * a * a - 2 * a**3) * (q1 - q0)
                yield self._command()
        finally:
            arm.track = True
        arm.goal, arm.rot = goal.copy(), rot.copy()
        yield from self._hold(settle)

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


def pinch(half_aperture: float) -> np.ndarray:
    """``[22]`` hand targets of the tripod pinch (:func:`sim.hand.pinch`) at ``half_aperture`` m (either hand)."""
    return sim_hand.targets(sim_hand.pinch(half_aperture))


def tube_pinch(half_aperture: float) -> np.ndarray:
    """``[22]`` hand targets of :func:`sim.hand.tube_pinch` (the pinch that keeps closing below 10 mm)."""
    return sim_hand.targets(sim_hand.tube_pinch(half_aperture))


def rotation(v: np.ndarray) -> np.ndarray:
    """``[3, 3]`` rotation about ``v``'s direction by ``|v|`` rad (MuJoCo's, valid through pi, unlike
    :func:`sim.tasks.ik.rotvec`'s inverse; the tube's turns reach half a turn)."""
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


def side_frame(axis: np.ndarray, normal: np.ndarray) -> np.ndarray:
    """``[3, 3]`` palm frame for a pinch across the fingertips: hand ``-y`` along ``axis``, palm normal near ``normal``.

    The pinch's fingertips then sit along the tube (index and middle on one side, thumb on the other), so the
    grip resists turning about every axis but the tube's own; ``axis`` is the tube's open-end direction.
    """
    y = -np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    z = np.asarray(normal, dtype=float) - (np.asarray(normal) @ y) * y
    z /= np.linalg.norm(z)
    return np.column_stack([np.cross(y, z), y, z])

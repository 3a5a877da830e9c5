"""The scripted apple-peeling operator: grasp the peeler, then stroke and turn the apple until the ring is off.

The expert reads the sim and sends joint targets only (and the left pedal). The right palm follows Cartesian
waypoints by IK on the right arm (torso held, so the apple in the left hand stays put), with the arm's sag
under gravity fed forward. It wraps the right hand around the peeler's flat handle in its keyed holder (a
power grasp, :func:`sim.hand.peel_power_grasp`) and lifts it out; if the peeler did not rise with the hand,
or later leaves the grip, the expert stops. A stroke turns the hand so the peeler, as it sits in the fist,
stands upright with its shank toward the apple's axis and the blade bar along the surface's horizontal
tangent at an unpeeled patch inside the stroke arc (a feedback trim keeps the bar there), brings the bar in
until it touches and slides it up the patch's meridian across the band's top and back down, the depth
regulated each tick toward a target normal force (read from the blade's contacts, what a wrist force sensor
would give). A patch is only stroked where a kinematic check says the peeler clears the left hand. When no
patch is left to stroke in the arc, the blade withdraws and the left hand turns the apple (a
:class:`Rotator`, pedal pressed) until the nearest open patch is inside the arc, within the rotator's range.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Final

import mujoco
import numpy as np

from services.common import embodiment as emb
from services.common.teleop import Pedals, TeleopTargets
from sim import hand as sim_hand
from sim.objects import PEELER, PEELER_BLADE, PEELER_BODY
from sim.scenes import peeling as scene
from sim.simulator import SimState, Simulator
from sim.tasks import ik
from sim.tasks.base import Expert, ExpertCommand
from sim.tasks.peel_model import blade_contacts
from sim.tasks.peel_rotate import CopilotRotate, LocalRotate, PedalRotate, Rotator, solve_arm

DT = 1.0 / emb.CONTROL_HZ


@dataclass(frozen=True)
class PeelExpertConfig:
    """Geometry (m, rad), speeds (m/s), forces (N) and counts of the scripted peeling."""

    approach: float = 0.05  # pre-grasp palm offset from the handle along -y
    grasp_height: float = 0.075  # the palm site above the holder's top at the grasp
    grasp_gap: float = 0.024  # the palm site to the handle's axis, along the palm normal
    grasp_along: float = 0.03  # the handle's axis ahead of the palm site, along the fingers
    lift: float = 0.12
    lat_start: float = 0.95  # stroke up from this latitude of the apple's core sphere ...
    lat_end: float = 1.08  # ... to this one (the band's upper part, above the left fingertips)
    stroke_ticks: int = 12  # one pass up (or down) the meridian
    passes: int = 2  # up, then back down: a Y-peeler's blade cuts both ways
    clear: float = 0.02  # the blade this far off the surface before and after a stroke
    touch: float = 0.004  # the blade starts in from this far off the surface ...
    touch_ticks: int = 40  # ... for at most this many ticks, until the force reaches force_touch
    force_touch: float = 0.5
    force_target: float = 2.0
    force_gain: float = 2e-4  # m of depth per N of force error per tick
    depth_rate: float = 4e-4  # the most the depth changes in a tick, m
    max_depth: float = 0.008
    arc: tuple[float, float] = (-1.6, -0.4)  # world azimuths of the apple the right hand strokes at
    max_turn: float = 2 * np.pi / 8
    clearance: float = 0.0  # the peeler keeps this far from the left hand (its frame from the apple) on a stroke
    align_gain: float = 0.2  # of the blade bar's misalignment the hand's turn takes out each tick of a stroke ...
    align_rate: float = 0.02  # ... at most this much, rad
    arc_margin: float = 0.25  # a turn brings a patch this far inside the arc
    tries: int = 4  # strokes (or waits for the left hand to clear it) a patch gets before the expert gives up on it
    wait_ticks: int = 15
    strokes_max: int = 30
    lost: float = 0.05  # the blade this far from where the grasp put it in the palm's frame: peeler lost
    move_speed: float = 0.25
    yaw_speed: float = 1.5  # rad/s of the hand's yaw between strokes


_PEELER_IN_PALM: Final = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
"""The peeler's frame in the palm's as the grasp means it: blade bar along the fingers, shank along the palm
normal, handle up (the palm's y is down)."""


def _zigzag(x: float) -> float:
    """0 → 1 → 0 → … as ``x`` goes 0, 1, 2, …: where a stroke of several passes is along its meridian."""
    return float(1.0 - abs(x % 2.0 - 1.0))


def _yaw_frame(yaw: float) -> np.ndarray:
    """The right palm's frame with the fingers horizontal along ``yaw``, the palm normal 90° left of them."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.column_stack([[c, s, 0.0], [0.0, 0.0, -1.0], [-s, c, 0.0]])


def _probe_pairs(m: mujoco.MjModel) -> list[tuple[int, int]]:
    """The geom pairs :meth:`PeelExpert._clear` keeps apart: every peeler geom with the left hand's, and the
    peeler's frame (all but the blade) with the apple's."""
    solid = [g for g in range(m.ngeom) if m.geom_contype[g] or m.geom_conaffinity[g]]
    peeler = [g for g in solid if m.geom_bodyid[g] == m.body(PEELER_BODY).id]
    left = [g for g in solid if m.body(m.geom_bodyid[g]).name.startswith("left_")]
    apple = [g for g in solid if m.geom_bodyid[g] == m.body(scene.APPLE).id]
    blade = m.geom(PEELER_BLADE).id
    return [(p, o) for p in peeler for o in left] + [(p, a) for p in peeler if p != blade for a in apple]


ROBOT_COPILOT: Final = "robot"
"""``copilot_target`` meaning the robot's own copilot, reached by the pedal (a virtual operator)."""


class PeelExpert(Expert):
    """Grasp the peeler, then stroke every unpeeled patch the right hand reaches and turn the apple for more.

    Args:
        sim: the peeling scene's simulator.
        cfg: settings (default :class:`PeelExpertConfig`).
        copilot_target: a copilot server's ``HOST:PORT``: turn the apple with :class:`CopilotRotate`; None:
            :class:`LocalRotate`; ``robot`` (:data:`ROBOT_COPILOT`): :class:`PedalRotate`, the robot's own copilot.
        skill, axis: the copilot skill and axis the left pedal hands over (the task's ``TaskInfo``).
        peeled: reads which patches are off (``[patches]`` bool; the task's ring, a privileged reading).
    """

    def __init__(
        self,
        sim: Simulator,
        skill: str,
        axis: str,
        cfg: PeelExpertConfig | None = None,
        copilot_target: str | None = None,
        peeled: Callable[[], np.ndarray] | None = None,
    ) -> None:
        self.sim, self.cfg = sim, cfg or PeelExpertConfig()
        self.skill, self.axis = skill, axis
        self.rotator: Rotator = (
            PedalRotate()
            if copilot_target == ROBOT_COPILOT
            else CopilotRotate(copilot_target, skill, axis)
            if copilot_target
            else LocalRotate(turn_range=scene.TURN_RANGE)
        )
        self.peeled = peeled or (lambda: np.zeros(8, dtype=bool))
        self.strokes = self.rotations = 0
        self._tries = np.zeros(len(self.peeled()), dtype=int)
        self.turned = 0.0
        """How far the rotations have turned the apple about the vertical from the start (measured), rad."""
        self.log: list[str] = []
        self._yaw = 0.0  # the right hand's yaw: fingers along (cos, sin), palm facing the apple
        self._in_fist: np.ndarray | None = None  # the peeler's frame in the palm's, measured at the first stroke
        self._trim = np.eye(3)  # the hand's turn that keeps the blade bar on its heading (trimmed in strokes)
        self._aligning = False
        self._q = sim.data.ctrl[emb.RIGHT_ARM].copy()
        self._hand = np.zeros(emb.HAND_DOF)
        self._left_arm: np.ndarray | None = None
        self._left_hand: np.ndarray | None = None
        self._pedal = False
        self._grip: np.ndarray | None = None  # the blade in the palm's frame after the lift (None: not held)
        self._scratch = mujoco.MjData(sim.model)
        m = sim.model
        self._arm_dofs = np.array([m.jnt_dofadr[m.joint(n).id] for n in emb.JOINT_NAMES[emb.RIGHT_ARM]])
        self._arm_kp = np.array([m.actuator_gainprm[m.actuator(n).id, 0] for n in emb.JOINT_NAMES[emb.RIGHT_ARM]])
        self._probe = mujoco.MjData(m)
        self._probe_pairs = _probe_pairs(m)
        adr = int(m.jnt_qposadr[m.joint(PEELER_BODY).id])
        self._peeler_qpos = slice(adr, adr + 7)
        self._blade_local = m.geom_pos[m.geom(PEELER_BLADE).id].copy()
        self._script = self._run()

    def act(self, state: SimState, step: int) -> ExpertCommand:
        try:
            return next(self._script)
        except StopIteration:
            return self._command(self.palm())

    # --- readings --------------------------------------------------------------------------

    def palm(self) -> np.ndarray:
        return self.sim.data.site_xpos[self.sim.model.site("right_palm_center").id].copy()

    def palm_rot(self) -> np.ndarray:
        return self.sim.data.site_xmat[self.sim.model.site("right_palm_center").id].reshape(3, 3).copy()

    def blade(self) -> np.ndarray:
        return self.sim.data.geom_xpos[self.sim.model.geom(PEELER_BLADE).id].copy()

    def blade_in_palm(self) -> np.ndarray:
        return self.palm_rot().T @ (self.blade() - self.palm())

    def apple(self) -> np.ndarray:
        """The apple's core-sphere centre, world."""
        return self.sim.data.geom_xpos[self.sim.model.geom(scene.APPLE).id].copy()

    def blade_force(self) -> float:
        m, d = self.sim.model, self.sim.data
        return sum(c.normal_force for c in blade_contacts(m, d, m.geom(PEELER_BLADE).id, m.body(scene.APPLE).id))

    def in_hand(self) -> bool:
        """Whether the peeler still sits in the grip the grasp gave it."""
        return self._grip is not None and bool(np.linalg.norm(self.blade_in_palm() - self._grip) < self.cfg.lost)

    def _peeler_rot(self) -> np.ndarray:
        return self.sim.data.xmat[self.sim.model.body(PEELER_BODY).id].reshape(3, 3).copy()

    def _peeler_z(self) -> float:
        return float(self.sim.data.xpos[self.sim.model.body(PEELER_BODY).id][2])

    def patch_azimuths(self) -> np.ndarray:
        """``[patches]`` world azimuths of the patches' centres, rad (the apple's frame read from the sim)."""
        n = len(self.peeled())
        a = (np.arange(n) + 0.5) * 2 * np.pi / n
        rot = self.sim.data.xmat[self.sim.model.body(scene.APPLE).id].reshape(3, 3)
        world = rot @ np.stack([np.cos(a), np.sin(a), np.zeros(n)])
        return np.arctan2(world[1], world[0])

    # --- commands ---------------------------------------------------------------------------

    def _hand_rot(self) -> np.ndarray:
        """The right hand's goal frame. Before the first stroke: fingers horizontal along the yaw, palm normal 90°
        left of them. From then on: whatever frame puts the peeler, as it sat in the fist at the first stroke's
        start, upright with the blade bar along the yaw and the shank 90° left of it (toward the apple's axis),
        turned by the trim."""
        if self._in_fist is None:
            return _yaw_frame(self._yaw)
        return self._trim @ _yaw_frame(self._yaw) @ _PEELER_IN_PALM @ self._in_fist.T

    def _align(self) -> None:
        """Turn the trim a step so the blade bar's measured axis comes onto the goal's (horizontal, along the yaw)."""
        bar = self.sim.data.geom_xmat[self.sim.model.geom(PEELER_BLADE).id].reshape(3, 3)[:, 2]
        goal = _yaw_frame(self._yaw)[:, 0]
        bar = bar if bar @ goal >= 0 else -bar
        turn = self.cfg.align_gain * np.cross(bar, goal)
        angle = float(np.linalg.norm(turn))
        if angle > 1e-9:
            quat = np.zeros(4)
            mujoco.mju_axisAngle2Quat(quat, turn / angle, min(angle, self.cfg.align_rate))
            step = np.zeros(9)
            mujoco.mju_quat2Mat(step, quat)
            self._trim = step.reshape(3, 3) @ self._trim

    def _command(self, goal: np.ndarray) -> ExpertCommand:
        if self._aligning:
            self._align()
        rot = self._hand_rot()
        palm_goal = ik.PalmGoal(goal, tuple(rot[:, 0]), tuple(rot[:, 2]))
        self._q = solve_arm(self.sim, "right", self._q, palm_goal, scratch=self._scratch)
        q = self.sim.data.ctrl[: emb.STATE_DIM].copy()
        q[emb.RIGHT_ARM], q[emb.RIGHT_HAND] = self._q + self._sag(), self._hand
        if self._left_arm is not None:
            q[emb.LEFT_ARM] = self._left_arm
        if self._left_hand is not None:
            q[emb.LEFT_HAND] = self._left_hand
        pedals = Pedals(self._pedal, False, self.skill, self.axis)
        return ExpertCommand(TeleopTargets(arm=q[emb.ARM], hand=q[emb.HAND], body=q[emb.BODY]), pedals)

    def _sag(self) -> np.ndarray:
        """``[7]`` right-arm joint offsets that cancel the arm's sag under gravity: the bias torque over each
        joint's position gain (what a gravity-compensating controller feeds forward)."""
        return self.sim.data.qfrc_bias[self._arm_dofs] / self._arm_kp

    def _move(self, goal: Callable[[], np.ndarray] | np.ndarray, speed: float | None = None, settle: int = 10,
              yaw: float | None = None) -> Iterator[ExpertCommand]:  # fmt: skip
        """A smooth palm path from where it is now to ``goal`` (re-read each tick if a callable), the hand's yaw
        turning along to ``yaw`` (None: kept), then ``settle`` ticks there."""
        at = goal if callable(goal) else (lambda: goal)
        start, yaw0 = self.palm(), self._yaw
        turn = 0.0 if yaw is None else float((yaw - yaw0 + np.pi) % (2 * np.pi) - np.pi)
        n = max(1, int(np.linalg.norm(at() - start) / ((speed or self.cfg.move_speed) * DT)),
                int(abs(turn) / (self.cfg.yaw_speed * DT)))  # fmt: skip
        for k in range(1, n + 1 + settle):
            a = min(k / n, 1.0)
            s = 3 * a * a - 2 * a**3
            self._yaw = yaw0 + s * turn
            yield self._command(start + s * (at() - start))

    def _shape(self, goal: np.ndarray, hand: np.ndarray, ticks: int = 30) -> Iterator[ExpertCommand]:
        start = self._hand.copy()
        for k in range(1, ticks + 1):
            self._hand = start + k / ticks * (hand - start)
            yield self._command(goal)

    # --- the script -------------------------------------------------------------------------

    def _run(self) -> Iterator[ExpertCommand]:
        yield from self._grasp()
        while self.strokes < self.cfg.strokes_max and not self.peeled().all() and self.in_hand():
            reach = self._reachable()
            if reach.size:
                self._tries[reach[0]] += 1
                yield from self._stroke(int(reach[0]))
            elif (turn := self._next_turn()) is not None:
                yield from self._away()
                yield from self._turn(*turn)
            elif (blocked := np.flatnonzero(self._open() & self._in_arc())).size:
                self._tries[blocked] += 1  # in the arc but the left hand is in the way: wait for it to settle
                yield from self._move(self.palm(), settle=self.cfg.wait_ticks)
            else:
                break
        yield from self._away()
        self.rotator.close()

    def _open(self) -> np.ndarray:
        """``[patches]`` bool: the patches still worth a stroke (not off, fewer than ``tries`` strokes so far)."""
        return ~self.peeled() & (self._tries < self.cfg.tries)

    def _in_arc(self, margin: float = 0.0) -> np.ndarray:
        """``[patches]`` bool: the patches whose middle lies ``margin`` or more inside the stroke arc now."""
        lo, hi = self.cfg.arc
        az = self.patch_azimuths()
        return (az >= lo + margin) & (az <= hi - margin)

    def _clear(self, patch: int) -> bool:
        """Whether the peeler, held as it sits in the fist now, clears the left hand (and its frame the apple) by
        ``clearance`` at the start and end of a stroke on ``patch`` (a kinematic check on a scratch copy)."""
        m, d = self.sim.model, self._probe
        d.qpos[:] = self.sim.data.qpos
        quat = np.zeros(4)
        for lat in (self.cfg.lat_start, self.cfg.lat_end):
            peeler_rot = _yaw_frame(self._stroke_yaw(patch, lat)) @ _PEELER_IN_PALM
            mujoco.mju_mat2Quat(quat, peeler_rot.flatten())
            d.qpos[self._peeler_qpos] = [*self._surface(patch, lat, 0.0) - peeler_rot @ self._blade_local, *quat]
            mujoco.mj_kinematics(m, d)
            for g1, g2 in self._probe_pairs:
                if mujoco.mj_geomDistance(m, d, g1, g2, self.cfg.clearance, None) < self.cfg.clearance:
                    return False
        return True

    def _reachable(self) -> np.ndarray:
        """Indices of the open patches inside the stroke arc that a stroke can reach without the peeler touching
        the left hand (:meth:`_clear`), the arc's middle first."""
        lo, hi = self.cfg.arc
        az = self.patch_azimuths()
        idx = [k for k in np.flatnonzero(self._open() & self._in_arc()) if self._clear(int(k))]
        return np.array(sorted(idx, key=lambda k: abs(az[k] - 0.5 * (lo + hi))), dtype=int)

    def _next_turn(self) -> tuple[float, int] | None:
        """The smallest turn (rad, clipped to ``max_turn``) that brings an open patch to ``arc_margin`` inside the
        arc within the rotator's range, and that patch; None if none can. A patch in the arc already (the left
        hand in its way, or it would have been stroked) only counts with a turn that takes it round again."""
        lo, hi = self.cfg.arc
        t_lo, t_hi = self.rotator.step_range(self.turned)
        best: tuple[float, int] | None = None
        az, in_arc = self.patch_azimuths(), self._in_arc()
        for k in np.flatnonzero(self._open()):
            for wrap in (-2 * np.pi, 0.0, 2 * np.pi):
                a = max(lo + self.cfg.arc_margin - az[k] + wrap, t_lo)
                b = min(hi - self.cfg.arc_margin - az[k] + wrap, t_hi)
                if a > b or (in_arc[k] and a <= 0.0 <= b):
                    continue
                if best is None or abs(np.clip(0.0, a, b)) < abs(best[0]):
                    best = float(np.clip(0.0, a, b)), int(k)
        return None if best is None else (float(np.clip(best[0], -self.cfg.max_turn, self.cfg.max_turn)), best[1])

    def _grasp(self) -> Iterator[ExpertCommand]:
        """Open hand beside the handle, in until the palm meets it, close the power grasp, lift out."""
        self.log.append("grasp")
        x, y = scene.HOLDER_XY
        cfg = self.cfg
        at = np.array([x - cfg.grasp_along, y - cfg.grasp_gap, scene.HOLDER_TOP + cfg.grasp_height])
        yield from self._move(at - [0, self.cfg.approach, 0])
        yield from self._move(at, speed=0.08)
        yield from self._shape(at, sim_hand.targets(sim_hand.peel_power_grasp(1.0)), ticks=40)
        z0 = self._peeler_z()
        yield from self._move(at + [0, 0, self.cfg.lift], speed=0.15)
        self._grip = self.blade_in_palm()
        if self._peeler_z() - z0 < 0.5 * self.cfg.lift:
            self.log.append("grasp failed")
            self._grip = None

    def _surface(self, patch: int, lat: float, depth: float) -> np.ndarray:
        """Where the blade bar's axis is on the apple, ``depth`` in, on ``patch``'s middle meridian at latitude
        ``lat`` of the core sphere, both in the apple's own frame (so a tilted apple is stroked across its band)."""
        r = 0.035 + PEELER.blade_radius - depth  # the apple's core sphere (sim.objects)
        a = (patch + 0.5) * 2 * np.pi / len(self._tries)
        rot = self.sim.data.xmat[self.sim.model.body(scene.APPLE).id].reshape(3, 3)
        return self.apple() + r * rot @ np.array([np.cos(lat) * np.cos(a), np.cos(lat) * np.sin(a), np.sin(lat)])

    def _stroke_yaw(self, patch: int, lat: float) -> float:
        """The hand's yaw for the blade at :meth:`_surface` (``patch``, ``lat``): the fingers, and so the blade bar,
        along the surface's horizontal tangent there, the shank toward the apple's vertical axis."""
        p = self._surface(patch, lat, 0.0) - self.apple()
        return float(np.arctan2(p[1], p[0]) + np.pi / 2)

    def _blade_goal(self, patch: int, lat: float, depth: float) -> np.ndarray:
        """The palm position that puts the blade bar's axis at :meth:`_surface` (the blade's offset in the palm's
        frame read now, turned into the hand's goal frame)."""
        return self._surface(patch, lat, depth) - self._hand_rot() @ self.blade_in_palm()

    def _stroke(self, patch: int) -> Iterator[ExpertCommand]:
        """Blade out from the start, in until it touches, up the meridian and back down under force regulation,
        then off the surface by the band's top.

        All along, the hand's frame holds the peeler upright with the shank toward the apple's axis (the yaw
        follows the meridian's tangent, the trim the blade bar's measured axis), so the blade's normal force
        has no lever about the handle.
        """
        cfg = self.cfg
        self.log.append(f"stroke {patch} at {self.patch_azimuths()[patch]:+.2f}")
        if self._in_fist is None:
            self._in_fist = self.palm_rot().T @ self._peeler_rot()
        self._aligning = True
        yaw = self._stroke_yaw(patch, cfg.lat_start)
        yield from self._move(lambda: self._blade_goal(patch, cfg.lat_start, -cfg.clear), yaw=yaw)
        depth = -cfg.touch
        for _ in range(cfg.touch_ticks):
            if self.blade_force() >= cfg.force_touch:
                break
            depth = self._stroke_tick(depth)
            yield self._command(self._blade_goal(patch, cfg.lat_start, depth))
        for k in range(cfg.passes * cfg.stroke_ticks):
            lat = cfg.lat_start + (cfg.lat_end - cfg.lat_start) * _zigzag(k / (cfg.stroke_ticks - 1))
            self._yaw = self._stroke_yaw(patch, lat)
            depth = self._stroke_tick(depth)
            yield self._command(self._blade_goal(patch, lat, depth))
            if not self.in_hand():
                break
        self.strokes += 1
        yield from self._move(lambda: self._blade_goal(patch, cfg.lat_end, -cfg.clear), speed=0.1, settle=5)
        self._aligning = False

    def _stroke_tick(self, depth: float) -> float:
        """The blade's depth one step toward the target normal force (at most ``depth_rate`` a tick)."""
        cfg = self.cfg
        step = np.clip(cfg.force_gain * (cfg.force_target - self.blade_force()), -cfg.depth_rate, cfg.depth_rate)
        return float(np.clip(depth + step, -cfg.touch, cfg.max_depth))

    def _away(self) -> Iterator[ExpertCommand]:
        """The blade back 6 cm from the apple along the hand's palm normal."""
        goal = self.palm() - 0.06 * self._hand_rot()[:, 2]
        yield from self._move(goal, speed=0.15, settle=0)

    def _turn(self, step: float, patch: int) -> Iterator[ExpertCommand]:
        """The left pedal down while the rotator turns the apple by ``step``, or until ``patch`` is inside the arc
        (a copilot's turn has no set size); ``turned`` adds the apple's measured turn about the vertical."""
        self.log.append(f"turn {step:+.2f} for {patch}")
        self._pedal = True
        hold, heading = self.palm(), self._apple_heading()
        for t in self.rotator.phase(self.sim, step):
            self._left_arm = t.arm if t.arm is not None else self._left_arm
            self._left_hand = t.hand if t.hand is not None else self._left_hand
            yield self._command(hold)
            if self._in_arc(self.cfg.arc_margin)[patch]:
                break
        self._pedal = False
        self.turned += (self._apple_heading() - heading + np.pi) % (2 * np.pi) - np.pi
        self.rotations += 1

    def _apple_heading(self) -> float:
        """The world azimuth of the apple's own x axis, rad."""
        x = self.sim.data.xmat[self.sim.model.body(scene.APPLE).id].reshape(3, 3)[:, 0]
        return float(np.arctan2(x[1], x[0]))


__all__ = ["PEELER_BODY", "PeelExpert", "PeelExpertConfig"]

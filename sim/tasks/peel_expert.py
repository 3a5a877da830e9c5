"""The scripted apple-peeling operator: grasp the peeler, then stroke and turn the apple until the ring is off.

The expert reads the sim and sends joint targets only (and the left pedal). The right palm follows Cartesian
waypoints by IK on the right arm (torso held, so the apple in the left hand stays put). It wraps the right
hand around the peeler's handle in its holder (a power grasp, :func:`sim.hand.peel_power_grasp`) and lifts it
out; if the peeler did not rise with the hand, or later leaves the grip, the expert stops. A stroke yaws the
hand so the peeler's shank points at the apple, brings the blade bar onto the surface at an unpeeled patch
inside the stroke arc and slides it up a meridian across the band's upper part; the blade's depth is
regulated each tick toward a target normal force (read from the blade's contacts, what a wrist force sensor
would give). When no unpeeled patch is inside the arc, the blade withdraws and the left hand turns the apple
toward the nearest one (a :class:`Rotator`, pedal pressed), within the left arm's range.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import dataclass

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
from sim.tasks.peel_rotate import CopilotRotate, LocalRotate, Rotator, solve_arm

DT = 1.0 / emb.CONTROL_HZ


@dataclass(frozen=True)
class PeelExpertConfig:
    """Geometry (m, rad), speeds (m/s), forces (N) and counts of the scripted peeling."""

    approach: float = 0.05  # pre-grasp palm offset from the handle along -y
    grasp_height: float = 0.075  # the palm site above the holder's top at the grasp
    grasp_gap: float = 0.024  # the palm site to the handle's axis, along the palm normal
    grasp_along: float = 0.03  # the handle's axis ahead of the palm site, along the fingers
    lift: float = 0.12
    lat_start: float = 0.6  # stroke up from this latitude of the apple's core sphere ...
    lat_end: float = 1.05  # ... to this one (the band's upper part, above the left fingertips)
    stroke_ticks: int = 40
    press: float = 0.002  # initial blade depth below the surface
    force_target: float = 2.0
    force_gain: float = 2e-4  # m of depth per N of force error per tick
    max_depth: float = 0.008
    arc: tuple[float, float] = (-2.2, -0.9)  # world azimuths of the apple the right hand strokes at
    turn_range: tuple[float, float] = (-0.9, 1.4)  # how far the left palm turns the apple from the start
    max_turn: float = 2 * np.pi / 8
    strokes_max: int = 24
    lost: float = 0.05  # the blade this far from where the grasp put it in the palm's frame: peeler lost
    move_speed: float = 0.25


class PeelExpert(Expert):
    """Grasp the peeler, then stroke every unpeeled patch the right hand reaches and turn the apple for more.

    Args:
        sim: the peeling scene's simulator.
        cfg: settings (default :class:`PeelExpertConfig`).
        copilot_target: a copilot server's ``HOST:PORT``: turn the apple with :class:`CopilotRotate`; None:
            :class:`LocalRotate`.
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
        self.rotator: Rotator = CopilotRotate(copilot_target, skill, axis) if copilot_target else LocalRotate()
        self.peeled = peeled or (lambda: np.zeros(8, dtype=bool))
        self.strokes = self.rotations = 0
        self.turned = 0.0
        """How far the left palm has turned the apple from the start (commanded), rad."""
        self.log: list[str] = []
        self._yaw = 0.0  # the right hand's yaw: fingers along (cos, sin), palm facing the apple
        self._q = sim.data.ctrl[emb.RIGHT_ARM].copy()
        self._hand = np.zeros(emb.HAND_DOF)
        self._left_arm: np.ndarray | None = None
        self._left_hand: np.ndarray | None = None
        self._pedal = False
        self._grip: np.ndarray | None = None  # the blade in the palm's frame after the lift (None: not held)
        self._scratch = mujoco.MjData(sim.model)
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
        """The right hand's goal frame: fingers along the yaw, palm normal 90° left of them (toward the apple)."""
        c, s = np.cos(self._yaw), np.sin(self._yaw)
        return np.column_stack([[c, s, 0.0], [0.0, 0.0, -1.0], [-s, c, 0.0]])

    def _command(self, goal: np.ndarray) -> ExpertCommand:
        rot = self._hand_rot()
        palm_goal = ik.PalmGoal(goal, tuple(rot[:, 0]), tuple(rot[:, 2]))
        self._q = solve_arm(self.sim, "right", self._q, palm_goal, scratch=self._scratch)
        q = self.sim.data.ctrl[: emb.STATE_DIM].copy()
        q[emb.RIGHT_ARM], q[emb.RIGHT_HAND] = self._q, self._hand
        if self._left_arm is not None:
            q[emb.LEFT_ARM] = self._left_arm
        if self._left_hand is not None:
            q[emb.LEFT_HAND] = self._left_hand
        pedals = Pedals(self._pedal, False, self.skill, self.axis)
        return ExpertCommand(TeleopTargets(arm=q[emb.ARM], hand=q[emb.HAND], body=q[emb.BODY]), pedals)

    def _move(self, goal: Callable[[], np.ndarray] | np.ndarray, speed: float | None = None,
              settle: int = 10) -> Iterator[ExpertCommand]:  # fmt: skip
        """A smooth palm path from where it is now to ``goal`` (re-read each tick if a callable), then ``settle``
        ticks there."""
        at = goal if callable(goal) else (lambda: goal)
        start = self.palm()
        n = max(1, int(np.linalg.norm(at() - start) / ((speed or self.cfg.move_speed) * DT)))
        for k in range(1, n + 1 + settle):
            a = min(k / n, 1.0)
            yield self._command(start + (3 * a * a - 2 * a**3) * (at() - start))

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
                yield from self._stroke(float(reach[0]))
            elif (step := self._next_turn()) is not None:
                yield from self._away()
                yield from self._turn(step)
            else:
                break
        yield from self._away()
        self.rotator.close()

    def _reachable(self) -> np.ndarray:
        """World azimuths of the unpeeled patches inside the stroke arc, the arc's middle first."""
        lo, hi = self.cfg.arc
        az = self.patch_azimuths()[~self.peeled()]
        az = az[(az >= lo) & (az <= hi)]
        return az[np.argsort(np.abs(az - 0.5 * (lo + hi)))]

    def _next_turn(self) -> float | None:
        """The turn (rad, at most ``max_turn``) that brings the nearest unpeeled patch into the arc's middle, within
        the left arm's range; None if none can."""
        lo, hi = self.cfg.arc
        need = (0.5 * (lo + hi) - self.patch_azimuths()[~self.peeled()] + np.pi) % (2 * np.pi) - np.pi
        need = np.concatenate([need, need - 2 * np.pi, need + 2 * np.pi])
        ok = need[(self.turned + need >= self.cfg.turn_range[0]) & (self.turned + need <= self.cfg.turn_range[1])]
        if not ok.size:
            return None
        step = float(ok[np.argmin(np.abs(ok))])
        return float(np.clip(step, -self.cfg.max_turn, self.cfg.max_turn))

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

    def _blade_goal(self, azimuth: float, lat: float, depth: float) -> np.ndarray:
        """The palm position that puts the blade bar's axis on the apple at world ``azimuth``, ``lat``, ``depth`` in
        (the blade's offset in the palm's frame read now, turned into the hand's goal frame)."""
        r = 0.035 + PEELER.blade_radius - depth  # the apple's core sphere (sim.objects)
        point = self.apple() + r * np.array([np.cos(lat) * np.cos(azimuth), np.cos(lat) * np.sin(azimuth), np.sin(lat)])
        return point - self._hand_rot() @ self.blade_in_palm()

    def _stroke(self, azimuth: float) -> Iterator[ExpertCommand]:
        """Blade out from the start, onto the surface, up the meridian under force regulation, then away."""
        cfg = self.cfg
        self.log.append(f"stroke {azimuth:+.2f}")
        self._yaw = azimuth + np.pi / 2
        yield from self._move(lambda: self._blade_goal(azimuth, cfg.lat_start, -0.03))
        yield from self._move(lambda: self._blade_goal(azimuth, cfg.lat_start, cfg.press), speed=0.05, settle=5)
        depth = cfg.press
        for k in range(cfg.stroke_ticks):
            lat = cfg.lat_start + (cfg.lat_end - cfg.lat_start) * k / (cfg.stroke_ticks - 1)
            depth = float(np.clip(depth + cfg.force_gain * (cfg.force_target - self.blade_force()), 0.0, cfg.max_depth))
            yield self._command(self._blade_goal(azimuth, lat, depth))
            if not self.in_hand():
                break
        self.strokes += 1
        yield from self._move(lambda: self._blade_goal(azimuth, cfg.lat_end, -0.03), speed=0.1, settle=5)

    def _away(self) -> Iterator[ExpertCommand]:
        """The blade back 6 cm from the apple along the hand's palm normal."""
        goal = self.palm() - 0.06 * self._hand_rot()[:, 2]
        yield from self._move(goal, speed=0.15, settle=0)

    def _turn(self, step: float) -> Iterator[ExpertCommand]:
        """The left pedal down while the rotator turns the apple by ``step``."""
        self.log.append(f"turn {step:+.2f}")
        self._pedal = True
        hold = self.palm()
        for t in self.rotator.phase(self.sim, step):
            self._left_arm = t.arm if t.arm is not None else self._left_arm
            self._left_hand = t.hand if t.hand is not None else self._left_hand
            yield self._command(hold)
        self._pedal = False
        self.turned += step
        self.rotations += 1


__all__ = ["PEELER_BODY", "PeelExpert", "PeelExpertConfig"]

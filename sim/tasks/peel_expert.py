"""The scripted apple-peeling operator: grasp the peeler, then stroke and turn the apple until the ring is off.

The expert reads the sim and sends joint targets only (and the left pedal). The right palm follows Cartesian
waypoints by IK on the right arm (torso held, so the apple in the left hand stays put). It wraps the right
hand around the peeler's handle in its holder (a power grasp, :func:`sim.hand.peel_power_grasp`) and lifts it
out. A stroke brings the blade bar onto the apple's upper surface on the side facing the right hand and
sweeps it down a meridian across the band; the blade's depth into the surface is regulated each tick toward
a target normal force (read from the blade's contacts, what a wrist force sensor would give). After each
stroke the blade withdraws and the left hand turns the apple by one step (a :class:`Rotator`), pedal pressed.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np

from services.common import embodiment as emb
from services.common.skills import TRAINED_SKILL
from services.common.teleop import Pedals, TeleopTargets
from sim import hand as sim_hand
from sim.objects import PEELER, PEELER_BLADE, PEELER_BODY
from sim.scenes import peeling as scene
from sim.simulator import SimState, Simulator
from sim.tasks import ik
from sim.tasks.base import Expert, ExpertCommand
from sim.tasks.peel_model import blade_contacts
from sim.tasks.peel_rotate import ROTATE_AXIS, CopilotRotate, LocalRotate, Rotator, solve_arm

DT = 1.0 / emb.CONTROL_HZ


@dataclass(frozen=True)
class PeelExpertConfig:
    """Geometry (m, rad), speeds (m/s), forces (N) and counts of the scripted peeling."""

    approach: float = 0.05  # pre-grasp palm offset from the handle along -y
    lift: float = 0.12
    lat_start: float = 1.25  # stroke from this latitude of the apple's core sphere ...
    lat_end: float = 0.15  # ... down to this one
    stroke_ticks: int = 60
    press: float = 0.002  # initial blade depth below the surface
    force_target: float = 3.0
    force_gain: float = 2e-4  # m of depth per N of force error per tick
    max_depth: float = 0.008
    step: float = 2 * np.pi / 8  # one patch per turn
    cycles: int = 10
    move_speed: float = 0.25


class PeelExpert(Expert):
    """Grasp the peeler, then ``cycles`` rounds of stroke, withdraw and turn.

    Args:
        sim: the peeling scene's simulator.
        cfg: settings (default :class:`PeelExpertConfig`).
        copilot_target: a copilot server's ``HOST:PORT``: turn the apple with :class:`CopilotRotate`; None:
            :class:`LocalRotate`.
    """

    def __init__(self, sim: Simulator, cfg: PeelExpertConfig | None = None, copilot_target: str | None = None) -> None:
        self.sim, self.cfg = sim, cfg or PeelExpertConfig()
        self.rotator: Rotator = CopilotRotate(copilot_target) if copilot_target else LocalRotate()
        self.strokes = self.rotations = 0
        self.log: list[str] = []
        self._rot = np.column_stack([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])  # fingers +x, palm +y
        self._q = sim.data.ctrl[emb.RIGHT_ARM].copy()
        self._hand = np.zeros(emb.HAND_DOF)
        self._left_arm: np.ndarray | None = None
        self._left_hand: np.ndarray | None = None
        self._pedal = False
        self._script = self._run()

    def act(self, state: SimState, step: int) -> ExpertCommand:
        try:
            return next(self._script)
        except StopIteration:
            return self._command(self.palm())

    # --- readings --------------------------------------------------------------------------

    def palm(self) -> np.ndarray:
        return self.sim.data.site_xpos[self.sim.model.site("right_palm_center").id].copy()

    def blade(self) -> np.ndarray:
        return self.sim.data.geom_xpos[self.sim.model.geom(PEELER_BLADE).id].copy()

    def apple(self) -> np.ndarray:
        """The apple's core-sphere centre, world."""
        return self.sim.data.geom_xpos[self.sim.model.geom(scene.APPLE).id].copy()

    def blade_force(self) -> float:
        m, d = self.sim.model, self.sim.data
        return sum(c.normal_force for c in blade_contacts(m, d, m.geom(PEELER_BLADE).id, m.body(scene.APPLE).id))

    # --- commands ---------------------------------------------------------------------------

    def _command(self, goal: np.ndarray) -> ExpertCommand:
        self._q = solve_arm(
            self.sim, "right", self._q, ik.PalmGoal(goal, tuple(self._rot[:, 0]), tuple(self._rot[:, 2]))
        )
        q = self.sim.data.ctrl[: emb.STATE_DIM].copy()
        q[emb.RIGHT_ARM], q[emb.RIGHT_HAND] = self._q, self._hand
        if self._left_arm is not None:
            q[emb.LEFT_ARM] = self._left_arm
        if self._left_hand is not None:
            q[emb.LEFT_HAND] = self._left_hand
        pedals = Pedals(self._pedal, False, TRAINED_SKILL, ROTATE_AXIS)
        return ExpertCommand(TeleopTargets(arm=q[emb.ARM], hand=q[emb.HAND], body=q[emb.BODY]), pedals)

    def _move(self, goal: np.ndarray, speed: float | None = None, settle: int = 10) -> Iterator[ExpertCommand]:
        """A straight palm path from where it is commanded now to ``goal``, then ``settle`` ticks there."""
        start = self.palm()
        n = max(1, int(np.linalg.norm(goal - start) / ((speed or self.cfg.move_speed) * DT)))
        for k in range(1, n + 1 + settle):
            a = min(k / n, 1.0)
            yield self._command(start + (3 * a * a - 2 * a**3) * (goal - start))

    def _shape(self, goal: np.ndarray, hand: np.ndarray, ticks: int = 30) -> Iterator[ExpertCommand]:
        start = self._hand.copy()
        for k in range(1, ticks + 1):
            self._hand = start + k / ticks * (hand - start)
            yield self._command(goal)

    # --- the script -------------------------------------------------------------------------

    def _run(self) -> Iterator[ExpertCommand]:
        yield from self._grasp()
        for _ in range(self.cfg.cycles):
            yield from self._stroke()
            yield from self._turn()
        self.rotator.close()

    def _grasp(self) -> Iterator[ExpertCommand]:
        """Open hand beside the handle, in until the palm meets it, close the power grasp, lift out."""
        self.log.append("grasp")
        x, y = scene.HOLDER_XY
        at = np.array([x - 0.01, y - PEELER.handle_radius - 0.011, scene.HOLDER_TOP + 0.055])
        yield from self._move(at - [0, self.cfg.approach, 0])
        yield from self._move(at, speed=0.08)
        yield from self._shape(at, _hand(sim_hand.peel_power_grasp(1.0)), ticks=40)
        yield from self._move(at + [0, 0, self.cfg.lift], speed=0.15)

    def _blade_goal(self, lat: float, depth: float) -> np.ndarray:
        """The palm position that puts the blade bar's axis on the apple's −y meridian at ``lat``, ``depth`` in."""
        r = 0.035 + PEELER.blade_radius - depth  # the apple's core sphere (sim.objects)
        point = self.apple() + r * np.array([0.0, -np.cos(lat), np.sin(lat)])
        return self.palm() + point - self.blade()

    def _stroke(self) -> Iterator[ExpertCommand]:
        """Blade above the start, onto the surface, down the meridian under force regulation, then away."""
        cfg = self.cfg
        self.log.append("stroke")
        yield from self._move(self._blade_goal(cfg.lat_start, -0.02))
        yield from self._move(self._blade_goal(cfg.lat_start, cfg.press), speed=0.05, settle=5)
        depth = cfg.press
        for k in range(cfg.stroke_ticks):
            lat = cfg.lat_start + (cfg.lat_end - cfg.lat_start) * k / (cfg.stroke_ticks - 1)
            depth = float(np.clip(depth + cfg.force_gain * (cfg.force_target - self.blade_force()), 0.0, cfg.max_depth))
            yield self._command(self._blade_goal(lat, depth))
        self.strokes += 1
        yield from self._move(self._blade_goal(cfg.lat_end, -0.03), speed=0.1, settle=5)

    def _turn(self) -> Iterator[ExpertCommand]:
        """The left pedal down while the rotator turns the apple by one step."""
        self.log.append("turn")
        self._pedal = True
        hold = self.palm()
        for t in self.rotator.phase(self.sim, self.cfg.step):
            self._left_arm = t.arm if t.arm is not None else self._left_arm
            self._left_hand = t.hand if t.hand is not None else self._left_hand
            yield self._command(hold)
        self._pedal = False
        self.rotations += 1


def _hand(shape: dict[str, float]) -> np.ndarray:
    return np.array([shape[s] for s in emb.HAND_JOINT_SUFFIXES])


__all__ = ["PEELER_BODY", "PeelExpert", "PeelExpertConfig"]

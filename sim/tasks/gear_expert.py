"""The scripted gear-assembling operator: pick each gear, carry it over its shaft, insert it under a force guard.

The expert reads the sim (gear poses, the palm site, joint torques and fingertip wrenches) and sends joint
targets only. The palm follows Cartesian waypoints by IK on the palm site each tick, with an integral term
that takes out the arm's sag under gravity; the hand opens flat and closes along the cupping synergy.

The insertion descends slowly while it estimates the vertical contact force on the palm from the right arm's
joint torques, ``f = -(J^T)^+ (tau - tau_0)`` with ``tau_0`` read just before the descent, and the change in
the fingertips' pad forces. Resistance before the gear reaches the seat is a jam: the expert lifts the gear
back to where the descent started and tries again from the next point of a spiral (a sunflower pattern)
around where it believes the shaft is.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import mujoco
import numpy as np

from services.common import embodiment as emb
from services.common.teleop import TeleopTargets
from sim import hand as sim_hand
from sim.objects import get_gear
from sim.scenes import gears as scene
from sim.simulator import SimState, Simulator
from sim.tasks import ik
from sim.tasks.base import Expert, ExpertCommand

DT = 1.0 / emb.CONTROL_HZ
GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))


@dataclass(frozen=True)
class GearExpertConfig:
    """Geometry (m), speeds (m/s), forces (N) and timing (s) of the scripted assembly.

    ``insert_offset`` shifts the expert's belief of every shaft's axis (an operator's misjudgement): the
    force guard and the spiral search are what recover from it.
    """

    order: tuple[str, ...] = scene.GEAR_NAMES
    grasp_ahead: float = 0.045  # the gear's back edge this far ahead of the palm site (its front under the fingers)
    grasp_gap: float = 0.0  # palm face above the gear's top at the grasp
    hover: float = 0.08  # palm above its grasp height before descending
    carry: float = 0.05  # gear bottom above the shaft top while carrying
    align: float = 0.006  # gear bottom above the shaft top where the insertion starts
    close_scale: float = 2.8  # times the hand's cupping posture
    move_speed: float = 0.25
    descend_speed: float = 0.015
    jam_force: float = 3.0
    jam_tactile: float = 2.0
    spiral_step: float = 0.0008  # sunflower radius step: point k sits at step * sqrt(k)
    search_tries: int = 30
    insert_offset: tuple[float, float] = (0.0, 0.0)
    sag_gain: float = 0.15  # integral gain per tick on the palm position error


class GearExpert(Expert):
    """Assembles the gears of ``sim``'s current episode in ``cfg.order``.

    Attributes:
        log: one ``(gear, event)`` entry per phase reached, with ``jam`` per detected jam and ``seated`` or
            ``gave_up`` at the end of each insertion.
        trace: ``(gear bottom above the plate m, palm force N, pad load change N)`` per insertion tick.
    """

    def __init__(self, sim: Simulator, cfg: GearExpertConfig | None = None) -> None:
        self.sim, self.cfg = sim, cfg or GearExpertConfig()
        self.log: list[tuple[str, str]] = []
        self.trace: list[tuple[float, float, float]] = []
        self._idx = ik.chain_index("right")
        self._arm_dofs = ik.chain_dofs(sim.model, emb.JOINT_NAMES[emb.RIGHT_ARM])[1]
        self._site = sim.model.site(ik.palm_site("right")).id
        self._q = sim.data.ctrl[self._idx].copy()
        self._hand = _synergy(0.0)
        self._bias = np.zeros(3)
        self._state: SimState | None = None
        self._script = self._run()
        self._last: ExpertCommand | None = None

    def act(self, state: SimState, step: int) -> ExpertCommand:
        self._state = state
        self._last = next(self._script, self._last)
        assert self._last is not None
        return self._last

    # --- reading the sim ---------------------------------------------------------------------

    def palm(self) -> np.ndarray:
        return self.sim.data.site_xpos[self._site].copy()

    def gear(self, g: str) -> np.ndarray:
        return self.sim.data.xpos[self.sim.model.body(g).id].copy()

    def palm_force(self, tau0: np.ndarray) -> float:
        """Upward force on the palm, N, from the right arm's torques relative to ``tau0``."""
        assert self._state is not None
        jac = np.zeros((3, self.sim.model.nv))
        mujoco.mj_jacSite(self.sim.model, self.sim.data, jac, None, self._site)
        dtau = self._state.force[emb.ARM_DOF :] - tau0
        f, *_ = np.linalg.lstsq(jac[:, self._arm_dofs].T, -dtau, rcond=None)
        return float(f[2])

    def pad_load(self) -> float:
        """Sum of the right fingertips' pad forces (``fz``), N."""
        assert self._state is not None
        return float(self._state.tactile[30:].reshape(5, 6)[:, 2].sum())

    # --- commanding ----------------------------------------------------------------------------

    def _command(self, goal: np.ndarray, integrate: np.ndarray | bool = True) -> ExpertCommand:
        """Targets that bring the palm site to ``goal``; ``integrate`` masks the axes whose sag is integrated."""
        self._bias += self.cfg.sag_gain * np.asarray(integrate, dtype=float) * (goal - self.palm())
        self._q = ik.solve_palm(self.sim, "right", self._q, ik.PalmGoal(goal + self._bias), ik.IKConfig(iters=12))
        q = self.sim.data.ctrl[: emb.STATE_DIM].copy()
        q[self._idx] = self._q
        q[emb.RIGHT_HAND] = self._hand
        return ExpertCommand(TeleopTargets(arm=q[emb.ARM], hand=q[emb.HAND], body=q[emb.BODY]))

    def _move(self, goal: np.ndarray, speed: float | None = None, settle: int = 10) -> Iterator[ExpertCommand]:
        """A straight palm path from where it is now to ``goal``, then ``settle`` ticks there."""
        start = self.palm()
        n = max(1, int(np.linalg.norm(goal - start) / ((speed or self.cfg.move_speed) * DT)))
        for k in range(1, n + 1 + settle):
            a = min(k / n, 1.0)
            yield self._command(start + (3 * a * a - 2 * a**3) * (goal - start))

    def _close(self, goal: np.ndarray, scale: float, ticks: int = 30) -> Iterator[ExpertCommand]:
        start = self._hand.copy()
        for k in range(1, ticks + 1):
            self._hand = start + k / ticks * (_synergy(scale) - start)
            yield self._command(goal, integrate=False)

    # --- the script ----------------------------------------------------------------------------

    def _run(self) -> Iterator[ExpertCommand]:
        for g in self.cfg.order:
            yield from self._pick(g)
            yield from self._insert(g)
            yield from self._release(g)
        while True:
            yield self._command(self.palm(), integrate=False)

    def _grasp_point(self, g: str) -> np.ndarray:
        spec = get_gear(g)
        c = self.gear(g)
        return np.array([c[0] - spec.radius - self.cfg.grasp_ahead, c[1], c[2] + spec.height / 2 + self.cfg.grasp_gap])

    def _pick(self, g: str) -> Iterator[ExpertCommand]:
        self.log.append((g, "reach"))
        grasp = self._grasp_point(g)
        self._hand = _synergy(0.0)
        yield from self._move(grasp + [0, 0, self.cfg.hover])
        yield from self._move(grasp, speed=0.1)
        yield from self._close(grasp, self.cfg.close_scale)
        self.log.append((g, "lift"))
        yield from self._move(grasp + [0, 0, self.cfg.hover])

    def _over_shaft(self, g: str, height: float) -> np.ndarray:
        """The palm position that puts ``g``'s axis on the believed shaft axis, its bottom ``height`` above its top."""
        spec, i = get_gear(g), scene.GEAR_NAMES.index(g)
        shaft = np.array(scene.SHAFT_XY[i]) + np.array(self.cfg.insert_offset)
        bottom = self.gear(g)[2] - spec.height / 2
        target = np.array([*shaft, scene.PLATE_TOP + scene.SHAFT_LENGTH + height])
        return self.palm() + target - np.array([*self.gear(g)[:2], bottom])

    def _insert(self, g: str) -> Iterator[ExpertCommand]:
        self.log.append((g, "carry"))
        yield from self._move(self._over_shaft(g, self.cfg.carry))
        for _ in range(3):  # the grasp shifts the gear: re-aim at the shaft from where the gear really is
            yield from self._move(self._over_shaft(g, self.cfg.align), speed=0.05, settle=15)
        self.log.append((g, "insert"))
        start = self.palm()
        for k in range(self.cfg.search_tries):
            r = self.cfg.spiral_step * np.sqrt(k)
            shift = r * np.array([np.cos(k * GOLDEN_ANGLE), np.sin(k * GOLDEN_ANGLE), 0.0])
            yield from self._move(start + shift, speed=0.05, settle=10)
            outcome = yield from self._descend(g, start + shift)
            if outcome == "seated":
                self.log.append((g, "seated"))
                return
            self.log.append((g, "jam"))
            yield from self._move(start + shift, speed=0.05, settle=5)
        self.log.append((g, "gave_up"))

    def _descend(self, g: str, top: np.ndarray) -> Iterator[ExpertCommand]:
        """Down from ``top`` at the insertion speed until the gear seats (``seated``) or meets resistance (``jam``)."""
        assert self._state is not None
        tau0, pads0 = self._state.force[emb.ARM_DOF :].copy(), self.pad_load()
        depth = scene.SHAFT_LENGTH + self.cfg.align + 0.003
        goal = top.copy()
        for _ in range(int(depth / (self.cfg.descend_speed * DT))):
            goal[2] -= self.cfg.descend_speed * DT
            yield self._command(goal, integrate=np.array([1.0, 1.0, 0.0]))
            bottom = self.gear(g)[2] - get_gear(g).height / 2 - scene.PLATE_TOP
            force, pads = self.palm_force(tau0), abs(self.pad_load() - pads0)
            self.trace.append((bottom, force, pads))
            if bottom <= 0.0015:
                return "seated"
            if force > self.cfg.jam_force or pads > self.cfg.jam_tactile:
                return "jam"
        return "jam"

    def _release(self, g: str) -> Iterator[ExpertCommand]:
        self.log.append((g, "release"))
        here = self.palm()
        yield from self._close(here, 0.0, ticks=20)
        yield from self._move(here + [0, 0, 0.10])


def _synergy(scale: float) -> np.ndarray:
    """``[22]`` right-hand targets: ``scale`` times the cupping posture (0 = flat)."""
    return np.array([scale * sim_hand.DEFAULT_GRASP[s] for s in emb.HAND_JOINT_SUFFIXES])

"""The scripted charger-plugging operator: grasp the charger, carry it before the socket, plug it in under a force
guard.

The expert reads the sim (the charger's pose, the palm site, joint torques and fingertip wrenches) and sends
joint targets only. The palm follows Cartesian waypoints by IK on the palm site each tick, with an integral term
that takes out the arm's sag under gravity; the hand opens flat and closes along the cupping synergy. The palm
stays face down; the grasp holds the charger under the palm with its prongs out past the little finger, so the
plug goes in sideways (``-y``) into the strip's upright socket face.

Before the insertion the expert re-aims from where the charger really sits in the hand: it turns the palm goal
so that the prongs point along ``-y`` and moves the palm so that the prong tips sit on the slot line. The
insertion advances slowly while it estimates the contact force on the palm from the right arm's joint torques,
``f = -(J^T)^+ (tau - tau_0)`` with ``tau_0`` read just before the advance, and the change of the fingertip
wrenches. Resistance before the prongs are past ``cfg.expect_m`` into the slots is a jam: the expert backs off to
the start of the advance and tries the next point of a spiral (a sunflower pattern in the face's plane) around
where it believes the slots are.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass

import mujoco
import numpy as np

from services.common import embodiment as emb
from services.common.teleop import TeleopTargets
from sim import hand as sim_hand
from sim.objects import CHARGER
from sim.scenes import charger as scene
from sim.scenes.charger import INSERT_AXIS
from sim.simulator import SimState, Simulator
from sim.tasks import ik
from sim.tasks.base import Expert, ExpertCommand

DT = 1.0 / emb.CONTROL_HZ
GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))


@dataclass(frozen=True)
class ChargerExpertConfig:
    """Geometry (m), speeds (m/s), forces (N) and timing of the scripted plugging.

    ``insert_offset`` shifts the expert's belief of the socket in the face's plane (``x``, ``z``), an operator's
    misjudgement that the force guard and the spiral search recover from. ``force_guard=False`` makes the
    insertion one straight position-only push of ``push_m`` (the baseline that jams).
    """

    grasp_ahead: float = 0.05  # the charger's centre this far ahead of the palm site, along the fingers
    grasp_side: float = 0.015  # and this far toward the little finger (world -y at zero yaw)
    grasp_height: float = 0.015  # the palm site this far above the charger's centre at the grasp
    hover: float = 0.07
    close_scale: float = 2.2  # times the hand's cupping posture
    lift: float = 0.03  # the charger this far above its insertion line while carrying it over
    standoff: float = 0.012  # prong tips this far short of the face where the insertion starts
    move_speed: float = 0.25
    insert_speed: float = 0.01
    expect_m: float = 0.004  # resistance before the tips are this deep is a jam
    seat_m: float = 0.014  # the insertion stops at this depth
    jam_force: float = 4.0
    jam_tactile: float = 3.0
    spiral_step: float = 0.0004  # sunflower radius step: point k sits at step * sqrt(k)
    search_tries: int = 30
    insert_offset: tuple[float, float] = (0.0, 0.0)
    force_guard: bool = True
    push_m: float = 0.03
    sag_gain: float = 0.15  # integral gain per tick on the palm position error


class ChargerExpert(Expert):
    """Plugs the charger of ``sim``'s current episode into the strip.

    Attributes:
        log: one event per phase reached (``reach``, ``lift``, ``carry``, ``insert``), ``jam`` per detected jam,
            and ``inserted`` or ``gave_up`` at the end.
        trace: ``(insertion depth m, resistance N, tactile change N)`` per insertion tick.
    """

    def __init__(self, sim: Simulator, cfg: ChargerExpertConfig | None = None) -> None:
        self.sim, self.cfg = sim, cfg or ChargerExpertConfig()
        self.log: list[str] = []
        self.trace: list[tuple[float, float, float]] = []
        self._idx = ik.chain_index("right")
        self._arm_dofs = ik.chain_dofs(sim.model, emb.JOINT_NAMES[emb.RIGHT_ARM])[1]
        self._site = sim.model.site(ik.palm_site("right")).id
        self._body = sim.model.body(CHARGER.name).id
        self._q = sim.data.ctrl[self._idx].copy()
        self._hand = _synergy(0.0)
        self._bias = np.zeros(3)
        self._axes = (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1.0]))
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

    def charger(self) -> tuple[np.ndarray, np.ndarray]:
        """``(centre [3], rotation [3, 3])`` of the charger in the world."""
        d = self.sim.data
        return d.xpos[self._body].copy(), d.xmat[self._body].reshape(3, 3).copy()

    def tips(self) -> np.ndarray:
        """``[3]`` the midpoint of the two prong tips in the world."""
        c, r = self.charger()
        return c + r @ np.array([0.0, CHARGER.tip_y, CHARGER.prong_z])

    def palm_force(self, tau0: np.ndarray) -> np.ndarray:
        """``[3]`` force on the palm from outside, N, from the right arm's torques relative to ``tau0``."""
        assert self._state is not None
        jac = np.zeros((3, self.sim.model.nv))
        mujoco.mj_jacSite(self.sim.model, self.sim.data, jac, None, self._site)
        dtau = self._state.force[emb.ARM_DOF :] - tau0
        f, *_ = np.linalg.lstsq(jac[:, self._arm_dofs].T, -dtau, rcond=None)
        return f

    def tip_forces(self) -> np.ndarray:
        """``[5, 3]`` the right fingertips' forces, N, each in its tip frame."""
        assert self._state is not None
        return self._state.tactile[emb.TACTILE_PER_HAND :].reshape(5, 6)[:, :3].copy()

    # --- commanding ----------------------------------------------------------------------------

    def _command(self, goal: np.ndarray, integrate: np.ndarray | bool = True) -> ExpertCommand:
        """Targets that bring the palm site to ``goal``; ``integrate`` masks the axes whose sag is integrated."""
        self._bias += self.cfg.sag_gain * np.asarray(integrate, dtype=float) * (goal - self.palm())
        pg = ik.PalmGoal(goal + self._bias, tuple(self._axes[0]), tuple(self._axes[1]))
        self._q = ik.solve_palm(self.sim, "right", self._q, pg, ik.IKConfig(iters=12))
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
        yield from self._pick()
        yield from self._carry()
        yield from self._insert()
        while True:
            yield self._command(self.palm(), integrate=False)

    def _pick(self) -> Iterator[ExpertCommand]:
        self.log.append("reach")
        c, r = self.charger()
        fingers, side = r[:, 0], -r[:, 1]  # the charger's +x along the fingers; its -y, the prongs, to the pinky
        self._axes = (fingers, np.array([0.0, 0.0, -1.0]))
        top = c[2] + self.cfg.grasp_height
        grasp = np.array([*(c[:2] - self.cfg.grasp_ahead * fingers[:2] - self.cfg.grasp_side * side[:2]), top])
        yield from self._move(grasp + [0, 0, self.cfg.hover])
        yield from self._move(grasp, speed=0.1)
        yield from self._close(grasp, self.cfg.close_scale, ticks=40)
        self.log.append("lift")
        yield from self._move(grasp + [0, 0, self.cfg.hover])

    def _aim(self, standoff: float) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]:
        """The palm position and axes that put the prongs along ``-y``, their tips ``standoff`` before the socket."""
        c, r = self.charger()
        rot = self.sim.data.site_xmat[self._site].reshape(3, 3)
        in_hand = rot.T @ r  # the charger's frame in the palm's
        palm_rot = in_hand.T  # the palm rotation that makes the charger's world rotation the identity
        tip_in_palm = in_hand @ np.array([0.0, CHARGER.tip_y, CHARGER.prong_z]) + rot.T @ (c - self.palm())
        dx, dz = self.cfg.insert_offset
        target = np.array(scene.SOCKET) + [dx, standoff, dz]
        return target - palm_rot @ tip_in_palm, (palm_rot[:, 0], palm_rot[:, 2])

    def _carry(self) -> Iterator[ExpertCommand]:
        self.log.append("carry")
        goal, self._axes = self._aim(self.cfg.standoff + 0.03)
        yield from self._move(goal + [0, 0, self.cfg.lift])
        for _ in range(3):  # the grasp shifts the charger: re-aim from where it really is
            goal, self._axes = self._aim(self.cfg.standoff)
            yield from self._move(goal, speed=0.05, settle=15)

    def _insert(self) -> Iterator[ExpertCommand]:
        self.log.append("insert")
        start = self.palm()
        tries = self.cfg.search_tries if self.cfg.force_guard else 1
        for k in range(tries):
            r = self.cfg.spiral_step * np.sqrt(k)
            shift = r * np.array([np.cos(k * GOLDEN_ANGLE), 0.0, np.sin(k * GOLDEN_ANGLE)])
            yield from self._move(start + shift, speed=0.03, settle=10)
            outcome = yield from self._advance(start + shift)
            if outcome == "inserted":
                self.log.append("inserted")
                return
            self.log.append("jam")
            yield from self._move(start + shift, speed=0.03, settle=5)
        self.log.append("gave_up")

    def depth(self) -> float:
        """How deep the prongs are in the slots, m (0 outside them)."""
        return scene.insertion_depth(self.sim.model, self.sim.data)

    def _advance(self, start: np.ndarray) -> Iterator[ExpertCommand]:
        """Along ``INSERT_AXIS`` from ``start`` until the prongs reach ``seat_m`` or resistance stops them early."""
        assert self._state is not None
        tau0, tips0 = self._state.force[emb.ARM_DOF :].copy(), self.tip_forces()
        travel = self.cfg.standoff + (self.cfg.seat_m + 0.004 if self.cfg.force_guard else self.cfg.push_m)
        goal, lateral = start.copy(), np.abs(INSERT_AXIS) < 0.5
        for _ in range(int(travel / (self.cfg.insert_speed * DT))):
            goal += self.cfg.insert_speed * DT * INSERT_AXIS
            yield self._command(goal, integrate=lateral)
            depth = self.depth()
            resist = float(-self.palm_force(tau0) @ INSERT_AXIS)
            touch = float(np.abs(self.tip_forces() - tips0).sum())
            self.trace.append((depth, resist, touch))
            if depth >= self.cfg.seat_m:
                return "inserted"
            jammed = resist > self.cfg.jam_force or touch > self.cfg.jam_tactile
            if self.cfg.force_guard and jammed and depth < self.cfg.expect_m:
                return "jam"
        return "inserted" if self.depth() >= self.cfg.seat_m else "jam"


def _synergy(scale: float) -> np.ndarray:
    """``[22]`` right-hand targets: ``scale`` times the cupping posture (0 = flat)."""
    return np.array([scale * sim_hand.DEFAULT_GRASP[s] for s in emb.HAND_JOINT_SUFFIXES])

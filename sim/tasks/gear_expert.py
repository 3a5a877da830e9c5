"""The scripted gear-assembling operator: pick each gear, carry it over its shaft, insert it under a force guard.

The expert reads the sim (gear poses, the palm site, joint torques and fingertip wrenches) and sends joint
targets only. The palm follows Cartesian waypoints by IK on the palm site each tick, with an integral term
that takes out the arm's sag under gravity. The hand grips each gear with the top-down tripod pinch
(:func:`sim.hand.pinch`): opened past the rim, lowered around the gear, then closed evenly from both sides so
the gear is centred, not pushed over. A pick that leaves the gear behind or tilted is put down and redone.

Before each insertion try the palm turns by the gear's observed tilt, so its axis stands vertical, and moves
the gear over the shaft from where the gear really is. The descent is slow; it estimates the vertical contact
force on the palm from the right arm's joint torques, ``f = -(J^T)^+ (tau - tau_0)``, and the fingertips'
pad forces, each against a baseline that follows slow drift. Resistance before the seat is a jam: the expert
backs off and tries the next point of a spiral (a sunflower pattern) around the shaft; resistance within a
few mm of the plate is the seat. A descent that stops with the gear already on the shaft's axis and down it
(the bore rubbing the shaft, or the arm sagging short of the goal) counts as seated too: the release lets the
gear slide the rest of the way. A gear that falls out of the pinch is picked again.

The gears are picked in ``order``, except that a gear with another still lying behind it (where the wrist and
forearm hang at its pinch) waits until that one is gone.
"""

from __future__ import annotations

from collections.abc import Generator, Iterator
from dataclasses import dataclass

import mujoco
import numpy as np

from services.common import embodiment as emb
from sim import hand as sim_hand
from sim.objects import get_gear
from sim.scenes import gears as scene
from sim.simulator import SimState, Simulator
from sim.tasks import ik
from sim.tasks.base import ExpertCommand
from sim.tasks.palm_script import DT, PalmScript

GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))
PALM_DOWN = np.diag([1.0, -1.0, -1.0])
"""The palm frame with the fingers along world +x and the palm facing down."""
TIP_RADIUS = 0.009  # fingertip capsule radius, m: the pinch's tip sites stop this far outside the rim


@dataclass(frozen=True)
class GearExpertConfig:
    """Geometry (m), speeds (m/s), forces (N) and timing (s) of the scripted assembly.

    ``insert_offset`` shifts the expert's belief of every shaft's axis (an operator's misjudgement): the
    force guard and the spiral search are what recover from it.
    """

    order: tuple[str, ...] = scene.GEAR_NAMES
    grasp_gap: float = 0.006  # palm face above the gear's top at the grasp
    preshape: float = 0.012  # pinch opened this far past the gear's rim before it descends around it
    squeeze: float = 0.010  # pinch closed this far inside the rim (the fingers stop on it and press)
    pick_tries: int = 3
    max_tilt: float = 0.35  # rad: a gear picked tilted further is put down and picked again
    hover: float = 0.08  # palm above its grasp height before descending
    carry: float = 0.05  # gear bottom above the shaft top while carrying
    align: float = 0.006  # gear bottom above the shaft top where the insertion starts
    move_speed: float = 0.25
    descend_speed: float = 0.015
    jam_force: float = 3.0
    jam_tactile: float = 2.0
    baseline_rate: float = 0.05  # per tick: how fast the force baselines follow a slow drift
    seat_depth: float = 0.003  # gear bottom within this of the plate: resistance here is the seat
    slide_depth: float = 0.005  # gear bottom this far down its shaft, on the axis: let go and it slides down
    spiral_step: float = 0.0008  # sunflower radius step: point k sits at step * sqrt(k)
    search_tries: int = 30
    insert_offset: tuple[float, float] = (0.0, 0.0)
    sag_gain: float = 0.15  # integral gain per tick on the palm position error
    # At a pinch the wrist hangs about 0.16 m behind (-x) the gear's axis, as low as the gear's top, and the
    # forearm rises from it; within this strip it is lower than another gear's top:
    wrist_reach: float = 0.25  # the strip's length behind the pinched gear's axis
    wrist_half_width: float = 0.05  # its half width (the wrist's radius, 35 mm, plus a margin)


class GearExpert(PalmScript):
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
        self._hand = _open()
        self._bias = np.zeros(3)
        self._rot = PALM_DOWN.copy()  # the palm's goal frame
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

    # --- the script ----------------------------------------------------------------------------

    def _run(self) -> Iterator[ExpertCommand]:
        remaining = list(self.cfg.order)
        while remaining:
            g = self._next_gear(remaining)
            remaining.remove(g)
            for _ in range(self.cfg.pick_tries):  # a gear dropped on the way is picked again
                if not (yield from self._pick(g)):
                    break
                outcome = yield from self._insert(g)
                yield from self._release(g)
                if outcome != "dropped":
                    break
        while True:
            yield self._command(self.palm(), integrate=False)

    def _next_gear(self, remaining: list[str]) -> str:
        """The first of ``remaining`` whose pick is clear of the others still on the table.

        At a top-down pinch the wrist sits about as low as the gear's top, behind it (-x): a gear lying there
        takes the forearm's weight, the palm never reaches the grasp and the closing fingers tip the gear over.
        The gear furthest back has none behind it, so one is always clear.
        """

        def blocked(g: str) -> bool:
            return any(self._under_wrist(g, other) for other in remaining if other != g)

        return next(g for g in remaining if not blocked(g))

    def _under_wrist(self, g: str, other: str) -> bool:
        """Whether ``other``'s disc overlaps the strip behind ``g`` where the wrist and forearm hang at its pinch."""
        behind, aside = self.gear(g)[:2] - self.gear(other)[:2]
        reach = get_gear(other).radius + self.cfg.wrist_half_width
        return bool(0.0 < behind < self.cfg.wrist_reach + reach and abs(aside) < reach)

    def _grasp_point(self, g: str) -> np.ndarray:
        """The palm site that puts the pinch centre on ``g``'s axis with the palm face ``grasp_gap`` above its top."""
        spec, c = get_gear(g), self.gear(g)
        cx, cy, cz = sim_hand.PINCH_CENTRE  # palm-site frame; palm down, fingers along +x: its y is world -y
        top = c[2] + spec.height / 2
        return np.array([c[0] - cx, c[1] + cy, top + self.cfg.grasp_gap])

    def _pick(self, g: str) -> Generator[ExpertCommand, None, bool]:
        """Pinch ``g`` from above and lift it; a pick that leaves it behind or tilted past ``max_tilt`` is redone."""
        rim = get_gear(g).radius + TIP_RADIUS
        for _ in range(self.cfg.pick_tries):
            self.log.append((g, "reach"))
            z0 = self.gear(g)[2]
            yield from self._shape(self.palm(), _pinch(rim + self.cfg.preshape), ticks=15)
            level = ik.rotvec(PALM_DOWN @ self._rot.T)  # back to palm-down from any tilt an insertion left
            yield from self._move(self._grasp_point(g) + [0, 0, self.cfg.hover], turn=level)
            yield from self._move(self._grasp_point(g), speed=0.1)
            yield from self._shape(self._grasp_point(g), _pinch(rim - self.cfg.squeeze), ticks=40)
            self.log.append((g, "lift"))
            yield from self._move(self.palm() + [0, 0, self.cfg.hover])
            lifted = self.gear(g)[2] - z0 > self.cfg.hover / 2
            if lifted and np.linalg.norm(self._tilt(g)) < self.cfg.max_tilt:
                return True
            self.log.append((g, "regrasp"))
            if lifted:  # put it back down before letting go
                yield from self._move(self.palm() - [0, 0, self.gear(g)[2] - z0], speed=0.1)
            yield from self._release(g)
        return False

    def _over_shaft(self, g: str, height: float) -> np.ndarray:
        """The palm position that puts ``g``'s axis on the believed shaft axis, its bottom ``height`` above its top."""
        spec, i = get_gear(g), scene.GEAR_NAMES.index(g)
        shaft = np.array(scene.SHAFT_XY[i]) + np.array(self.cfg.insert_offset)
        bottom = self.gear(g)[2] - spec.height / 2
        target = np.array([*shaft, scene.PLATE_TOP + scene.SHAFT_LENGTH + height])
        return self.palm() + target - np.array([*self.gear(g)[:2], bottom])

    def _tilt(self, g: str) -> np.ndarray:
        """The rotation vector (world, rad) that would turn ``g``'s axis back to vertical."""
        axis = self.sim.data.xmat[self.sim.model.body(g).id].reshape(3, 3)[:, 2]
        axis = axis if axis[2] >= 0 else -axis
        v = np.cross(axis, [0.0, 0.0, 1.0])
        return v / max(np.linalg.norm(v), 1e-9) * np.arccos(np.clip(axis[2], -1.0, 1.0))

    def _aim(self, g: str, shift: np.ndarray) -> Iterator[ExpertCommand]:
        """Stand the gear upright (turning the palm by its tilt) and put it ``shift`` off the shaft, ``align`` above."""
        for _ in range(2):  # the grasp lets the gear turn and slide: re-aim from where it really is
            yield from self._move(self.palm(), speed=0.05, settle=10, turn=self._tilt(g))
            yield from self._move(self._over_shaft(g, self.cfg.align) + shift, speed=0.05, settle=10)

    def _held(self, g: str) -> bool:
        """Whether ``g`` is still in the pinch (near the palm) and upright within ``max_tilt``."""
        near = np.linalg.norm(self.gear(g) - self.palm()) < 0.1
        return bool(near and np.linalg.norm(self._tilt(g)) < self.cfg.max_tilt)

    def _insert(self, g: str) -> Generator[ExpertCommand, None, str]:
        """Carry ``g`` over its shaft and search for the seat: ``seated``, ``dropped`` or ``gave_up``."""
        self.log.append((g, "carry"))
        yield from self._move(self._over_shaft(g, self.cfg.carry))
        self.log.append((g, "insert"))
        for k in range(self.cfg.search_tries):
            r = self.cfg.spiral_step * np.sqrt(k)
            shift = r * np.array([np.cos(k * GOLDEN_ANGLE), np.sin(k * GOLDEN_ANGLE), 0.0])
            yield from self._aim(g, shift)
            outcome = yield from self._descend(g, self.palm())
            if (outcome == "seated" and self._on_shaft(g)) or self._down_shaft(g):
                self.log.append((g, "seated"))
                return "seated"
            if not self._held(g):
                self.log.append((g, "dropped"))
                return "dropped"
            self.log.append((g, "jam"))
            yield from self._move(self.palm() + [0, 0, 0.004], speed=0.05, settle=5)
        self.log.append((g, "gave_up"))
        return "gave_up"

    def _on_shaft(self, g: str) -> bool:
        """Whether ``g``'s axis is within the clearance plus 1 mm of its shaft's."""
        shaft = np.array(scene.SHAFT_XY[scene.GEAR_NAMES.index(g)])
        return bool(np.linalg.norm(self.gear(g)[:2] - shaft) <= scene.CLEARANCE + 0.001)

    def _bottom(self, g: str) -> float:
        """Height of ``g``'s bottom face above the plate, m."""
        return float(self.gear(g)[2] - get_gear(g).height / 2 - scene.PLATE_TOP)

    def _down_shaft(self, g: str) -> bool:
        """Whether ``g`` is on its shaft's axis and at least ``slide_depth`` down it, so the release seats it.

        A descent can stop well short of the plate with the gear already there: the bore rubbing the shaft
        reads as resistance, or, over a far shaft, the arm sags further as it reaches (mostly the torso's lean)
        while the descent holds the vertical sag correction fixed, and the palm stops with no contact force to
        read. Backing off and searching again only pulls the gear off; guided by the shaft, it slides the rest
        of the way once the pinch opens.
        """
        return self._on_shaft(g) and self._bottom(g) < scene.SHAFT_LENGTH - self.cfg.slide_depth

    def _descend(self, g: str, top: np.ndarray) -> Iterator[ExpertCommand]:
        """Down from ``top`` at the insertion speed until the gear seats (``seated``) or meets resistance (``jam``).

        Resistance is the palm force or the pad-load change over a baseline that follows each signal slowly
        (``baseline_rate`` per tick), so the drift of a free descent never reads as contact; resistance within
        ``seat_depth`` of the plate is the gear bottoming out, a seat.
        """
        assert self._state is not None
        tau0 = self._state.force[emb.ARM_DOF :].copy()
        base = np.array([0.0, self.pad_load()])
        depth = scene.SHAFT_LENGTH + self.cfg.align + 0.006
        goal = top.copy()
        for _ in range(int(depth / (self.cfg.descend_speed * DT))):
            goal[2] -= self.cfg.descend_speed * DT
            yield self._command(goal, integrate=np.array([1.0, 1.0, 0.0]))
            bottom = self._bottom(g)
            raw = np.array([self.palm_force(tau0), self.pad_load()])
            force, pads = raw[0] - base[0], abs(raw[1] - base[1])
            self.trace.append((bottom, force, pads))
            if bottom <= self.cfg.seat_depth / 2:
                return "seated"
            if force > self.cfg.jam_force or pads > self.cfg.jam_tactile:
                return "seated" if bottom <= self.cfg.seat_depth else "jam"
            base += self.cfg.baseline_rate * (raw - base)
        return "seated" if bottom <= self.cfg.seat_depth else "jam"

    def _release(self, g: str) -> Iterator[ExpertCommand]:
        self.log.append((g, "release"))
        here = self.palm()
        yield from self._shape(here, _pinch(get_gear(g).radius + TIP_RADIUS + self.cfg.preshape), ticks=20)
        yield from self._move(here + [0, 0, 0.10])


def _pinch(half_aperture: float) -> np.ndarray:
    """``[22]`` right-hand targets of the tripod pinch (:func:`sim.hand.pinch`) at ``half_aperture`` m."""
    return sim_hand.targets(sim_hand.pinch(half_aperture))


def _open() -> np.ndarray:
    """``[22]`` right-hand targets, flat."""
    return np.zeros(len(emb.HAND_JOINT_SUFFIXES))

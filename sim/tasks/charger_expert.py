"""The scripted charger-plugging operator: pinch the charger from above, carry it before the socket, plug it in
under a force guard.

The expert reads the sim (the charger's pose, the palm site, joint torques and fingertip wrenches) and sends
joint targets only. The palm follows Cartesian waypoints by IK on the palm site each tick, with an integral term
that takes out the arm's sag under gravity. The hand grips the charger with the top-down tripod pinch
(:func:`sim.hand.charger_pinch`: thumb on one side face, index + middle on the other, ring and little finger
bent back), the palm face on its top, so the prongs stick out sideways past the little finger. A pick that
leaves the charger behind, or turned or slid in the hand past a threshold, is put down and redone.

Before each insertion try the expert aims from where the charger really sits in the hand: it turns the palm goal
so the prongs point along ``-y`` and puts the prong tips on the slot line, ``standoff`` before the face, then
corrects the goal by the observed tip and prong-axis errors. The advance is slow and keeps servoing the tips onto
the slot line until they are in the openings. It estimates the contact force on the palm from the right arm's
joint torques, ``f = -(J^T)^+ (tau - tau_0)``, against a baseline that follows slow drift, and watches the palm
run ahead of the tips (the charger giving in the pinch, which happens before the arm feels much). Either before
the prongs are ``expect_m`` deep is a jam: the expert backs off and tries the next point of a spiral (a
sunflower pattern in the face's plane) around where it believes the slots are. A charger that turned in the hand
during the search is carried clear of the strip, set down and picked again.
"""

from __future__ import annotations

from collections.abc import Generator, Iterator
from dataclasses import dataclass

import mujoco
import numpy as np

from services.common import embodiment as emb
from services.common.tasks import CHARGER_INSERTED_M
from sim import hand as sim_hand
from sim.objects import CHARGER
from sim.scenes import charger as scene
from sim.scenes.charger import INSERT_AXIS
from sim.scenes.tabletop import TABLE_TOP
from sim.simulator import SimState, Simulator
from sim.tasks import ik
from sim.tasks.base import ExpertCommand
from sim.tasks.gear_expert import PALM_DOWN, TIP_RADIUS
from sim.tasks.palm_script import DT, PalmScript

GOLDEN_ANGLE = np.pi * (3.0 - np.sqrt(5.0))
TIP_LOCAL = np.array([0.0, CHARGER.tip_y, CHARGER.prong_z])
"""The midpoint of the two prong tips in the charger's frame, m."""


@dataclass(frozen=True)
class ChargerExpertConfig:
    """Geometry (m), speeds (m/s), forces (N) and timing of the scripted plugging.

    ``insert_offset`` shifts the expert's belief of the socket in the face's plane (``x``, ``z``), an operator's
    misjudgement that the force guard and the spiral search recover from. ``force_guard=False`` makes the
    insertion one straight position-only push of ``push_m`` (the baseline that jams).
    """

    grasp_back: float = 0.006  # the pinch centre this far behind the charger's centre (away from the prongs)
    grasp_gap: float = 0.0  # palm face above the charger's top at the grasp
    preshape: float = 0.012  # pinch opened this far past the charger's side faces before it descends
    squeeze: float = 0.018  # pinch closed this far inside them (the fingers stop on the faces and press)
    pick_tries: int = 3
    max_turn: float = 0.5  # rad: a charger turned further in the hand than at the grasp is picked again
    max_slide: float = 0.015  # m: likewise, a charger that slid this far in the hand
    hover: float = 0.07
    drop_xy: tuple[float, float] = (0.56, -0.09)  # where a charger that turned in the hand is set down again
    aim_iters: int = 4
    aim_tol: float = 0.0003  # m: the tips' observed error that ends the aim
    aim_angle: float = 0.02  # rad: likewise, the prongs' angle off the insertion axis
    lift: float = 0.04  # the prongs this far above their insertion line while carrying
    standoff: float = 0.002  # prong tips this far short of the face where each insertion try starts
    move_speed: float = 0.25
    insert_speed: float = 0.01
    servo_gain: float = 0.2  # per tick: how much of the tips' observed lateral error the palm goal takes out
    expect_m: float = 0.004  # resistance before the tips are this deep is a jam
    seat_m: float = 0.011  # the insertion stops at this depth
    engage_m: float = 0.001  # past this depth the slots guide the prongs: the lateral servo stops
    overtravel: float = 0.03  # the goal may run this far past seat_m (the arm's compliance takes it up)
    jam_force: float = 2.0
    slip_m: float = 0.0015  # the palm this much further along the axis than the tips (the pinch giving) is a jam
    stall_force: float = 8.0  # resistance that stops the push once the prongs are past expect_m
    stall_slip: float = 0.006  # likewise, the pinch giving this much
    jam_tactile: float = 12.0  # a backstop: pad loads shift as the charger settles in the pinch
    baseline_rate: float = 0.05  # per tick: how fast the force baselines follow a slow drift
    spiral_step: float = 0.0004  # sunflower radius step: point k sits at step * sqrt(k)
    search_tries: int = 30
    back_off: float = 0.004  # after a jam the palm backs this far out along the axis before the next try
    insert_offset: tuple[float, float] = (0.0, 0.0)
    force_guard: bool = True
    push_m: float = 0.03
    sag_gain: float = 0.15  # integral gain per tick on the palm position error


class ChargerExpert(PalmScript):
    """Plugs the charger of ``sim``'s current episode into the strip.

    Attributes:
        log: one event per phase reached (``reach``, ``lift``, ``regrasp``, ``carry``, ``insert``, ``put_down``,
            ``release``), ``jam`` per detected jam, and ``inserted``, ``dropped`` or ``gave_up`` at the end of an
            insertion.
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
        self._hand = np.zeros(len(emb.HAND_JOINT_SUFFIXES))
        self._bias = np.zeros(3)
        self._goal = self.palm()
        self._rot = PALM_DOWN.copy()  # the palm's goal frame
        self._grip = (np.zeros(3), np.eye(3))  # the charger's pose in the palm frame right after the grasp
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

    def palm_rot(self) -> np.ndarray:
        return self.sim.data.site_xmat[self._site].reshape(3, 3).copy()

    def charger(self) -> tuple[np.ndarray, np.ndarray]:
        """``(centre [3], rotation [3, 3])`` of the charger in the world."""
        d = self.sim.data
        return d.xpos[self._body].copy(), d.xmat[self._body].reshape(3, 3).copy()

    def depth(self) -> float:
        """How deep the prongs are in the slots, m (0 outside them)."""
        return scene.insertion_depth(self.sim.model, self.sim.data)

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

    def in_hand(self) -> tuple[np.ndarray, np.ndarray]:
        """``(centre [3], rotation [3, 3])`` of the charger in the palm site's frame."""
        c, r = self.charger()
        rot = self.palm_rot()
        return rot.T @ (c - self.palm()), rot.T @ r

    def held(self) -> bool:
        """Whether the charger is in the pinch: not slid past ``max_slide`` nor turned past ``max_turn`` from where
        the grasp closed on it."""
        pos, rot = self.in_hand()
        slide = np.linalg.norm(pos - self._grip[0])
        turn = np.linalg.norm(ik.rotvec(self._grip[1].T @ rot))
        return bool(slide < self.cfg.max_slide and turn < self.cfg.max_turn)

    # --- commanding ----------------------------------------------------------------------------

    # --- the script ----------------------------------------------------------------------------

    def _run(self) -> Iterator[ExpertCommand]:
        for _ in range(self.cfg.pick_tries):  # a charger dropped on the way is picked again
            if not (yield from self._pick()):
                break
            outcome = yield from self._insert()
            if outcome != "dropped":
                break
            yield from self._put_down()
        goal = self._goal.copy()  # hold where the last command had the palm (an inserted charger stays pressed in)
        while True:
            yield self._command(goal, integrate=False)

    def _grasp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """The palm site and frame that put the pinch centre ``grasp_back`` behind the charger's centre, fingers
        along its ``x``, the palm face ``grasp_gap`` over its top."""
        c, r = self.charger()
        c = c + self.cfg.grasp_back * r[:, 1]
        yaw = np.arctan2(r[1, 0], r[0, 0])
        rot = ik.rotation(np.array([0.0, 0.0, yaw])) @ PALM_DOWN
        top = c[2] + CHARGER.body_half[2] + self.cfg.grasp_gap
        pos = c - rot @ np.array(sim_hand.PINCH_CENTRE)
        return np.array([pos[0], pos[1], top]), rot

    def _pick(self) -> Generator[ExpertCommand, None, bool]:
        """Pinch the charger from above and lift it; a pick that leaves it behind or turned is redone."""
        side = CHARGER.body_half[0] + TIP_RADIUS
        for _ in range(self.cfg.pick_tries):
            self.log.append("reach")
            z0 = self.charger()[0][2]
            yield from self._shape(self.palm(), _pinch(side + self.cfg.preshape), ticks=15)
            pos, rot = self._grasp_pose()
            yield from self._move(pos + [0, 0, self.cfg.hover], turn=self._turn_to(rot))
            pos, rot = self._grasp_pose()
            yield from self._move(pos, speed=0.1, turn=self._turn_to(rot))
            yield from self._shape(pos, _pinch(side - self.cfg.squeeze), ticks=40)
            self._grip = self.in_hand()
            self.log.append("lift")
            yield from self._move(self.palm() + [0, 0, self.cfg.hover])
            lifted = self.charger()[0][2] - z0 > self.cfg.hover / 2
            if lifted and self.held():
                return True
            self.log.append("regrasp")
            if lifted:  # put it back down before letting go
                yield from self._move(self.palm() - [0, 0, self.charger()[0][2] - z0], speed=0.1)
            yield from self._release()
        return False

    def _aim(self, shift: np.ndarray, standoff: float) -> tuple[np.ndarray, np.ndarray]:
        """The palm position and frame that put the prongs along ``-y``, level, their tips ``standoff`` before
        the believed socket plus ``shift``."""
        pos, in_hand = self.in_hand()
        palm_rot = in_hand.T  # the palm rotation that makes the charger's world rotation the identity
        tip_in_palm = in_hand @ TIP_LOCAL + pos
        return self._target(shift, standoff) - palm_rot @ tip_in_palm, palm_rot

    def _target(self, shift: np.ndarray, standoff: float) -> np.ndarray:
        """Where the prong tips' midpoint should be: ``standoff`` before the believed socket, plus ``shift``."""
        dx, dz = self.cfg.insert_offset
        return np.array(scene.SOCKET) + [dx, standoff, dz] + shift

    def tips(self) -> np.ndarray:
        """``[3]`` the midpoint of the two prong tips in the world."""
        c, r = self.charger()
        return c + r @ TIP_LOCAL

    def _servo(self, shift: np.ndarray) -> Iterator[ExpertCommand]:
        """Aim from the charger's pose in the hand, then correct the palm goal by the observed tip and prong-axis
        errors (the arm's tracking error and the charger's swing in the pinch) until both are small."""
        goal, rot = self._aim(shift, self.cfg.standoff)
        yield from self._move(goal, speed=0.03, settle=10, turn=self._turn_to(rot))
        for _ in range(self.cfg.aim_iters):
            err = self._target(shift, self.cfg.standoff) - self.tips()
            turn = ik.rotvec(self.charger()[1].T)  # world frame: what would turn the charger to the identity
            if np.linalg.norm(err) < self.cfg.aim_tol and np.linalg.norm(turn) < self.cfg.aim_angle:
                return
            step_to = ik.rotation(turn) @ self._rot
            yield from self._move(self._goal + err, speed=0.03, settle=8, turn=self._turn_to(step_to))

    def _insert(self) -> Generator[ExpertCommand, None, str]:
        """Carry the charger before the socket and search for the slots: ``inserted``, ``dropped`` or ``gave_up``."""
        self.log.append("carry")
        goal, rot = self._aim(np.zeros(3), self.cfg.standoff + 0.03)
        yield from self._move(goal + [0, 0, self.cfg.lift], turn=self._turn_to(rot))
        self.log.append("insert")
        tries = self.cfg.search_tries if self.cfg.force_guard else 1
        for k in range(tries):
            r = self.cfg.spiral_step * np.sqrt(k)
            shift = r * np.array([np.cos(k * GOLDEN_ANGLE), 0.0, np.sin(k * GOLDEN_ANGLE)])
            yield from self._servo(shift)
            outcome = yield from self._advance(shift)
            if outcome == "inserted":
                self.log.append("inserted")
                return "inserted"
            if not self.held():
                self.log.append("dropped")
                return "dropped"
            self.log.append("jam")
            yield from self._move(self.palm() - self.cfg.back_off * INSERT_AXIS, speed=0.03, settle=5)
        self.log.append("gave_up")
        return "gave_up"

    def _advance(self, shift: np.ndarray) -> Iterator[ExpertCommand]:
        """Along ``INSERT_AXIS`` until the prongs reach ``seat_m`` or resistance stops them: ``inserted`` or ``jam``.

        Until the tips are ``engage_m`` into the slots the palm goal also moves each tick by ``servo_gain`` times
        the tips' observed error in the face's plane from the believed slot line (plus ``shift``), so the arm's
        sag and the charger's swing in the pinch do not carry them off it; past that the slots guide the prongs
        and the goal only advances. Before ``expect_m`` a jam is any of: the palm force along the axis from the
        arm's torques above ``jam_force``, the summed fingertip wrench change above ``jam_tactile`` (each over a
        baseline that follows the signal slowly, ``baseline_rate`` per tick), or the palm running ``slip_m``
        further along the axis than the tips (the charger giving in the pinch: the hand yields before the arm
        feels the face). Deeper, the push stops at ``stall_force`` or ``stall_slip``.
        """
        assert self._state is not None
        tau0, tips0 = self._state.force[emb.ARM_DOF :].copy(), self.tip_forces()
        reach = self.cfg.seat_m + self.cfg.overtravel if self.cfg.force_guard else self.cfg.push_m
        goal, lateral = self._goal.copy(), (np.abs(INSERT_AXIS) < 0.5).astype(float)
        target, base = self._target(shift, 0.0), np.zeros(2)
        start = self.palm() - self.tips()
        for _ in range(int((self.cfg.standoff + reach) / (self.cfg.insert_speed * DT))):
            engaged = self.depth() >= self.cfg.engage_m
            goal += self.cfg.insert_speed * DT * INSERT_AXIS
            if self.cfg.force_guard and not engaged:
                goal += self.cfg.servo_gain * lateral * (target - self.tips())
            yield self._command(goal, integrate=lateral * (not engaged))
            depth, slip = self.depth(), float((self.palm() - self.tips() - start) @ INSERT_AXIS)
            raw = np.array([-self.palm_force(tau0) @ INSERT_AXIS, np.abs(self.tip_forces() - tips0).sum()])
            resist, touch = raw - base
            self.trace.append((depth, float(resist), float(touch)))
            if depth >= self.cfg.seat_m:
                return "inserted"
            if not self.cfg.force_guard:
                continue
            if depth < self.cfg.expect_m:
                if resist > self.cfg.jam_force or touch > self.cfg.jam_tactile or slip > self.cfg.slip_m:
                    return "jam"
                base += self.cfg.baseline_rate * (raw - base)
            elif resist > self.cfg.stall_force or slip > self.cfg.stall_slip:
                break
        return "inserted" if self.depth() >= CHARGER_INSERTED_M else "jam"

    def _put_down(self) -> Iterator[ExpertCommand]:
        """Back away from the strip, set a charger still in the hand down on the table at ``drop_xy``, let go."""
        self.log.append("put_down")
        yield from self._move(self.palm() + [0.0, 0.0, self.cfg.lift], speed=0.1)
        if np.linalg.norm(self.charger()[0] - self.palm()) < 0.08:  # still in the hand: carry it clear first
            over = np.array([*self.cfg.drop_xy, self.charger()[0][2]])
            yield from self._move(self.palm() + over - self.charger()[0], turn=self._turn_to(self._level()))
            bottom = self.charger()[0][2] - CHARGER.body_half[2] - TABLE_TOP
            yield from self._move(self.palm() - [0.0, 0.0, bottom - 0.003], speed=0.1)
        yield from self._release()

    def _level(self) -> np.ndarray:
        """The palm-down goal frame with the current heading (the fingers' direction in the table plane)."""
        yaw = np.arctan2(self._rot[1, 0], self._rot[0, 0])
        return ik.rotation(np.array([0.0, 0.0, yaw])) @ PALM_DOWN

    def _release(self) -> Iterator[ExpertCommand]:
        self.log.append("release")
        here = self.palm()
        yield from self._shape(here, _pinch(CHARGER.body_half[0] + TIP_RADIUS + self.cfg.preshape), ticks=20)
        yield from self._move(here + [0, 0, 0.10])


def _pinch(half_aperture: float) -> np.ndarray:
    """``[22]`` right-hand targets of :func:`sim.hand.charger_pinch` at ``half_aperture`` m."""
    return sim_hand.targets(sim_hand.charger_pinch(half_aperture))

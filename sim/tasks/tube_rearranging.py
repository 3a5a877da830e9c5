"""``tube_rearranging``: the right hand picks an inverted tube from the rack and hands it to the left, which inserts
it upright into the target slot (DESIGN §11).

The tube starts inverted (open end down). *Upright* is the opposite: its open end up, its axis within
:data:`UPRIGHT_TILT` of vertical. Success is the tube in the target slot now: upright, its lower end within
:data:`AXIS_TOL` of the slot's axis and :data:`SEAT_TOL` of the slot's bottom, and touching no hand (released).
Progress marks, the first two latched once seen: *picked* (the tube's lower end above the rack top, the right
hand touching it), *handed over* (the left hand touching it and the right not, the tube off the table and rack),
*inserted* (the success rule; it implies the other two), a third each.

The expert (:class:`~sim.tasks.tube_expert.TubeExpert`) drives both arms by IK on their palm sites and both hands
by the tripod pinch (the left by :func:`sim.hand.tube_pinch`), through joint targets only.
"""

from __future__ import annotations

from typing import Final

import mujoco
import numpy as np

from sim.objects import TUBE
from sim.scenes import tubes as scene
from sim.simulator import SimState, Simulator
from sim.tasks import register_task
from sim.tasks.base import Expert, SimTask
from sim.tasks.tube_expert import TubeExpert, TubeExpertConfig

SCENE: Final = "tubes"
MAX_STEPS: Final = 1500
"""Step limit at the 50 Hz control rate (30 s)."""
UPRIGHT_TILT: Final = np.radians(15.0)
"""Upright: the tube's open-end axis within this of world up, rad."""
AXIS_TOL: Final = scene.CLEARANCE + 0.001
"""In the slot: the tube's lower end at most this far from the slot's axis, m."""
SEAT_TOL: Final = 0.003
"""Seated: the tube's lower end at most this far above the slot's bottom, m."""
MARKS: Final = ("picked", "handed_over", "inserted")
METRICS: Final = (*MARKS, "tube_tilt_rad", "tube_slot_offset_m", "tube_seat_height_m")
"""Each mark as 0 or 1; the tube's open-end axis from world up (0 upright, pi inverted); its lower end's distance
from the target slot's axis and height above the slot's bottom, m."""


def tube_pose(model: mujoco.MjModel, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray]:
    """``(centre [3], unit axis toward the open end [3])`` of the tube."""
    body = model.body(TUBE.name).id
    return data.xpos[body].copy(), data.xmat[body].reshape(3, 3)[:, 2].copy()


def tilt(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """Angle of the tube's open-end axis from world up, rad (0 upright, pi inverted)."""
    return float(np.arccos(np.clip(tube_pose(model, data)[1][2], -1.0, 1.0)))


def lower_end(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """``[3]`` the lower of the tube's two axis end points."""
    c, u = tube_pose(model, data)
    return c - np.sign(u[2] or 1.0) * u * TUBE.length / 2


def slot_offset(model: mujoco.MjModel, data: mujoco.MjData, slot: int = scene.TARGET_SLOT) -> tuple[float, float]:
    """``(distance from slot's axis, height above its bottom)`` of the tube's lower end, m."""
    end, bottom = lower_end(model, data), scene.slot_bottom(model, data, slot)
    return float(np.linalg.norm(end[:2] - bottom[:2])), float(end[2] - bottom[2])


def inserted(model: mujoco.MjModel, data: mujoco.MjData) -> bool:
    """Upright in the target slot, its lower end on the slot's axis and at its bottom (hands not considered)."""
    off, height = slot_offset(model, data)
    return bool(tilt(model, data) <= UPRIGHT_TILT and off <= AXIS_TOL and height <= SEAT_TOL)


@register_task
class TubeRearranging(SimTask):
    """Move the tube from its source slot to the target slot, upright, right hand to left hand.

    Args:
        sim: a simulator on the ``tubes`` scene (default: a new one).
        expert_config: the expert's settings (default :class:`TubeExpertConfig`).
    """

    name = "tube_rearranging"
    hands = ("left", "right")

    def __init__(self, sim: Simulator | None = None, expert_config: TubeExpertConfig | None = None) -> None:
        super().__init__(sim if sim is not None else Simulator(SCENE))
        self.expert_config = expert_config or TubeExpertConfig()
        m = self.sim.model
        self._tube = m.body(TUBE.name).id
        self._hand_bodies = {s: _hand_bodies(m, s) for s in ("left", "right")}
        self.marks = dict.fromkeys(MARKS, False)

    def reset(self, seed: int) -> SimState:
        self.marks = dict.fromkeys(MARKS, False)
        return self.sim.reset(seed)

    def touching(self) -> set[str]:
        """The hands (``left``/``right``) whose links touch the tube now."""
        d, m = self.sim.data, self.sim.model
        out: set[str] = set()
        for c in d.contact[: d.ncon]:
            b1, b2 = m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]
            other = b2 if b1 == self._tube else b1 if b2 == self._tube else -1
            out |= {s for s, bodies in self._hand_bodies.items() if other in bodies}
        return out

    def update(self) -> None:
        m, d = self.sim.model, self.sim.data
        hands, low = self.touching(), lower_end(m, d)[2]
        self.marks["picked"] |= bool("right" in hands and low > scene.RACK_TOP)
        self.marks["handed_over"] |= bool(hands == {"left"} and low > scene.RACK_TOP)
        self.marks["inserted"] = self.success()

    def success(self) -> bool:
        return inserted(self.sim.model, self.sim.data) and not self.touching()

    def progress(self) -> float:
        if self.success():
            return 1.0
        return sum(self.marks[k] for k in MARKS[:2]) / len(MARKS)

    def metrics(self) -> dict[str, float]:
        m, d = self.sim.model, self.sim.data
        off, height = slot_offset(m, d)
        marks = {k: float(self.marks[k]) for k in MARKS[:2]} | {"inserted": float(self.success())}
        return marks | {"tube_tilt_rad": tilt(m, d), "tube_slot_offset_m": off, "tube_seat_height_m": height}

    def expert(self, seed: int) -> Expert:
        """The scripted rearrangement (deterministic: ``seed`` only chose the scene)."""
        return TubeExpert(self.sim, self.expert_config)


def _hand_bodies(model: mujoco.MjModel, side: str) -> frozenset[int]:
    """Body ids of ``side``'s hand: the palm body and every finger link under it."""
    root = model.body(f"{side}_hand").id
    return frozenset(i for i in range(model.nbody) if _under(model, i, root))


def _under(model: mujoco.MjModel, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = int(model.body_parentid[body])
    return False


__all__ = ["MAX_STEPS", "METRICS", "SCENE", "TubeRearranging", "inserted", "lower_end", "tilt"]

"""``gear_assembling``: the right hand picks three gears in turn and puts each on its own shaft (DESIGN §11).

A gear is seated when its axis is on its shaft's (within the clearance plus 1 mm) and its bottom is within
2 mm of the plate the shaft stands on. Progress is gears seated / 3; success is all three seated.

The expert (:class:`GearExpert`) drives the right arm by IK on the palm site and the hand by a top-down
tripod pinch, through joint targets only. It stands the held gear upright by turning the palm, then inserts
under a force guard: it descends slowly, estimates the vertical contact force from the arm joint torques (and
the fingertip wrenches), and when resistance rises before the seat it backs off and tries the next point of a
spiral around the shaft.
"""

from __future__ import annotations

from typing import Final

import mujoco
import numpy as np

from sim.objects import get_gear
from sim.scenes import gears as scene
from sim.simulator import SimState, Simulator
from sim.tasks import register_task
from sim.tasks.base import Expert, ExpertCommand, SimTask
from sim.tasks.gear_expert import GearExpert, GearExpertConfig

SCENE: Final = "gears"
MAX_STEPS: Final = 3000
"""Step limit at the 50 Hz control rate (60 s)."""
SEAT_TOL: Final = 0.002
"""A gear is seated when its bottom is at most this far above its shaft's base, m."""
AXIS_TOL: Final = scene.CLEARANCE + 0.001
"""A gear is on its shaft when its axis is at most this far from the shaft's, m."""
METRICS: Final = ("gears_seated", *(f"{g}_depth_m" for g in scene.GEAR_NAMES))
"""``gears_seated`` (0..3) and how far each gear has gone down its shaft (0 off the shaft, the shaft length seated)."""


def gear_pose(model: mujoco.MjModel, data: mujoco.MjData, gear: str) -> tuple[np.ndarray, np.ndarray]:
    """``(centre [3], axis [3])`` of ``gear`` in the world."""
    body = model.body(gear).id
    return data.xpos[body].copy(), data.xmat[body].reshape(3, 3)[:, 2].copy()


def seat_height(model: mujoco.MjModel, data: mujoco.MjData, gear: str) -> float:
    """Height of ``gear``'s lowest bore point above its shaft's base, m (0 when seated flat)."""
    centre, axis = gear_pose(model, data, gear)
    return float(centre[2] - abs(axis[2]) * get_gear(gear).height / 2 - scene.PLATE_TOP)


def on_shaft(model: mujoco.MjModel, data: mujoco.MjData, gear: str) -> bool:
    """Whether ``gear``'s centre is over its own shaft's axis (within :data:`AXIS_TOL`)."""
    centre, _ = gear_pose(model, data, gear)
    shaft = np.array(scene.SHAFT_XY[scene.GEAR_NAMES.index(gear)])
    return bool(np.linalg.norm(centre[:2] - shaft) <= AXIS_TOL)


def insertion_depth(model: mujoco.MjModel, data: mujoco.MjData, gear: str) -> float:
    """How far ``gear`` has gone down its own shaft, m: ``0`` off the shaft or above it, the shaft's length seated."""
    if not on_shaft(model, data, gear):
        return 0.0
    return float(np.clip(scene.SHAFT_LENGTH - seat_height(model, data, gear), 0.0, scene.SHAFT_LENGTH))


def seated(model: mujoco.MjModel, data: mujoco.MjData, gear: str) -> bool:
    """Whether ``gear`` sits on its own shaft within :data:`SEAT_TOL` of the base."""
    return on_shaft(model, data, gear) and seat_height(model, data, gear) <= SEAT_TOL


@register_task
class GearAssembling(SimTask):
    """Three gears of different sizes, each onto its own shaft, right hand only.

    Args:
        sim: a simulator on the ``gears`` scene (default: a new one).
        expert_config: the expert's settings (default :class:`GearExpertConfig`).
    """

    name = "gear_assembling"

    def __init__(self, sim: Simulator | None = None, expert_config: GearExpertConfig | None = None) -> None:
        super().__init__(sim if sim is not None else Simulator(SCENE))
        self.expert_config = expert_config or GearExpertConfig()

    def reset(self, seed: int) -> SimState:
        return self.sim.reset(seed)

    def gears_seated(self) -> int:
        return sum(seated(self.sim.model, self.sim.data, g) for g in scene.GEAR_NAMES)

    def success(self) -> bool:
        return self.gears_seated() == len(scene.GEAR_NAMES)

    def progress(self) -> float:
        return self.gears_seated() / len(scene.GEAR_NAMES)

    def metrics(self) -> dict[str, float]:
        m, d = self.sim.model, self.sim.data
        return {"gears_seated": float(self.gears_seated())} | {
            f"{g}_depth_m": insertion_depth(m, d, g) for g in scene.GEAR_NAMES
        }

    def expert(self, seed: int) -> Expert:
        return GearExpert(self.sim, self.expert_config)


__all__ = ["MAX_STEPS", "METRICS", "SCENE", "ExpertCommand", "GearAssembling", "seat_height", "seated"]

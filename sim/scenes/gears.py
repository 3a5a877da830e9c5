"""``gears``: the tabletop robot and table with a base plate of three shafts and three free gears, one per shaft.

Each gear's bore is a ring of boxes (:func:`sim.objects.gear_body`) and each shaft a cylinder 1 mm narrower in
radius than its gear's bore, so the clearance is real geometry: a gear off the shaft's axis by more than that
rests on the shaft's flat top.
"""

from __future__ import annotations

from typing import Final

import mujoco
import numpy as np

from sim.objects import GEARS, gear_body, get_gear
from sim.scenes.tabletop import TABLE_TOP, reset_robot, tabletop_xml

GEAR_NAMES: Final = tuple(GEARS)
"""Gear ``i`` goes on shaft ``i``."""
CLEARANCE: Final = 0.001
"""Radial bore clearance, m."""
PLATE_CENTER: Final = (0.62, 0.08)
PLATE_HALF: Final = (0.15, 0.04, 0.006)
PLATE_TOP: Final = TABLE_TOP + 2 * PLATE_HALF[2]
SHAFT_LENGTH: Final = 0.03
SHAFT_XY: Final = ((0.52, 0.08), (0.62, 0.08), (0.72, 0.08))
SPAWN_X: Final = (0.50, 0.72)
SPAWN_Y: Final = (-0.30, -0.12)
SPAWN_GAP: Final = 0.10
"""Least centre distance between two gears at reset, m (room for the hand)."""


def shaft_name(gear: str) -> str:
    return f"{gear}_shaft"


def shaft_radius(gear: str) -> float:
    return get_gear(gear).bore - CLEARANCE


def _plate() -> str:
    (cx, cy), (hx, hy, hz) = PLATE_CENTER, PLATE_HALF
    out = [
        f'<geom name="gear_plate" class="table" type="box" pos="{cx} {cy} {TABLE_TOP + hz:.5g}" '
        f'size="{hx} {hy} {hz}" rgba="0.3 0.3 0.33 1"/>'
    ]
    for g, (x, y) in zip(GEAR_NAMES, SHAFT_XY, strict=True):
        out.append(
            f'<geom name="{shaft_name(g)}" class="table" type="cylinder" '
            f'pos="{x} {y} {PLATE_TOP + SHAFT_LENGTH / 2:.5g}" '
            f'size="{shaft_radius(g):.5g} {SHAFT_LENGTH / 2:.5g}" rgba="0.75 0.75 0.78 1"/>'
        )
    return "".join(out)


def gears_xml() -> str:
    """MJCF of the gears scene: the tabletop scene with its free objects replaced by the plate and the gears."""
    xml = tabletop_xml()
    cut, end = xml.index('<body name="obj_'), xml.index("</worldbody>")
    assert "<body" not in xml[cut:end].replace('<body name="obj_', ""), "tabletop's objects must close its worldbody"
    gears = "".join(
        gear_body(get_gear(g), f"{0.6:.3g} {-0.3 + 0.1 * i:.3g} {TABLE_TOP + 0.02:.3g}")
        for i, g in enumerate(GEAR_NAMES)
    )
    xml = xml[:cut] + _plate() + gears + xml[end:]
    return xml.replace('model="dexmode_tabletop"', 'model="dexmode_gears"')


def gear_qpos(model: mujoco.MjModel, gear: str) -> slice:
    """The ``[7]`` qpos slice of ``gear``'s free joint."""
    adr = int(model.jnt_qposadr[model.joint(gear).id])
    return slice(adr, adr + 7)


def reset_gears(model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
    """Home pose with small joint noise (as ``tabletop``); gears flat on the table at random spots, random yaw."""
    reset_robot(model, data, rng)
    placed: list[np.ndarray] = []
    for g in GEAR_NAMES:
        for _ in range(200):
            xy = np.array([rng.uniform(*SPAWN_X), rng.uniform(*SPAWN_Y)])
            if all(np.linalg.norm(xy - p) > SPAWN_GAP for p in placed):
                break
        placed.append(xy)
        yaw = rng.uniform(-np.pi, np.pi)
        z = TABLE_TOP + get_gear(g).height / 2 + 0.0005
        data.qpos[gear_qpos(model, g)] = [*xy, z, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    mujoco.mj_forward(model, data)

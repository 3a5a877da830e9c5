"""``tubes``: the tabletop robot and table with a fixed tube rack of seven slots and one free test tube.

The rack is a row of square holes along the world ``y`` axis, built from boxes (a base plate, two long rails
and the separators between the holes), so the clearance is real geometry: each hole's inradius is the tube's
radius plus :data:`CLEARANCE`, and a tube off a hole's axis by more than that rests on the rack's top. The
rack is a mocap body, fixed during an episode; reset jitters its pose. The tube starts inverted (open end
down) in one of the :data:`SOURCE_SLOTS` on the robot's right; :data:`TARGET_SLOT`, on its left, is marked
with a green ring.
"""

from __future__ import annotations

from typing import Final

import mujoco
import numpy as np

from sim.hand import WORLD_CONTYPE
from sim.objects import TUBE, tube_body
from sim.scenes.tabletop import TABLE_TOP, reset_robot, tabletop_xml

CLEARANCE: Final = 0.002
"""Radial clearance of a slot around the tube, m."""
HOLE_HALF: Final = TUBE.radius + CLEARANCE
"""Half width of a square hole, m (its inradius)."""
RACK_CENTER: Final = (0.42, 0.0)
"""The rack's nominal centre on the table, m (reset jitters it by :data:`JITTER_XY` and :data:`JITTER_YAW`)."""
JITTER_XY: Final = 0.01
JITTER_YAW: Final = 0.05
SLOT_Y: Final = (-0.15, -0.10, -0.05, 0.0, 0.05, 0.10, 0.15)
"""Hole centres along the rack's long axis (world ``y`` at zero yaw), m."""
SOURCE_SLOTS: Final = (0, 1, 2)
TARGET_SLOT: Final = 5
BASE: Final = 0.010
"""Base plate thickness: the slots' bottom is this far above the table, m."""
DEPTH: Final = 0.040
"""Hole depth, slot bottom to rack top, m."""
WALL: Final = 0.016
"""Thickness of the two long rails, m."""
SLOT_BOTTOM: Final = TABLE_TOP + BASE
RACK_TOP: Final = SLOT_BOTTOM + DEPTH
RACK_CONTACT: Final = (
    f'<default class="rack"><geom contype="{WORLD_CONTYPE}" conaffinity="0" priority="2" condim="4" '
    'friction="0.5 0.005 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001" rgba="0.85 0.85 0.8 1"/></default>'
)
"""The rack wins every tube contact on priority: low friction (glass on plastic), the objects' stiff solref."""


def slot_site(i: int) -> str:
    return f"slot{i}"


def _rack() -> str:
    """The rack body (mocap) in its own frame: origin at the rack's centre on the table, slots along ``y``."""
    ys = np.array(SLOT_Y)
    half_len = (ys[-1] - ys[0]) / 2 + HOLE_HALF + 0.02
    hx, hz = HOLE_HALF + WALL, DEPTH / 2
    g = [f'<geom class="rack" type="box" pos="0 0 {BASE / 2:.5g}" size="{hx:.5g} {half_len:.5g} {BASE / 2:.5g}"/>']
    for s in (-1, 1):  # the long rails
        g.append(
            f'<geom class="rack" type="box" pos="{s * (HOLE_HALF + WALL / 2):.5g} 0 {BASE + hz:.5g}" '
            f'size="{WALL / 2:.5g} {half_len:.5g} {hz:.5g}"/>'
        )
    walls = [(ys[0] - HOLE_HALF - 0.02, ys[0] - HOLE_HALF), (ys[-1] + HOLE_HALF, ys[-1] + HOLE_HALF + 0.02)]
    walls += [(a + HOLE_HALF, b - HOLE_HALF) for a, b in zip(ys[:-1], ys[1:], strict=True)]  # between the holes
    for lo, hi in walls:
        g.append(
            f'<geom class="rack" type="box" pos="0 {(lo + hi) / 2:.5g} {BASE + hz:.5g}" '
            f'size="{HOLE_HALF:.5g} {(hi - lo) / 2:.5g} {hz:.5g}"/>'
        )
    sites = "".join(f'<site name="{slot_site(i)}" pos="0 {y:.5g} {BASE:.5g}" size="0.003"/>' for i, y in enumerate(ys))
    ring = (
        f'<geom class="object_visual" type="cylinder" pos="0 {SLOT_Y[TARGET_SLOT]:.5g} {BASE + DEPTH:.5g}" '
        f'size="{HOLE_HALF + 0.004:.5g} 0.0006" rgba="0.1 0.8 0.2 1"/>'
    )
    x, y = RACK_CENTER
    return f'<body name="tube_rack" mocap="true" pos="{x} {y} {TABLE_TOP}">{"".join(g)}{sites}{ring}</body>'


def tubes_xml() -> str:
    """MJCF of the tubes scene: the tabletop scene with its free objects replaced by the rack and the tube."""
    xml = tabletop_xml()
    cut, end = xml.index('<body name="obj_'), xml.index("</worldbody>")
    assert "<body" not in xml[cut:end].replace('<body name="obj_', ""), "tabletop's objects must close its worldbody"
    x, y = RACK_CENTER
    tube = tube_body(TUBE, f"{x} {y + SLOT_Y[0]:.4g} {SLOT_BOTTOM + TUBE.length / 2 + 0.001:.4g}", "0 1 0 0")
    xml = xml[:cut] + _rack() + tube + xml[end:]
    xml = xml.replace('<default class="table">', f'{RACK_CONTACT}<default class="table">', 1)
    return xml.replace('model="dexmode_tabletop"', 'model="dexmode_tubes"')


def tube_qpos(model: mujoco.MjModel) -> slice:
    """The ``[7]`` qpos slice of the tube's free joint."""
    adr = int(model.jnt_qposadr[model.joint(TUBE.name).id])
    return slice(adr, adr + 7)


def slot_bottom(model: mujoco.MjModel, data: mujoco.MjData, i: int) -> np.ndarray:
    """``[3]`` world position of slot ``i``'s bottom centre (after ``mj_forward``)."""
    return data.site_xpos[model.site(slot_site(i)).id].copy()


def reset_tubes(model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
    """Home pose with small joint noise; the rack jittered in place and yaw; the tube inverted in a random source."""
    reset_robot(model, data, rng)
    x, y = RACK_CENTER
    dx, dy = rng.uniform(-JITTER_XY, JITTER_XY, size=2)
    yaw = rng.uniform(-JITTER_YAW, JITTER_YAW)
    data.mocap_pos[0] = [x + dx, y + dy, TABLE_TOP]
    data.mocap_quat[0] = [np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    slot = int(rng.choice(SOURCE_SLOTS))
    mujoco.mj_kinematics(model, data)
    bottom = slot_bottom(model, data, slot)
    # inverted: half a turn about the rack's long axis, then the rack's yaw
    quat = np.array([0.0, -np.sin(yaw), np.cos(yaw), 0.0])
    data.qpos[tube_qpos(model)] = [*bottom[:2], bottom[2] + TUBE.length / 2 + 0.0005, *quat]
    mujoco.mj_forward(model, data)

"""``charger``: the tabletop robot and table with a power strip standing on the table and a free wall charger.

The strip stands on its long edge to the robot's right, its socket face vertical and facing ``+y`` (toward the
robot's midline), so the right hand plugs the charger in sideways with its palm down. The socket's two slots
are real geometry: the face around them is built from boxes, each slot :data:`CLEARANCE` wider than a blade on
every side, so a blade off the slot line by more than that meets the face. The slot walls carry a higher
friction than the blades (and win the contact on priority), so a blade pressed against a wall drags.
"""

from __future__ import annotations

from typing import Final

import mujoco
import numpy as np

from services.common import embodiment as emb
from sim import robot
from sim.hand import WORLD_CONTYPE
from sim.objects import CHARGER, charger_body
from sim.scenes.tabletop import TABLE_TOP, tabletop_xml

CLEARANCE: Final = 0.0005
"""Gap between a blade and its slot wall on each side, m (1 mm of play across a slot)."""
SOCKET: Final = (0.60, -0.30, TABLE_TOP + 0.06)
"""Centre of the socket on the strip's face (the face is the plane ``y = SOCKET[1]``), m; the slots sit at
``SOCKET[0] + CHARGER.prong_x``."""
SLOT_DEPTH: Final = 0.020
"""How deep the slots go into the strip, m (the blades are 16 mm long)."""
STRIP_HALF: Final = (0.11, 0.02)
STRIP_TOP: Final = SOCKET[2] + 0.012
"""The strip's housing: half length along ``x`` and half depth along ``y``, m, and the height of its top (just
above the slots, so the hand's little-finger side passes over it)."""
WALL_FRICTION: Final = 1.2
"""Sliding friction of the socket face and slot walls (the blades' is 0.5)."""
INSERT_AXIS: Final = np.array([0.0, -1.0, 0.0])
"""The direction the prongs go into the socket (the face's inward normal)."""
SPAWN_X: Final = (0.50, 0.62)
SPAWN_Y: Final = (-0.14, -0.04)
SPAWN_YAW: Final = 0.25
"""The charger spawns flat, prongs toward the strip (``-y``) within this yaw, rad."""

SOCKET_DEFAULT: Final = f"""
<default class="socket"><geom contype="{WORLD_CONTYPE}" conaffinity="0" priority="2" condim="4"
  friction="{WALL_FRICTION} 0.012 0.0002" solref="0.01 1" solimp="0.95 0.99 0.001" rgba="0.96 0.96 0.94 1"/></default>
"""


def slot_half() -> tuple[float, float]:
    """``(x, z)`` half sizes of one slot's opening, m."""
    px, _, pz = CHARGER.prong_half
    return px + CLEARANCE, pz + CLEARANCE


def prong_tips(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """``[2, 3]`` the two prong tips' centres in the world."""
    body = model.body(CHARGER.name).id
    c, r = data.xpos[body], data.xmat[body].reshape(3, 3)
    return np.array([c + r @ np.array([x, CHARGER.tip_y, CHARGER.prong_z]) for x in CHARGER.prong_x])


def slot_offsets(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """``[2, 3]`` each tip relative to the centre of the slot nearest it (``y``: negative past the face)."""
    slots = np.array([[SOCKET[0] + x, SOCKET[1], SOCKET[2]] for x in CHARGER.prong_x])
    tips = prong_tips(model, data)
    nearest = np.argmin(np.abs(tips[:, None, 0] - slots[None, :, 0]), axis=1)
    return tips - slots[nearest]


def insertion_depth(model: mujoco.MjModel, data: mujoco.MjData) -> float:
    """How deep the shallower prong is in its slot, m: 0 when a tip is outside the slots or before the face."""
    off = slot_offsets(model, data)
    ox, oz = slot_half()
    inside = (np.abs(off[:, 0]) <= ox + 1e-4) & (np.abs(off[:, 2]) <= oz + 1e-4)
    if not inside.all():
        return 0.0
    return float(np.clip((off[:, 1] * INSERT_AXIS[1]).min(), 0.0, SLOT_DEPTH))


def _box(name: str, lo: tuple[float, float, float], hi: tuple[float, float, float], rgba: str = "") -> str:
    """A ``socket`` box geom spanning world corners ``lo`` to ``hi``."""
    c = [(a + b) / 2 for a, b in zip(lo, hi, strict=True)]
    h = [(b - a) / 2 for a, b in zip(lo, hi, strict=True)]
    colour = f' rgba="{rgba}"' if rgba else ""
    return (
        f'<geom name="{name}" class="socket" type="box" pos="{c[0]:.5g} {c[1]:.5g} {c[2]:.5g}" '
        f'size="{h[0]:.5g} {h[1]:.5g} {h[2]:.5g}"{colour}/>'
    )


def strip_geoms() -> str:
    """The strip: a solid back and a front plate ``SLOT_DEPTH`` thick with the two slot openings cut out."""
    (sx, sy, sz), (hx, hy) = SOCKET, STRIP_HALF
    ox, oz = slot_half()
    front, back, x0, x1, z0, z1 = sy - SLOT_DEPTH, sy - 2 * hy, sx - hx, sx + hx, TABLE_TOP, STRIP_TOP
    out = [
        _box("strip_back", (x0, back, z0), (x1, front, z1)),
        _box("strip_above", (x0, front, sz + oz), (x1, sy, z1)),
        _box("strip_below", (x0, front, z0), (x1, sy, sz - oz)),
    ]
    edges = [x0, *(e for x in CHARGER.prong_x for e in (sx + x - ox, sx + x + ox)), x1]
    for i, (a, b) in enumerate(zip(edges[::2], edges[1::2], strict=True)):
        out.append(_box(f"strip_wall{i}", (a, front, sz - oz), (b, sy, sz + oz)))
    # a dark plate just behind each opening, drawn only, so the slots read as holes
    out += [
        f'<geom type="box" contype="0" conaffinity="0" pos="{sx + x:.5g} {front + 0.0005:.5g} {sz:.5g}" '
        f'size="{ox:.5g} 0.0004 {oz:.5g}" rgba="0.1 0.1 0.1 1"/>'
        for x in CHARGER.prong_x
    ]
    return "".join(out)


def charger_xml() -> str:
    """MJCF of the charger scene: the tabletop scene with its free objects replaced by the strip and the charger."""
    xml = tabletop_xml()
    cut, end = xml.index('<body name="obj_'), xml.index("</worldbody>")
    assert "<body" not in xml[cut:end].replace('<body name="obj_', ""), "tabletop's objects must close its worldbody"
    z = TABLE_TOP + CHARGER.body_half[2]
    xml = xml[:cut] + strip_geoms() + charger_body(CHARGER, f"0.55 -0.1 {z:.4g}") + xml[end:]
    xml = xml.replace('<default class="table">', f'{SOCKET_DEFAULT}<default class="table">', 1)
    return xml.replace('model="dexmode_tabletop"', 'model="dexmode_charger"')


def charger_qpos(model: mujoco.MjModel) -> slice:
    """The ``[7]`` qpos slice of the charger's free joint."""
    adr = int(model.jnt_qposadr[model.joint(CHARGER.name).id])
    return slice(adr, adr + 7)


def _reset_robot(model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
    """Home pose with joint noise of 0.02 rad, targets on it (as ``tabletop`` and ``gears``)."""
    mujoco.mj_resetData(model, data)
    home = np.array(robot.home_pose())
    for i, name in enumerate(emb.JOINT_NAMES):
        j = model.joint(name).id
        q = np.clip(home[i] + rng.uniform(-0.02, 0.02), *model.jnt_range[j])
        data.qpos[model.jnt_qposadr[j]] = q
        data.ctrl[i] = q


def reset_charger(model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
    """Home pose with small joint noise (as ``tabletop``); the charger flat at a random spot and yaw."""
    _reset_robot(model, data, rng)
    xy = np.array([rng.uniform(*SPAWN_X), rng.uniform(*SPAWN_Y)])
    yaw = rng.uniform(-SPAWN_YAW, SPAWN_YAW)
    z = TABLE_TOP + CHARGER.body_half[2] + 0.0005
    data.qpos[charger_qpos(model)] = [*xy, z, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    mujoco.mj_forward(model, data)

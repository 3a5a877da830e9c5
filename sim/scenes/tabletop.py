"""``tabletop``: the full robot at a table with a few free objects to grasp."""

from __future__ import annotations

from typing import Final

import mujoco
import numpy as np

from services.common import embodiment as emb
from sim import robot
from sim.hand import WORLD_CONTYPE
from sim.objects import OBJECT_DEFAULTS, get_object, object_body

TABLE_TOP: Final = 0.74
TABLE_CENTER: Final = (0.62, 0.0)
TABLE_HALF: Final = (0.3, 0.55)
TABLE_OBJECTS: Final = ("cube", "can", "apple", "tennis")
SPAWN_X: Final = (0.5, 0.7)
SPAWN_Y: Final = (-0.3, 0.3)


def tabletop_xml() -> str:
    """MJCF of the tabletop scene."""
    cx, cy = TABLE_CENTER
    hx, hy = TABLE_HALF
    legs = "".join(
        f'<geom class="table" type="box" pos="{cx + sx * (hx - 0.04):.4g} {cy + sy * (hy - 0.04):.4g} '
        f'{TABLE_TOP / 2:.4g}" size="0.025 0.025 {TABLE_TOP / 2:.4g}"/>'
        for sx in (-1, 1)
        for sy in (-1, 1)
    )
    objs = "".join(
        object_body(get_object(o), f"obj_{o}", f"{0.5:.3g} {(-0.24 + 0.16 * i):.3g} {TABLE_TOP + 0.06:.3g}")
        for i, o in enumerate(TABLE_OBJECTS)
    )
    return f"""<mujoco model="dexmode_tabletop">
<compiler angle="radian" autolimits="true"/>
<option timestep="{robot.ROBOT_TIMESTEP}" integrator="implicitfast" cone="pyramidal" impratio="10"
  iterations="30" ls_iterations="10"/>
<size memory="16M"/>
<visual><global offwidth="1280" offheight="960"/><quality shadowsize="0" offsamples="0"/>
  <headlight ambient="0.35 0.35 0.35" diffuse="0.5 0.5 0.5"/></visual>
<default>{robot.ROBOT_DEFAULTS}{OBJECT_DEFAULTS}
<default class="table"><geom contype="{WORLD_CONTYPE}" conaffinity="0" rgba="0.55 0.38 0.24 1"/></default>
</default>
<asset><texture name="grid" type="2d" builtin="checker" rgb1="0.45 0.47 0.5" rgb2="0.38 0.4 0.43" width="256"
  height="256"/><material name="grid" texture="grid" texrepeat="10 10"/></asset>
<worldbody>
<light pos="0.6 0 2.5" dir="0 0 -1" diffuse="0.6 0.6 0.6"/>
<light pos="-0.5 0.8 2.0" dir="0.4 -0.4 -1" diffuse="0.3 0.3 0.3"/>
<geom name="floor" type="plane" size="3 3 0.05" material="grid" contype="{WORLD_CONTYPE}" conaffinity="0"/>
<geom name="table" class="table" type="box" pos="{cx} {cy} {TABLE_TOP - 0.02}" size="{hx} {hy} 0.02"/>
{legs}
<camera name="overview" pos="1.9 -1.3 1.7" xyaxes="0.56 0.83 0 -0.37 0.25 0.9" fovy="45"/>
{robot.robot_body()}
{objs}
</worldbody>
<actuator>{robot.robot_actuators()}</actuator>
<sensor>{robot.robot_sensors()}</sensor>
</mujoco>"""


def reset_robot(model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
    """Every scene's robot reset: the home pose with joint noise of 0.02 rad, the targets on it."""
    mujoco.mj_resetData(model, data)
    home = np.array(robot.home_pose())
    for i, name in enumerate(emb.JOINT_NAMES):
        j = model.joint(name)
        q = np.clip(home[i] + rng.uniform(-0.02, 0.02), *model.jnt_range[j.id])
        data.qpos[model.jnt_qposadr[j.id]] = q
        data.ctrl[i] = q


def reset_tabletop(model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
    """Home pose with small joint noise; objects at random non-overlapping spots with random yaw."""
    reset_robot(model, data, rng)
    placed: list[np.ndarray] = []
    for o in TABLE_OBJECTS:
        r = get_object(o).radius
        for _ in range(100):
            xy = np.array([rng.uniform(*SPAWN_X), rng.uniform(*SPAWN_Y)])
            if all(np.linalg.norm(xy - p) > 0.11 for p in placed):
                break
        placed.append(xy)
        yaw = rng.uniform(-np.pi, np.pi)
        z = TABLE_TOP + (1.8 * r if o == "can" else r) + 0.002
        adr = model.jnt_qposadr[model.joint(f"obj_{o}").id]
        data.qpos[adr : adr + 7] = [*xy, z, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    mujoco.mj_forward(model, data)

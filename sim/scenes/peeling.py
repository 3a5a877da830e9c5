"""``peeling``: the tabletop robot with an apple in the left palm and a Y-peeler standing in a holder by the right.

The reset puts the left arm in :data:`LEFT_ARM_HOLD` (palm up in front of the chest, fingers pointing forward
and to the right), drops the apple onto the palm, closes the left fingers on it and lets it settle: the
episode starts with the apple held. The peeler stands handle-down in a socket on a post, its blade bar at
the top along world x, where the right hand can wrap around the handle from the robot's right.
"""

from __future__ import annotations

from typing import Final

import mujoco
import numpy as np

from services.common import embodiment as emb
from sim import robot
from sim.objects import PEELER, get_object, object_body, peeler_body
from sim.scenes import inhand
from sim.scenes.tabletop import TABLE_TOP, tabletop_xml

APPLE: Final = "apple"
"""The apple's body, free joint and core geom."""
LEFT_ARM_HOLD: Final = (-0.1565, -0.4, -0.0356, -0.9625, 1.3665, -0.5125, -0.4512)
"""Left arm joints that put the left palm site at (0.36, 0.05, 0.97), palm up, fingers 15° left of forward, so
the fingertips stand on the apple's far side from the right hand (solved once by damped least squares on the
arm alone, torso upright)."""
TURN_RANGE: Final = (-1.55, 0.2)
"""How far the left arm turns the palm (and the apple) about the vertical from :data:`LEFT_ARM_HOLD`, rad
(−95° to +15° by IK on the arm, less a margin)."""
HOLDER_XY: Final = (0.39, -0.198)
"""The peeler's handle axis, m: 2.2 cm out of the right palm site when that is at (0.38, −0.22), facing +y."""
HOLDER_TOP: Final = TABLE_TOP + 0.06
"""The post's top, where the handle's end rests, m."""
SOCKET_DEPTH: Final = 0.03
SOCKET_GAP: Final = 0.0015
"""Play between the handle and the socket's walls, m (the flat handle keys its yaw to within about 15°)."""
SETTLE_S: Final = 0.4


def _holder() -> str:
    x, y = HOLDER_XY
    hx, hy = (h + SOCKET_GAP for h in PEELER.handle_half_extent)
    out = [
        f'<geom name="peeler_post" class="table" type="box" pos="{x} {y} {(TABLE_TOP + HOLDER_TOP) / 2:.4g}" '
        f'size="0.02 0.02 {(HOLDER_TOP - TABLE_TOP) / 2:.4g}" rgba="0.3 0.3 0.33 1"/>'
    ]
    zc = HOLDER_TOP + SOCKET_DEPTH / 2
    for dx, dy, sx, sy in ((hx + 0.003, 0, 0.003, hy + 0.006), (-hx - 0.003, 0, 0.003, hy + 0.006),
                           (0, hy + 0.003, hx, 0.003), (0, -hy - 0.003, hx, 0.003)):  # fmt: skip
        out.append(
            f'<geom class="table" type="box" pos="{x + dx:.4g} {y + dy:.4g} {zc:.4g}" '
            f'size="{sx:.4g} {sy:.4g} {SOCKET_DEPTH / 2:.4g}" rgba="0.3 0.3 0.33 1"/>'
        )
    return "".join(out)


def peeling_xml() -> str:
    """MJCF of the peeling scene: the tabletop scene with its free objects replaced by the apple and the peeler."""
    xml = tabletop_xml()
    cut, end = xml.index('<body name="obj_'), xml.index("</worldbody>")
    x, y = HOLDER_XY
    bodies = object_body(get_object(APPLE), APPLE, "0.3 0.15 1.0") + peeler_body(PEELER, f"{x} {y} {HOLDER_TOP}")
    cam = '<camera name="peel_close" pos="0.75 -0.25 1.15" xyaxes="0.55 0.83 0 -0.3 0.2 0.93" fovy="40"/>'
    xml = xml[:cut] + _holder() + bodies + cam + xml[end:]
    return xml.replace('model="dexmode_tabletop"', 'model="dexmode_peeling"')


def free_qpos(model: mujoco.MjModel, body: str) -> slice:
    """The ``[7]`` qpos slice of ``body``'s free joint."""
    adr = int(model.jnt_qposadr[model.joint(body).id])
    return slice(adr, adr + 7)


def _set_robot(model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
    """Home pose with 0.02 rad of joint noise, the left arm at :data:`LEFT_ARM_HOLD`, the left hand open."""
    home = np.array(robot.home_pose())
    home[emb.LEFT_ARM] = LEFT_ARM_HOLD
    home[emb.LEFT_HAND] = 0.0
    for i, name in enumerate(emb.JOINT_NAMES):
        j = model.joint(name).id
        noise = rng.uniform(-0.02, 0.02) if i not in range(*emb.LEFT_ARM.indices(emb.STATE_DIM)) else 0.0
        q = np.clip(home[i] + noise, *model.jnt_range[j])
        data.qpos[model.jnt_qposadr[j]] = q
        data.ctrl[i] = q


def _apple_rest(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """Where the apple is dropped: as in the in-hand scene, on the palm behind the knuckles (world, m)."""
    site = model.site("left_palm_center").id
    rot, pos = data.site_xmat[site].reshape(3, 3), data.site_xpos[site]
    r = get_object(APPLE).radius
    back = inhand.GRASPS[APPLE].back
    return pos + rot @ np.array([0.094 - back * r - 0.055, 0.0, r + 0.001])


def reset_peeling(model: mujoco.MjModel, data: mujoco.MjData, rng: np.random.Generator) -> None:
    """The robot posed (small noise), the apple dropped on the left palm with a random yaw and held, the peeler in
    its holder; ``SETTLE_S`` of physics with the left fingers closing on the apple."""
    mujoco.mj_resetData(model, data)
    _set_robot(model, data, rng)
    mujoco.mj_forward(model, data)
    yaw = rng.uniform(-np.pi, np.pi)
    rest = _apple_rest(model, data) + np.array([*rng.uniform(-0.002, 0.002, size=2), 0.0])
    data.qpos[free_qpos(model, APPLE)] = [*rest, np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)]
    x, y = HOLDER_XY
    data.qpos[free_qpos(model, "peeler")] = [x, y, HOLDER_TOP + 0.0005, 1.0, 0.0, 0.0, 0.0]
    mujoco.mj_forward(model, data)
    grip = inhand.grasp_pose(APPLE)
    nstep = max(1, round(SETTLE_S / model.opt.timestep))
    for a in np.linspace(0.1, 1.0, 10):  # close the fingers over the first half of the settle time
        data.ctrl[emb.LEFT_HAND] = a * grip
        mujoco.mj_step(model, data, max(1, nstep // 20))
    mujoco.mj_step(model, data, nstep // 2)
    data.time = 0.0

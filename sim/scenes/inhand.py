"""In-hand scenes ``inhand/{pingpong,tennis,apple}``: one right hand, palm up, an object in it.

The hand is welded to the world with its palm facing +z, fingers along +x. ``reset`` samples a
grasp (open hand, object dropped onto the palm, fingers closing on it under PD) and keeps it only
if the object comes to rest in the hand; rotation is the angle accumulated about a commanded axis
since reset (from quaternion increments, so it counts past ±π); drop detection is geometric.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import mujoco
import numpy as np

from services.common import embodiment as emb
from sim import hand
from sim.objects import OBJECT_DEFAULTS, ObjectSpec, get_object, object_body

INHAND_TIMESTEP: Final = 0.005
"""5 ms: a 22-DoF capsule hand with armature-stabilised PD and stiff object contacts is stable here,
and it costs 2.5× less than the robot's 2 ms; 10 substeps give 20 Hz control."""
HAND_POS: Final = np.array([0.0, 0.0, 0.25])
SIDE: Final = "right"
OBJECT: Final = "object"

AXES: Final = emb.ROTATION_AXES
"""Rotation axes by name (the contract's, ``services.common.embodiment.ROTATION_AXES``)."""


@dataclass(frozen=True)
class GraspSpec:
    """Default grasp of one object: where it is dropped and how the hand closes on it.

    Attributes:
        back: drop point behind the MCP line, in object radii (the fingers then push it into
            the heel of the palm, where it settles).
        curl: multiplier of ``hand.DEFAULT_GRASP`` for the four fingers.
        fan: how far the fingers spread (index toward the thumb, ring/pinky away).
        thumb: (cmc_fe sweep, cmc_aa lift, mcp_fe = ip curl), rad.
    """

    back: float = 0.5
    curl: float = 2.0
    fan: float = 0.0
    thumb: tuple[float, float, float] = (0.2, 0.8, 0.8)


GRASPS: Final[dict[str, GraspSpec]] = {
    "pingpong": GraspSpec(curl=2.0, fan=0.0, thumb=(0.2, 1.2, 0.8)),
    "tennis": GraspSpec(curl=2.0, fan=1.0),
    "apple": GraspSpec(curl=1.6, fan=1.0),
}
"""Found by a grid search: the most fingertips on the object while it stays in the hand at 0.6×
its friction (tennis and ping-pong: four fingertips, apple: three and the thumb)."""
_FAN: Final = {"index_mcp_aa": 0.2, "ring_mcp_aa": -0.15, "pinky_mcp_aa": -0.3, "pinky_cmc": 0.3}


def axis_vector(axis: str) -> np.ndarray:
    try:
        return np.array(AXES[axis])
    except KeyError:
        raise KeyError(f"unknown axis {axis!r}; choose from {list(AXES)}") from None


def rest_position(spec: ObjectSpec, scale: float = 1.0) -> np.ndarray:
    """World position where the object is dropped onto the palm at reset."""
    r = spec.radius * scale
    back = GRASPS.get(spec.name, GraspSpec()).back
    return HAND_POS + np.array([0.094 - back * r, 0.0, hand.PALM_HALF_THICKNESS + r + 0.001])


def grasp_pose(obj: str) -> np.ndarray:
    """The default 22 hand-joint targets for ``obj`` (contract order), inside the joint ranges."""
    g = GRASPS.get(obj, GraspSpec())
    thumb = {"thumb_cmc_fe": g.thumb[0], "thumb_cmc_aa": g.thumb[1], "thumb_mcp_fe": g.thumb[2], "thumb_ip": g.thumb[2]}
    q = []
    for s in emb.HAND_JOINT_SUFFIXES:
        spec = hand.JOINT_SPECS[s]
        v = thumb.get(s, hand.DEFAULT_GRASP[s] * g.curl + g.fan * _FAN.get(s, 0.0))
        q.append(np.clip(v, spec.lo, spec.hi))
    return np.array(q)


def inhand_xml(obj: str, scale: float = 1.0, side: emb.Side = SIDE) -> str:
    """MJCF of the in-hand scene for object ``obj`` at ``scale`` (``side="left"``: the mirror-image stand)."""
    spec = get_object(obj)
    p = rest_position(spec, scale)
    cam = '<camera name="inhand" pos="0.23 -0.143 0.405" xyaxes="0.57 0.82 0 -0.42 0.29 0.86" fovy="45"/>'
    return f"""<mujoco model="inhand_{obj}">
<compiler angle="radian" autolimits="true"/>
<option timestep="{INHAND_TIMESTEP}" integrator="implicitfast" cone="pyramidal" impratio="10"
  iterations="20" ls_iterations="8"><flag warmstart="enable"/></option>
<size memory="2M"/>
<visual><global offwidth="640" offheight="480"/><quality shadowsize="0" offsamples="0"/></visual>
<default>{hand.HAND_DEFAULTS}{OBJECT_DEFAULTS}</default>
<asset><texture name="grid" type="2d" builtin="checker" rgb1="0.45 0.47 0.5" rgb2="0.38 0.4 0.43" width="256"
  height="256"/><material name="grid" texture="grid" texrepeat="8 8"/></asset>
<worldbody>
<light pos="0.3 -0.3 1.2" dir="-0.2 0.2 -1" diffuse="0.8 0.8 0.8"/>
<light pos="-0.3 0.3 1.0" dir="0.2 -0.2 -1" diffuse="0.4 0.4 0.4"/>
<geom name="floor" type="plane" size="1 1 0.05" material="grid" contype="{hand.WORLD_CONTYPE}" conaffinity="0"/>
{cam}
{hand.hand_body(side, pos=" ".join(map(str, HAND_POS)))}
{object_body(spec, OBJECT, " ".join(f"{x:.5g}" for x in p), scale)}
</worldbody>
<actuator>{hand.hand_actuators(side)}</actuator>
<sensor>{hand.hand_sensors(side)}</sensor>
</mujoco>"""


@dataclass(frozen=True)
class InHandIndex:
    """Addresses into a compiled in-hand model (hand joints are contiguous, then the object)."""

    hand_qpos: slice
    hand_dof: slice
    obj_qpos: slice
    obj_dof: slice
    obj_body: int
    obj_geoms: tuple[int, ...]
    palm_site: int
    tip_sensors: slice  # 30 values: thumb..pinky × [force 3, torque 3]

    @staticmethod
    def of(model: mujoco.MjModel, side: emb.Side = SIDE) -> InHandIndex:
        names = emb.hand_joint_names(side)
        jids = [model.joint(n).id for n in names]
        qadr = [int(model.jnt_qposadr[j]) for j in jids]
        assert qadr == list(range(qadr[0], qadr[0] + emb.HAND_DOF)), "hand joints must be contiguous"
        dadr = int(model.jnt_dofadr[jids[0]])
        oj = model.joint(OBJECT).id
        oq, od = int(model.jnt_qposadr[oj]), int(model.jnt_dofadr[oj])
        body = model.body(OBJECT).id
        geoms = tuple(int(g) for g in np.flatnonzero(model.geom_bodyid == body))
        s0 = model.sensor(f"{emb.fingertip_name(side, 'thumb')}_force").id
        adr = int(model.sensor_adr[s0])
        return InHandIndex(
            hand_qpos=slice(qadr[0], qadr[0] + emb.HAND_DOF),
            hand_dof=slice(dadr, dadr + emb.HAND_DOF),
            obj_qpos=slice(oq, oq + 7),
            obj_dof=slice(od, od + 6),
            obj_body=body,
            obj_geoms=geoms,
            palm_site=model.site(f"{side}_palm_center").id,
            tip_sensors=slice(adr, adr + emb.TACTILE_PER_HAND),
        )


def random_quat(rng: np.random.Generator) -> np.ndarray:
    """Uniform random unit quaternion (w, x, y, z)."""
    u = rng.normal(size=4)
    return u / np.linalg.norm(u)


def upright_quat(rng: np.random.Generator, max_tilt: float) -> np.ndarray:
    """Random yaw, then a tilt of at most ``max_tilt`` about a random horizontal axis (w, x, y, z)."""
    yaw = rng.uniform(-np.pi, np.pi)
    qz = np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])
    a, tilt = rng.uniform(-np.pi, np.pi), rng.uniform(0.0, max_tilt)
    qt = np.array([np.cos(tilt / 2), np.sin(tilt / 2) * np.cos(a), np.sin(tilt / 2) * np.sin(a), 0.0])
    return quat_mul(qt, qz)


def dropped(obj_pos: np.ndarray, radius: float | np.ndarray) -> np.ndarray:
    """True where the object left the hand: below the palm surface or > 12 cm from the palm centre.

    Args:
        obj_pos: ``[..., 3]`` world positions; radius: object radius (m), broadcastable.
    """
    top = HAND_POS[2] + hand.PALM_HALF_THICKNESS
    centre = HAND_POS + np.array([0.07, 0.0, hand.PALM_HALF_THICKNESS])
    below = obj_pos[..., 2] < top + 0.5 * np.asarray(radius) - 0.01
    away = np.linalg.norm(obj_pos - centre, axis=-1) > 0.12
    return below | away


def sample_grasp(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    idx: InHandIndex,
    target: np.ndarray,
    rest: np.ndarray,
    radius: float,
    rng: np.random.Generator,
    *,
    joint_noise: float = 0.08,
    pos_noise: float = 0.004,
    settle_s: float = 0.4,
    attempts: int = 8,
    upright: float | None = None,
    squeeze: float = 0.12,
) -> tuple[np.ndarray, bool]:
    """Sample a grasp and keep it only if stable; returns (the hand targets used, stable).

    Each attempt opens the hand, drops the object onto the palm with a random orientation,
    closes the fingers on the noisy targets, then holds them where they stopped plus at most
    ``squeeze`` rad further, and lets it settle. The last attempt uses no noise.
    ``upright`` (rad) samples a random yaw with at most that tilt instead of a uniform orientation
    (for objects with a natural resting side, e.g. the apple).
    """
    nstep = max(1, round(settle_s / model.opt.timestep))
    for k in range(attempts):
        noisy = k < attempts - 1
        q = target + (rng.uniform(-joint_noise, joint_noise, size=target.shape) if noisy else 0.0)
        q = np.clip(q, model.jnt_range[model.actuator_trnid[:, 0], 0], model.jnt_range[model.actuator_trnid[:, 0], 1])
        mujoco.mj_resetData(model, data)
        data.qpos[idx.hand_qpos] = 0.0  # open flat hand: the dropped object cannot start inside a finger
        p = rest + (np.array([*rng.uniform(-pos_noise, pos_noise, size=2), 0.0]) if noisy else 0.0)
        quat = random_quat(rng) if upright is None else upright_quat(rng, upright)
        data.qpos[idx.obj_qpos] = np.concatenate([p, quat])
        mujoco.mj_forward(model, data)
        for a in np.linspace(0.1, 1.0, 10):  # close the fingers over the first half of the settle time
            data.ctrl[:] = a * q
            mujoco.mj_step(model, data, max(1, nstep // 20))
        mujoco.mj_step(model, data, nstep // 4)
        # relax: hold where the fingers stopped plus a bounded squeeze (a gentle, repeatable grip)
        qa = data.qpos[idx.hand_qpos]
        q = qa + np.clip(q - qa, -squeeze, squeeze)
        data.ctrl[:] = q
        mujoco.mj_step(model, data, nstep // 4)
        pos = data.qpos[idx.obj_qpos][:3]
        speed = np.linalg.norm(data.qvel[idx.obj_dof][:3])
        spin = np.linalg.norm(data.qvel[idx.obj_dof][3:])
        if not dropped(pos, radius) and speed < 0.05 and spin < 1.0 and np.linalg.norm(pos[:2] - rest[:2]) < 0.045:
            return q, True
    return q, False


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of ``[..., 4]`` (w, x, y, z) quaternions."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def rotation_increment(q_prev: np.ndarray, q: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Angle (rad) of the world-frame rotation from ``q_prev`` to ``q`` projected on ``axis``.

    Args:
        q_prev, q: ``[..., 4]`` unit quaternions (w, x, y, z); axis: ``[..., 3]`` unit vectors.
    Returns:
        ``[...]`` signed angles in (−π, π]; right-handed about ``axis``.
    """
    conj = q_prev * np.array([1.0, -1.0, -1.0, -1.0])
    d = quat_mul(q, conj)  # world frame: q = d ⊗ q_prev
    d = np.where(d[..., :1] < 0, -d, d)  # shortest arc
    v = d[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    angle = 2.0 * np.arctan2(s, d[..., 0])
    rotvec = v * np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0)[..., None]
    return np.sum(rotvec * axis, axis=-1)


class RotationTracker:
    """Angle accumulated about a commanded world axis since ``reset``; call ``update`` at least
    once per half turn (every control tick is plenty)."""

    def __init__(self, axis: str | np.ndarray = "z+") -> None:
        self.axis = axis_vector(axis) if isinstance(axis, str) else np.asarray(axis, dtype=float)
        self.angle = 0.0
        self._q = np.array([1.0, 0.0, 0.0, 0.0])

    def reset(self, quat: np.ndarray) -> None:
        self.angle, self._q = 0.0, np.array(quat, dtype=float)

    def update(self, quat: np.ndarray) -> float:
        """Add the increment since the last call; returns the accumulated angle (rad)."""
        q = np.array(quat, dtype=float)
        self.angle += float(rotation_increment(self._q, q, self.axis))
        self._q = q
        return self.angle

"""In-hand scenes: default grasp holds, drop detection, rotation measurement."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from services.common import embodiment as emb
from sim.objects import get_object
from sim.scenes import inhand as ih


def _scene(obj: str, seed: int = 0) -> tuple[mujoco.MjModel, mujoco.MjData, ih.InHandIndex, bool]:
    m = mujoco.MjModel.from_xml_string(ih.inhand_xml(obj))
    d = mujoco.MjData(m)
    idx = ih.InHandIndex.of(m)
    spec = get_object(obj)
    upright = 0.2 if spec.shape != "sphere" else None
    _, ok = ih.sample_grasp(
        m, d, idx, ih.grasp_pose(obj), ih.rest_position(spec), spec.radius, np.random.default_rng(seed), upright=upright
    )
    return m, d, idx, ok


def test_hand_joints_follow_the_contract() -> None:
    m = mujoco.MjModel.from_xml_string(ih.inhand_xml("tennis"))
    assert [m.actuator(i).name for i in range(m.nu)] == list(emb.hand_joint_names("right"))
    assert [m.joint(int(m.actuator_trnid[i, 0])).name for i in range(m.nu)] == list(emb.hand_joint_names("right"))
    for f in emb.FINGERS:
        tip = emb.fingertip_name("right", f)
        assert m.body(tip).id > 0 and m.site(tip).id >= 0
        assert m.sensor(f"{tip}_force").dim[0] == 3 and m.sensor(f"{tip}_torque").dim[0] == 3


@pytest.mark.parametrize(
    ("obj", "radius", "mass"), [("pingpong", 0.020, 0.0027), ("tennis", 0.033, 0.058), ("apple", 0.041, 0.180)]
)
def test_real_sizes_and_masses(obj: str, radius: float, mass: float) -> None:
    m = mujoco.MjModel.from_xml_string(ih.inhand_xml(obj))
    body = m.body(ih.OBJECT).id
    assert m.body_mass[body] == pytest.approx(mass)
    geoms = np.flatnonzero((m.geom_bodyid == body) & (m.geom_contype > 0))
    extent = max(np.linalg.norm(m.geom_pos[g][:2]) + m.geom_size[g][0] for g in geoms)
    assert extent == pytest.approx(radius, abs=0.0015)
    if obj == "apple":
        assert len(geoms) > 1  # not a perfect sphere


@pytest.mark.parametrize("obj", ["pingpong", "tennis", "apple"])
def test_default_grasp_holds_10_s_with_zero_action(obj: str) -> None:
    m, d, idx, ok = _scene(obj)
    assert ok
    p0 = d.qpos[idx.obj_qpos][:3].copy()
    mujoco.mj_step(m, d, round(10.0 / m.opt.timestep))
    p1 = d.qpos[idx.obj_qpos][:3]
    assert not ih.dropped(p1, get_object(obj).radius)
    assert np.linalg.norm(p1 - p0) < 0.02


def test_drop_is_detected() -> None:
    m, d, idx, _ = _scene("tennis")
    assert not ih.dropped(d.qpos[idx.obj_qpos][:3], 0.033)
    m.opt.gravity[:] = (0.0, 9.81, 0.0)  # tip the world over: the ball falls out sideways
    d.ctrl[:] = 0.0
    fell = False
    for _ in range(200):
        mujoco.mj_step(m, d, 5)
        fell |= bool(ih.dropped(d.qpos[idx.obj_qpos][:3], 0.033))
    assert fell


@pytest.mark.parametrize("axis", ["z+", "z-", "x+"])
def test_rotation_angle_of_a_scripted_rotation(axis: str) -> None:
    a = ih.axis_vector(axis)
    q0 = ih.random_quat(np.random.default_rng(1))
    tr = ih.RotationTracker("z+")
    tr.reset(q0)
    total, rate = 0.0, 0.3  # rad per tick about +z, then 20 ticks back about the commanded axis
    for _ in range(40):  # 12 rad: well past ±π
        total += rate
        tr.update(ih.quat_mul(np.array([np.cos(total / 2), 0, 0, np.sin(total / 2)]), q0))
    assert tr.angle == pytest.approx(12.0, abs=1e-9)
    tr2 = ih.RotationTracker(axis)
    tr2.reset(q0)
    q = q0
    for _ in range(20):
        step = np.array([np.cos(-0.15), *(np.sin(-0.15) * a)])  # −0.3 rad about the axis
        q = ih.quat_mul(step, q)
        tr2.update(q)
    assert tr2.angle == pytest.approx(-6.0, abs=1e-9)


def test_rotation_of_the_simulated_object_is_tracked() -> None:
    m, d, idx, _ = _scene("tennis")
    tr = ih.RotationTracker("z-")
    tr.reset(d.qpos[idx.obj_qpos][3:])
    d.qvel[idx.obj_dof][3:] = 0.0
    dq = np.array([np.cos(-0.02), 0.0, 0.0, np.sin(-0.02)])  # −0.04 rad about world z per tick
    for _ in range(50):  # spin the object's free joint about world z at −2 rad/s for 1 s
        adr = idx.obj_qpos.start + 3
        d.qpos[adr : adr + 4] = ih.quat_mul(dq, d.qpos[adr : adr + 4])
        mujoco.mj_forward(m, d)
        tr.update(d.xquat[idx.obj_body])
    assert tr.angle == pytest.approx(2.0, abs=1e-3)

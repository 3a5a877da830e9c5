"""The 63-DoF robot: joint/actuator/sensor layout, fingertip wrenches, arm torques vs gravity."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from services.common import embodiment as emb
from sim import hand
from sim.simulator import Simulator


@pytest.fixture(scope="module")
def sim() -> Simulator:
    s = Simulator("tabletop")
    yield s
    s.close()


def test_63_actuated_dof_in_contract_order(sim: Simulator) -> None:
    m = sim.model
    assert m.nu == emb.STATE_DIM == 63
    assert [m.actuator(i).name for i in range(m.nu)] == list(emb.JOINT_NAMES)
    assert [m.joint(int(m.actuator_trnid[i, 0])).name for i in range(m.nu)] == list(emb.JOINT_NAMES)
    assert sim.present.all()
    hinge = [m.joint(j).name for j in range(m.njnt) if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE]
    assert sorted(hinge) == sorted(emb.JOINT_NAMES)
    for group, sl in emb.GROUPS.items():
        assert len(emb.JOINT_NAMES[sl]) == {"left_arm": 7, "right_arm": 7, "left_hand": 22, "right_hand": 22}.get(
            group, 2 if group == "neck" else 3
        )


def test_sensor_dims_and_order(sim: Simulator) -> None:
    m = sim.model
    s = sim.state()
    assert s.force.shape == (14,) and s.tactile.shape == (60,) and s.qpos.shape == s.qvel.shape == (63,)
    for name, joint in zip(emb.FORCE_NAMES, emb.ARM_JOINTS, strict=True):
        sid = m.sensor(name).id
        assert m.sensor_type[sid] == mujoco.mjtSensor.mjSENS_JOINTACTFRC
        assert m.joint(int(m.sensor_objid[sid])).name == joint
    tips = [m.sensor(f"{t}_force").id for t in emb.FINGERTIPS]
    assert np.all(np.diff([m.sensor_adr[i] for i in tips]) > 0)  # left first, thumb..pinky
    for t in emb.FINGERTIPS:
        assert m.site(int(m.sensor_objid[m.sensor(f"{t}_force").id])).name == t


def test_cameras(sim: Simulator) -> None:
    assert set(emb.CAMERAS) <= set(sim.cameras)
    m = sim.model
    sim.reset(0)
    left, right = (sim.data.cam_xpos[m.camera(c).id] for c in ("head_left", "head_right"))
    assert np.linalg.norm(left - right) == pytest.approx(emb.STEREO_BASELINE_M, abs=1e-6)
    assert m.cam_fovy[m.camera("wrist_left").id] >= 100


def test_fingertip_wrench_zero_in_free_space_and_rises_when_pressed() -> None:
    # a palm-up hand under a fixed block; flexing the index MCP presses its pad into the block
    xml = f"""<mujoco><compiler angle="radian" autolimits="true"/>
    <option timestep="0.002" integrator="implicitfast" cone="pyramidal" impratio="10"/>
    <default>{hand.HAND_DEFAULTS}</default><worldbody>{hand.hand_body("right", pos="0 0 0.3")}
    <geom name="block" type="box" pos="0.175 -0.027 0.3313" size="0.03 0.03 0.02" contype="{hand.WORLD_CONTYPE}"
      conaffinity="0"/></worldbody><actuator>{hand.hand_actuators("right")}</actuator>
    <sensor>{hand.hand_sensors("right")}</sensor></mujoco>"""
    m = mujoco.MjModel.from_xml_string(xml)
    d = mujoco.MjData(m)
    adr = m.sensor_adr[m.sensor("right_index_tip_force").id]
    mujoco.mj_step(m, d, 200)
    free = d.sensordata[adr : adr + 6].copy()
    assert np.linalg.norm(free[:3]) < 0.1  # only the fingertip's own weight (~8 g)
    assert np.linalg.norm(free[3:]) < 0.005
    readings = []
    for q in (0.1, 0.2):
        d.ctrl[m.actuator("right_index_mcp_fe").id] = q
        mujoco.mj_step(m, d, 300)
        readings.append(d.sensordata[adr : adr + 6].copy())
    # the block pushes the pad along −z of the tip frame; the reading (the distal link holding the
    # tip) is +fz, growing with the commanded squeeze, with little shear
    assert readings[0][2] > 0.5 and readings[1][2] > readings[0][2] + 0.5
    assert abs(readings[1][0]) < 0.2 * readings[1][2] and abs(readings[1][1]) < 0.05 * readings[1][2]


def test_arm_torques_balance_gravity_in_a_static_pose(sim: Simulator) -> None:
    sim.reset(0)
    home = sim.data.ctrl.copy()
    sim.step(home, 1000)  # 2 s: settle the home pose
    m, d = sim.model, sim.data
    assert np.abs(sim.state().qvel[emb.ARM]).max() < 1e-3
    dofs = [m.jnt_dofadr[m.joint(j).id] for j in emb.ARM_JOINTS]
    gravity = d.qfrc_bias[dofs]  # at rest: gravity only
    np.testing.assert_allclose(sim.state().force, gravity, atol=0.05, rtol=0.02)
    assert abs(sim.state().force[emb.joint_index("left_shoulder_pitch")]) > 2.0


def test_determinism_under_seed() -> None:
    a, b = Simulator("tabletop"), Simulator("tabletop")
    rng = np.random.default_rng(0)
    cmds = [a.state().qpos + rng.normal(0, 0.05, 63) for _ in range(5)]
    out = []
    for s in (a, b):
        s.reset(7)
        for c in cmds:
            s.step(c, 10)
        out.append(s.data.qpos.copy())
    np.testing.assert_array_equal(out[0], out[1])
    a.reset(8)
    assert not np.array_equal(a.data.qpos, out[0])


def test_command_shape_is_checked(sim: Simulator) -> None:
    with pytest.raises(ValueError):
        sim.step(np.zeros(10))
    sim.step(np.zeros(64))  # the trigger column is accepted and ignored

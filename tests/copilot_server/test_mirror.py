"""The left hand is the right hand's mirror image, in the simulator and through the copilot engine."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from services.common.errors import ValidationError
from services.common.mirror import mirror_axis, mirror_observation, mirror_tactile, other_side
from services.common.types import HandObservation
from services.copilot_server.engine import CopilotEngine
from sim.scenes import inhand as ih

REFLECT = np.array([1.0, -1.0, 1.0])


def stand(side: str, obj: str = "tennis") -> tuple[mujoco.MjModel, mujoco.MjData, ih.InHandIndex]:
    """The in-hand stand for ``side``, the hand half closed, the object dropped a little off-centre and tilted;
    the left one starts from the mirror image of the right one."""
    model = mujoco.MjModel.from_xml_string(ih.inhand_xml(obj, side=side))
    data = mujoco.MjData(model)
    idx = ih.InHandIndex.of(model, side)
    data.qpos[idx.hand_qpos] = 0.5 * ih.grasp_pose(obj)
    pos = ih.rest_position(ih.get_object(obj)) + np.array([0.0, 0.004, 0.0])
    quat = np.array([0.9, 0.1, 0.2, 0.3]) / np.linalg.norm([0.9, 0.1, 0.2, 0.3])
    if side == "left":  # reflect y: position (x, -y, z); orientation (w, -x, y, -z)
        pos, quat = pos * REFLECT, quat * np.array([1.0, -1.0, 1.0, -1.0])
    data.qpos[idx.obj_qpos] = np.concatenate([pos, quat])
    mujoco.mj_forward(model, data)
    return model, data, idx


def yaw_step(q0: np.ndarray, q1: np.ndarray) -> float:
    """World-z component of the small rotation from orientation ``q0`` to ``q1`` (w, x, y, z), rad."""
    rel = np.empty(4)
    neg = np.empty(4)
    mujoco.mju_negQuat(neg, q0)
    mujoco.mju_mulQuat(rel, q1, neg)
    vel = np.empty(3)
    mujoco.mju_quat2Vel(vel, rel, 1.0)
    return float(vel[2])


def test_the_left_stand_is_the_exact_mirror_of_the_right():
    runs = {}
    for side in ("right", "left"):
        model, data, idx = stand(side)
        data.ctrl[:] = ih.grasp_pose("tennis")
        joints, objects, wrenches = [], [], []
        for _ in range(400):  # 2 s: the fingers close on the object, which settles in the palm
            mujoco.mj_step(model, data)
            joints.append(data.qpos[idx.hand_qpos].copy())
            objects.append(data.qpos[idx.obj_qpos][:3].copy())
            wrenches.append(data.sensordata[idx.tip_sensors].copy())
        runs[side] = np.array(joints), np.array(objects), np.array(wrenches)
    (jr, pr, wr), (jl, pl, wl) = runs["right"], runs["left"]
    assert np.abs(wr).max() > 1.0  # the fingers do touch the object
    np.testing.assert_allclose(jl, jr, atol=1e-9)
    np.testing.assert_allclose(pl, pr * REFLECT, atol=1e-9)
    np.testing.assert_allclose(wl, np.array([mirror_tactile(w) for w in wr]), atol=1e-6)


def test_mirror_maps():
    assert [mirror_axis(a) for a in ("z+", "z-", "x+", "y+", "none")] == ["z-", "z+", "x-", "y+", "none"]
    assert other_side("left") == "right" and other_side("right") == "left"
    with pytest.raises(ValueError, match="unknown side"):
        other_side("middle")
    t = np.arange(30, dtype=np.float32)
    np.testing.assert_array_equal(mirror_tactile(mirror_tactile(t)), t)
    obs = HandObservation("left", np.zeros(22), np.zeros(22), t, skill="rotate", axis="z+")
    m = mirror_observation(obs)
    assert (m.side, m.axis) == ("right", "z-") and m.tactile[1] == -1.0 and m.tactile[3] == -3.0


def rollout(engine: CopilotEngine, side: str, axis: str, ticks: int = 60) -> tuple[np.ndarray, float]:
    """The shipped ``rotate`` closed-loop on a stand through the engine's stream path; joints and total yaw."""
    model, data, idx = stand(side)
    target = ih.grasp_pose("tennis")
    data.ctrl[:] = target
    for _ in range(200):  # settle the grasp first
        mujoco.mj_step(model, data)
    stream = engine.open_stream()
    joints, yaw = [], 0.0
    body = idx.obj_body
    for k in range(ticks):
        obs = HandObservation(side, data.qpos[idx.hand_qpos], target, data.sensordata[idx.tip_sensors].copy(),
                              skill="rotate", axis=axis, step=k)  # fmt: skip
        target = engine.step(stream, obs).target
        data.ctrl[:] = target
        for _ in range(10):  # 20 Hz control over 5 ms steps
            q0 = data.xquat[body].copy()
            mujoco.mj_step(model, data)
            yaw += yaw_step(q0, data.xquat[body])
        joints.append(data.qpos[idx.hand_qpos].copy())
    engine.close_stream(stream)
    return np.array(joints), yaw


def test_left_hand_rotate_through_the_engine_mirrors_the_right():
    """Left ``z+`` (counter-clockwise seen from above) runs the right policy on ``z−`` in the mirror: the same
    joint motion, the object turning the other way about world z, i.e. counter-clockwise."""
    engine = CopilotEngine.from_checkpoints(names=["rotate"])
    right, right_yaw = rollout(engine, "right", "z-")
    left, left_yaw = rollout(engine, "left", "z+")
    np.testing.assert_allclose(left, right, atol=1e-4)
    assert right_yaw < -0.2 and left_yaw == pytest.approx(-right_yaw, abs=0.02)


def test_a_stream_keeps_its_side():
    engine = CopilotEngine.from_checkpoints(names=["hold"])
    stream = engine.open_stream()
    obs = HandObservation("left", np.zeros(22), np.zeros(22), np.zeros(30), skill="hold")
    assert engine.step(stream, obs).side == "left"
    with pytest.raises(ValidationError, match="left hand"):
        engine.step(stream, HandObservation("right", np.zeros(22), np.zeros(22), np.zeros(30), skill="hold"))

"""Every registered backend behind the one interface; the driver protocol with a real driver process."""

from __future__ import annotations

import time

import numpy as np
import pytest

from services.common import embodiment as emb
from services.common.errors import UnavailableError
from services.common.names import UnknownNameError
from services.robot_gateway.backends import backend_names, backend_options, make_backend
from services.robot_gateway.backends.hardware import HardwareBackend
from services.robot_gateway.backends.mujoco import restore_state

CONTRACT_FLAGS = {
    "null": {"clock": "lockstep"},
    "mujoco": {"scene": "tabletop", "clock": "lockstep"},
    "hardware": {"spawn": "null"},  # the reference driver in its own process
}
"""Flags each backend runs the contract with (a backend not listed runs with its defaults)."""


def test_registry_knows_every_backend_and_suggests_on_typo() -> None:
    assert set(backend_names()) >= {"null", "mujoco", "hardware"}
    with pytest.raises(UnknownNameError, match="did you mean"):
        make_backend("mujuco")


@pytest.mark.parametrize("name", backend_names())
def test_backend_contract(name: str) -> None:
    with make_backend(name, backend_options(name, **CONTRACT_FLAGS.get(name, {}))) as b:
        lim = b.limits()
        st = b.reset(seed=3)
        assert st.qpos.shape == (emb.STATE_DIM,) and st.force.shape == (emb.FORCE_DIM,)
        assert st.tactile.shape == (emb.TACTILE_DIM,)
        wild = st.qpos + 10.0  # far past every limit: the backend clips and says what it sent
        sent = b.send_command(wild)
        assert sent.shape == (emb.STATE_DIM,) and (sent <= lim.upper).all() and (sent >= lim.lower).all()
        frames = b.render(["head_left", "wrist_right"], 32, 48)
        assert {k: v.shape for k, v in frames.items()} == {"head_left": (32, 48, 3), "wrist_right": (32, 48, 3)}
        assert b.info()["backend"] == name
        assert isinstance(b.privileged_state(), bytes)  # the sim's full state; b"" for a robot
    assert not b.connected


def test_mujoco_is_deterministic_under_a_seed_and_advances_one_control_period() -> None:
    runs = []
    for _ in range(2):
        with make_backend("mujoco", clock="lockstep") as b:
            st = b.reset(seed=7)
            for _ in range(5):
                b.send_command(st.qpos + 0.01)
            runs.append(b.read_state())
            assert np.isclose(runs[-1].time, 5 * b.clock.dt)
    assert np.array_equal(runs[0].qpos, runs[1].qpos)


def test_a_virtual_operator_mirrors_the_privileged_state_into_its_own_model() -> None:
    import mujoco

    from sim.scenes import get_scene

    with make_backend("mujoco", clock="lockstep") as b:
        st = b.reset(seed=4)
        for _ in range(10):
            b.send_command(st.qpos + 0.03)
        blob = b.privileged_state()
        model = mujoco.MjModel.from_xml_string(get_scene("tabletop").xml())  # the operator's own copy of the scene
        mirror = mujoco.MjData(model)
        restore_state(model, mirror, blob)
        live = b.sim.data
        mujoco.mj_forward(b.sim.model, live)  # the live data's positions and sensors are of the last step's start
        for name in ("qpos", "qvel", "ctrl", "xpos", "sensordata"):
            assert np.array_equal(getattr(mirror, name), getattr(live, name)), name
        assert mirror.time == live.time
        mujoco.mj_step(model, mirror, b.substeps)  # the mirror steps on exactly as the robot does
        mujoco.mj_step(b.sim.model, live, b.substeps)
        assert np.array_equal(mirror.qpos, live.qpos) and np.array_equal(mirror.qvel, live.qvel)
        with pytest.raises(ValueError, match="not the same scene"):
            restore_state(model, mirror, blob[:-8])


def test_hardware_tracks_targets_through_the_driver_in_wall_time() -> None:
    b = HardwareBackend(spawn="mujoco")
    with b:
        assert b.clock.mode == "wall" and b.hello["robot"] == "reference:mujoco"
        assert b.info()["scene"] == "tabletop"  # the driver says which scene it serves
        st = b.reset(seed=0)
        target = st.qpos.copy()
        target[emb.joint_index("left_elbow")] -= 0.2
        t_end = time.monotonic() + 1.5  # the robot runs on its own clock: commands only set targets
        while time.monotonic() < t_end:
            b.send_command(target)
            time.sleep(0.02)
        moved = b.read_state().qpos[emb.joint_index("left_elbow")] - st.qpos[emb.joint_index("left_elbow")]
        assert moved < -0.1
        assert b.read_state().time > 1.0
        assert b.deadline_misses <= 5


def test_hardware_without_a_driver_is_unavailable(tmp_path) -> None:
    b = HardwareBackend(address=f"unix:{tmp_path}/none.sock", connect_timeout_s=0.3)
    with pytest.raises(UnavailableError, match="no robot driver"):
        b.connect()


def test_mujoco_renders_from_any_thread_one_episode_after_another() -> None:
    import threading

    with make_backend("mujoco", clock="lockstep") as b:
        shapes: list[tuple[int, ...]] = []
        for _ in range(2):  # each episode has its own loop thread; the GL context must follow
            t = threading.Thread(target=lambda: shapes.append(b.render(["head_left"], 64, 64)["head_left"].shape))
            t.start()
            t.join()
        assert shapes == [(64, 64, 3), (64, 64, 3)]


def test_the_mujoco_backend_runs_a_tasks_physics_and_reports_its_metrics() -> None:
    from services.common.tasks import task_info

    with make_backend("mujoco", backend_options("mujoco", scene="gears", clock="lockstep")) as b:
        b.begin_episode("gear_assembling")
        first = b.reset(seed=3)
        for _ in range(3):
            b.send_command(first.qpos)
        m = b.task_metrics()
        assert set(task_info("gear_assembling").metrics) <= set(m) and m["gears_seated"] == 0
        assert task_info("gear_assembling").judge(m) is False
        again = b.reset(seed=3)  # the task's own seeded reset
        assert np.array_equal(first.qpos, again.qpos)
        b.begin_episode("idle")  # a task without physics on this scene: the scene's own metrics only
        b.reset(seed=0)
        assert "gears_seated" not in b.task_metrics()

"""``tube_rearranging``: seeded reset, success and progress on placed tubes, and real slot clearance."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from sim.objects import TUBE
from sim.scenes import tubes as scene
from sim.tasks.rollout import run_expert
from sim.tasks.tube_rearranging import MAX_STEPS, TubeRearranging, lower_end, tilt

INVERTED = (0.0, 1.0, 0.0, 0.0)
UPRIGHT = (1.0, 0.0, 0.0, 0.0)
LYING = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)


@pytest.fixture(scope="module")
def task() -> TubeRearranging:
    return TubeRearranging()


def _place(task: TubeRearranging, slot: int, quat: tuple[float, ...], dx: float = 0.0, above: float = 0.0005) -> None:
    """Stand the tube on ``slot``'s axis (``dx`` off it along x), its lower end ``above`` the slot's bottom."""
    m, d = task.sim.model, task.sim.data
    bottom = scene.slot_bottom(m, d, slot)
    d.qpos[scene.tube_qpos(m)] = [bottom[0] + dx, bottom[1], bottom[2] + TUBE.length / 2 + above, *quat]
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)


def test_seeded_reset_gives_the_same_scene(task: TubeRearranging) -> None:
    task.reset(7)
    a = task.sim.data.qpos.copy(), task.sim.data.mocap_pos.copy()
    task.reset(7)
    b = task.sim.data.qpos.copy(), task.sim.data.mocap_pos.copy()
    task.reset(8)
    c = task.sim.data.qpos.copy(), task.sim.data.mocap_pos.copy()
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.allclose(a[1], c[1])
    assert tilt(task.sim.model, task.sim.data) > np.pi - 0.01  # starts inverted
    sources = [scene.slot_bottom(task.sim.model, task.sim.data, i)[:2] for i in scene.SOURCE_SLOTS]
    end = lower_end(task.sim.model, task.sim.data)[:2]
    assert min(np.linalg.norm(end - s) for s in sources) < 1e-3  # in one of the source slots


def test_success_and_progress_on_placed_tubes(task: TubeRearranging) -> None:
    task.reset(0)
    _place(task, scene.SOURCE_SLOTS[0], INVERTED)
    task.update()
    assert not task.success() and task.progress() == 0.0
    _place(task, scene.TARGET_SLOT, INVERTED)  # in the target slot, but the wrong way up
    assert not task.success()
    _place(task, scene.TARGET_SLOT, UPRIGHT)
    task.update()
    assert task.success() and task.progress() == 1.0
    assert task.metrics()["inserted"] == 1.0 and task.metrics()["tube_tilt_rad"] < 1e-3
    _place(task, scene.TARGET_SLOT, UPRIGHT, above=0.02)  # upright over the slot, not down in it
    assert not task.success()
    m, d = task.sim.model, task.sim.data
    d.qpos[scene.tube_qpos(m)] = [0.55, -0.25, scene.TABLE_TOP + TUBE.radius, *LYING]  # lying on the table
    mujoco.mj_forward(m, d)
    task.update()
    assert not task.success() and task.progress() == 0.0
    assert task.metrics()["tube_tilt_rad"] == pytest.approx(np.pi / 2, abs=1e-3)


def test_marks_latch_and_inserted_implies_them(task: TubeRearranging) -> None:
    task.reset(0)
    task.marks["picked"] = True
    assert task.progress() == pytest.approx(1 / 3)
    task.marks["handed_over"] = True
    assert task.progress() == pytest.approx(2 / 3)
    assert task.metrics()["picked"] == 1.0 and task.metrics()["handed_over"] == 1.0


@pytest.mark.parametrize(("dx", "rests_on_rim"), [(0.0, False), (0.0015, False), (0.007, True), (-0.007, True)])
def test_slot_clearance_is_real_geometry(task: TubeRearranging, dx: float, rests_on_rim: bool) -> None:
    """Let the tube fall into the target slot kept vertical and on its line (x, y and tilt held each step).

    Within the clearance it slides to the bottom. Its round (closed) end is a self-centring chamfer: a tube off the
    axis by a few mm past the clearance is pushed into the hole, one 7 mm off (5 mm past it) stops on the rim.
    """
    task.reset(0)
    m, d = task.sim.model, task.sim.data
    _place(task, scene.TARGET_SLOT, UPRIGHT, dx=dx, above=scene.DEPTH + 0.002)
    adr, vadr = scene.tube_qpos(m), int(m.jnt_dofadr[m.joint(TUBE.name).id])
    held = d.qpos[adr].copy()
    for _ in range(250):
        mujoco.mj_step(m, d)
        d.qpos[adr.start : adr.start + 2], d.qpos[adr.start + 3 : adr.stop] = held[:2], held[3:]
        d.qvel[vadr : vadr + 2], d.qvel[vadr + 3 : vadr + 6] = 0.0, 0.0
    mujoco.mj_forward(m, d)
    height = lower_end(m, d)[2] - scene.slot_bottom(m, d, scene.TARGET_SLOT)[2]
    if rests_on_rim:
        assert height > scene.DEPTH - TUBE.radius, height
    else:
        assert height < 0.001 and task.success(), height


def test_expert_restands_the_leaning_tube(task: TubeRearranging) -> None:
    """Seed 0: the closing pinch leans the tube toward the palm in its slot; stood back up it lifts, and is handed
    over and seated."""
    res = run_expert(task, seed=0, max_steps=MAX_STEPS)
    assert res.metrics["picked"] == 1.0 and res.metrics["handed_over"] == 1.0, res.metrics
    assert res.success and res.metrics["tube_slot_offset_m"] < 0.0025, res.metrics


def test_expert_inserts_the_tube(task: TubeRearranging) -> None:
    """Seed 10 (the tube leans away from the palm: no restand): handed over, carried in the left's side pinch and
    seated upright in the target slot, released."""
    res = run_expert(task, seed=10, max_steps=MAX_STEPS)
    assert res.success and res.metrics["tube_tilt_rad"] < 0.15, res.metrics

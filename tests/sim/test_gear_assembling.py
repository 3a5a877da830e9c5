"""``gear_assembling``: seeded reset, the seat rule, real bore clearance, and the force-guarded insertion."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from sim.objects import get_gear
from sim.scenes import gears as scene
from sim.tasks.base import joint_targets
from sim.tasks.gear_assembling import GearAssembling, gear_pose, insertion_depth, seat_height
from sim.tasks.gear_expert import GearExpert, GearExpertConfig


@pytest.fixture(scope="module")
def task() -> GearAssembling:
    return GearAssembling()


def _place(task: GearAssembling, gear: str, dx: float, bottom: float) -> None:
    """Put ``gear`` upright over its shaft, ``dx`` off its axis, its bottom ``bottom`` above the plate."""
    m, d = task.sim.model, task.sim.data
    x, y = scene.SHAFT_XY[scene.GEAR_NAMES.index(gear)]
    d.qpos[scene.gear_qpos(m, gear)] = [x + dx, y, scene.PLATE_TOP + bottom + get_gear(gear).height / 2, 1, 0, 0, 0]
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)


def test_seeded_reset_gives_the_same_scene(task: GearAssembling) -> None:
    a = task.reset(7).qpos, task.sim.data.qpos.copy()
    b = task.reset(7).qpos, task.sim.data.qpos.copy()
    c = task.sim.reset(8), task.sim.data.qpos.copy()
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.allclose(a[1], c[1])
    xy = np.array([task.sim.data.qpos[scene.gear_qpos(task.sim.model, g)][:2] for g in scene.GEAR_NAMES])
    assert all(np.linalg.norm(xy[i] - xy[j]) > scene.SPAWN_GAP for i in range(3) for j in range(i))


def test_success_and_progress_on_placed_gears(task: GearAssembling) -> None:
    task.reset(0)
    assert task.progress() == 0.0 and not task.success()
    for g in scene.GEAR_NAMES:
        _place(task, g, 0.0, 0.0005)
    assert task.success() and task.progress() == 1.0 and task.metrics()["gears_seated"] == 3.0
    _place(task, "gear_medium", 0.0, scene.SHAFT_LENGTH / 2)  # half way down its shaft
    assert not task.success() and task.progress() == pytest.approx(2 / 3)
    assert task.metrics()["gear_medium_depth_m"] == pytest.approx(scene.SHAFT_LENGTH / 2, abs=1e-4)
    _place(task, "gear_large", 0.03, 0.0005)  # down on the plate, but beside its shaft
    assert task.progress() == pytest.approx(1 / 3) and task.metrics()["gear_large_depth_m"] == 0.0


@pytest.mark.parametrize(("dx", "rests_on_top"), [(0.0, False), (0.003, True)])
def test_bore_clearance_is_real_geometry(task: GearAssembling, dx: float, rests_on_top: bool) -> None:
    s = task.reset(0)
    for g in scene.GEAR_NAMES:
        _place(task, g, dx, scene.SHAFT_LENGTH + 0.003)
    for _ in range(50):
        task.sim.step(s.qpos, 10)
    for g in scene.GEAR_NAMES:
        h = seat_height(task.sim.model, task.sim.data, g)
        assert (h > scene.SHAFT_LENGTH / 2) if rests_on_top else (h < 0.001), (g, h)
        assert (insertion_depth(task.sim.model, task.sim.data, g) == 0.0) == rests_on_top


def _shaft_penetration(task: GearAssembling, gear: str) -> float:
    """Deepest penetration (m, >= 0) of ``gear``'s geoms into its shaft now."""
    m, d = task.sim.model, task.sim.data
    shaft, body = m.geom(scene.shaft_name(gear)).id, m.body(gear).id
    deepest = 0.0
    for c in d.contact[: d.ncon]:
        if shaft in (c.geom1, c.geom2) and body in (m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]):
            deepest = max(deepest, -c.dist)
    return deepest


def test_misaligned_insertion_is_stopped_by_force_not_geometry(task: GearAssembling) -> None:
    """3 mm off the insertion line: the force guard backs off (a jam) or the search seats it; never a pass-through."""
    task.reset(3)
    expert = GearExpert(task.sim, GearExpertConfig(order=("gear_small",), insert_offset=(0.003, 0.0)))
    q, deepest = task.sim.data.ctrl[:63].copy(), 0.0
    for k in range(700):
        q = joint_targets(q, expert.act(task.sim.state(), k))
        task.sim.step(q, 10)
        deepest = max(deepest, _shaft_penetration(task, "gear_small"))
        if ("gear_small", "jam") in expert.log or ("gear_small", "seated") in expert.log:
            break
    assert deepest < 0.001
    assert ("gear_small", "jam") in expert.log or task.gears_seated() == 1, expert.log


def test_pinch_lifts_a_gear_upright(task: GearAssembling) -> None:
    """The top-down pinch picks the small gear off the table without tipping it (axis within the tilt limit)."""
    task.reset(0)
    expert = GearExpert(task.sim, GearExpertConfig(order=("gear_small",)))
    z0 = expert.gear("gear_small")[2]
    q = task.sim.data.ctrl[:63].copy()
    for k in range(400):
        q = joint_targets(q, expert.act(task.sim.state(), k))
        task.sim.step(q, 10)
        if ("gear_small", "carry") in expert.log:
            break
    _, axis = gear_pose(task.sim.model, task.sim.data, "gear_small")
    assert expert.gear("gear_small")[2] - z0 > 0.05 and axis[2] > 0.95, (expert.log, axis)


def test_expert_seats_a_gear(task: GearAssembling) -> None:
    """One seed of the full expert: the first gear goes onto its shaft and stays there after the release."""
    task.reset(0)
    expert = GearExpert(task.sim, GearExpertConfig(order=("gear_small",)))
    q = task.sim.data.ctrl[:63].copy()
    for k in range(700):
        q = joint_targets(q, expert.act(task.sim.state(), k))
        task.sim.step(q, 10)
        if ("gear_small", "release") in expert.log:
            break
    for k in range(50):  # the hand opens and rises
        q = joint_targets(q, expert.act(task.sim.state(), k))
        task.sim.step(q, 10)
    assert ("gear_small", "seated") in expert.log and task.gears_seated() == 1, expert.log

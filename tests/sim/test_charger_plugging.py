"""``charger_plugging``: seeded reset, the insertion rule, real slot clearance, the guarded insertion, the expert."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from sim.objects import CHARGER
from sim.scenes import charger as scene
from sim.tasks.base import joint_targets
from sim.tasks.charger_expert import ChargerExpert, ChargerExpertConfig
from sim.tasks.charger_plugging import INSERTED_M, ChargerPlugging, insertion_depth
from sim.tasks.rollout import run_expert


@pytest.fixture(scope="module")
def task() -> ChargerPlugging:
    return ChargerPlugging()


def _place(task: ChargerPlugging, depth: float, dx: float = 0.0) -> None:
    """Put the charger level, prongs along ``-y``, the tips ``depth`` past the socket face, ``dx`` off the slots."""
    m, d = task.sim.model, task.sim.data
    sx, sy, sz = scene.SOCKET
    centre = [sx + dx, sy - CHARGER.tip_y - depth, sz - CHARGER.prong_z]
    d.qpos[scene.charger_qpos(m)] = [*centre, 1, 0, 0, 0]
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)


def test_seeded_reset_gives_the_same_scene(task: ChargerPlugging) -> None:
    task.reset(7)
    a = task.sim.data.qpos.copy()
    task.reset(7)
    b = task.sim.data.qpos.copy()
    task.reset(8)
    c = task.sim.data.qpos.copy()
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    x, y = a[scene.charger_qpos(task.sim.model)][:2]
    assert scene.SPAWN_X[0] <= x <= scene.SPAWN_X[1] and scene.SPAWN_Y[0] <= y <= scene.SPAWN_Y[1]


@pytest.mark.parametrize(
    ("depth", "dx", "inserted"),
    [(0.012, 0.0, True), (0.008, 0.0, True), (0.004, 0.0, False), (-0.005, 0.0, False), (0.012, 0.01, False)],
)
def test_success_on_placed_charger(task: ChargerPlugging, depth: float, dx: float, inserted: bool) -> None:
    task.reset(0)
    _place(task, depth, dx)
    task.update()
    assert task.success() == inserted
    expected = max(depth, 0.0) if dx == 0.0 else 0.0
    assert insertion_depth(task.sim.model, task.sim.data) == pytest.approx(expected, abs=1e-6)
    assert task.metrics()["insertion_depth_m"] == pytest.approx(expected, abs=1e-4)
    assert task.marks["inserted"] == inserted


def test_progress_marks(task: ChargerPlugging) -> None:
    task.reset(0)
    assert task.progress() == 0.0
    _place(task, -0.01)  # 1 cm before the face, on the slot line: aligned
    task.update()
    assert task.marks["aligned"] and task.progress() == pytest.approx(0.25)
    _place(task, 0.01)
    task.update()
    assert task.progress() == pytest.approx(0.5) and task.metrics()["inserted"] == 1.0


def _push(task: ChargerPlugging, dx: float, steps: int = 600) -> float:
    """Press the placed charger toward the strip with 3 N (its weight carried), a torsion spring keeping it level,
    ``dx`` off the slots; its depth after ``steps`` physics steps."""
    s = task.reset(0)
    _place(task, -0.003, dx)
    m, d = task.sim.model, task.sim.data
    body, qpos = m.body(CHARGER.name).id, scene.charger_qpos(m)
    dof = int(m.jnt_dofadr[m.joint(CHARGER.name).id])
    tilt = np.zeros(3)
    for _ in range(steps):
        mujoco.mju_quat2Vel(tilt, d.qpos[qpos.start + 3 : qpos.stop], 1.0)  # the jig: a stiff spring to level
        torque = -0.5 * tilt - 0.01 * d.qvel[dof + 3 : dof + 6]
        d.xfrc_applied[body] = [0.0, -3.0, m.body_subtreemass[body] * 9.81, *torque]
        task.sim.step(s.qpos, 1)
    d.xfrc_applied[body] = 0.0
    mujoco.mj_forward(m, d)
    return insertion_depth(m, d)


@pytest.mark.parametrize(("dx", "goes_in"), [(0.0, True), (0.0004, True), (0.002, False), (-0.002, False)])
def test_slot_clearance_is_real_geometry(task: ChargerPlugging, dx: float, goes_in: bool) -> None:
    """On the slot line the prongs slide in to the body; 2 mm off they rest on the face."""
    depth = _push(task, dx)
    tips = scene.prong_tips(task.sim.model, task.sim.data)
    if goes_in:
        assert depth >= CHARGER.prong_length - 0.001
    else:
        assert depth == 0.0 and (tips[:, 1] >= scene.SOCKET[1] - 0.001).all()


def _penetration(task: ChargerPlugging) -> float:
    """Deepest penetration (m, >= 0) of a charger geom into the strip now."""
    m, d = task.sim.model, task.sim.data
    body, deepest = m.body(CHARGER.name).id, 0.0
    for c in d.contact[: d.ncon]:
        names = (m.geom(c.geom1).name, m.geom(c.geom2).name)
        if body in (m.geom_bodyid[c.geom1], m.geom_bodyid[c.geom2]) and any(n.startswith("strip_") for n in names):
            deepest = max(deepest, -c.dist)
    return deepest


def test_misaligned_insertion_is_stopped_by_force_not_geometry(task: ChargerPlugging) -> None:
    """3 mm off the insertion line: the force guard reports a jam (or the search plugs it in); never a pass-through."""
    task.reset(0)
    expert = ChargerExpert(task.sim, ChargerExpertConfig(insert_offset=(0.003, 0.0), search_tries=2))
    q, deepest = task.sim.data.ctrl[:63].copy(), 0.0
    for k in range(900):
        q = joint_targets(q, expert.act(task.sim.state(), k))
        task.sim.step(q, 10)
        deepest = max(deepest, _penetration(task))
        if "jam" in expert.log or "inserted" in expert.log:
            break
    assert deepest < 0.001
    assert "jam" in expert.log or task.success(), expert.log


def _run(
    task: ChargerPlugging, seed: int, cfg: ChargerExpertConfig | None = None, max_steps: int | None = None
) -> ChargerExpert:
    """One expert episode on ``seed`` to ``max_steps`` (the task's limit) or 1 s after the first success."""
    made: list[ChargerExpert] = []
    task.expert = lambda s: made.append(ChargerExpert(task.sim, cfg)) or made[-1]  # type: ignore[method-assign]
    run_expert(task, seed, max_steps=max_steps)
    return made[-1]


def test_expert_pinches_and_plugs_one_seed() -> None:
    task = ChargerPlugging()
    expert = _run(task, 0)
    assert task.success() and task.progress() == 1.0, expert.log
    assert "inserted" in expert.log and "regrasp" not in expert.log
    assert task.metrics()["insertion_depth_m"] >= INSERTED_M


def test_offset_straight_push_jams_where_the_guarded_search_plugs_in() -> None:
    """Believing the socket 1.5 mm off along the blades' thin axis (seed 0): the position-only push ends short
    of the slots, the force-guarded insertion with its spiral search gets the prongs in."""
    task = ChargerPlugging()
    push = _run(task, 0, ChargerExpertConfig(insert_offset=(0.0015, 0.0), force_guard=False), max_steps=700)
    assert not task.success() and task.max_depth < 0.002, push.log
    guarded = _run(task, 0, ChargerExpertConfig(insert_offset=(0.0015, 0.0)), max_steps=700)
    assert task.success() and "jam" in guarded.log, guarded.log

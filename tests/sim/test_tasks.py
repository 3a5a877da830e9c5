"""The sim task registry, ``tabletop_pick`` (reset, success, progress, expert), the IK, the rollout and the CLI."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import mujoco
import numpy as np
import pytest

from services.common import embodiment as emb
from services.common.names import UnknownNameError
from services.common.tasks import LIFT_SUCCESS_M, TASKS
from sim import tasks
from sim.tasks import ik
from sim.tasks.base import SimTask
from sim.tasks.rollout import run_expert
from sim.tasks.tabletop_pick import PickExpert, TabletopPick

ROOT = Path(__file__).resolve().parents[2]
PICK = "tabletop_pick"


@pytest.fixture(scope="module")
def pick() -> TabletopPick:
    task = tasks.make_task(PICK)
    assert isinstance(task, TabletopPick)
    return task


# --- the registry ---------------------------------------------------------------------------


def test_every_registered_task_has_a_task_info_and_every_sim_run_task_a_class() -> None:
    registered = set(tasks.registered())
    assert registered <= set(TASKS), f"registered without a TaskInfo: {registered - set(TASKS)}"
    assert PICK in registered
    assert not registered & tasks.WITHOUT_PHYSICS, "a task with physics is still listed in WITHOUT_PHYSICS"
    assert registered | tasks.WITHOUT_PHYSICS == set(TASKS), f"no physics: {set(TASKS) - registered}"


def test_an_unknown_task_names_the_known_ones() -> None:
    with pytest.raises(UnknownNameError, match="did you mean 'tabletop_pick'") as e:
        tasks.make_task("tabletop_pik")
    assert e.value.known == sorted(tasks.task_names())


def test_registering_a_second_class_under_a_name_is_an_error() -> None:
    class Twin(TabletopPick):
        name = PICK

    with pytest.raises(ValueError, match="registered twice"):
        tasks.register_task(Twin)
    assert tasks.task_class(PICK) is TabletopPick


@pytest.mark.parametrize("name", tasks.task_names())
def test_every_task_resets_steps_its_expert_and_reports_its_metrics(name: str) -> None:
    task = tasks.make_task(name)
    res = run_expert(task, seed=3, max_steps=5)
    assert res.steps == 5 and 0.0 <= res.progress <= 1.0
    assert set(res.metrics) == set(task.info.metrics)
    assert task.hands and set(task.hands) <= set(emb.SIDES)


# --- tabletop_pick --------------------------------------------------------------------------


def _object_poses(task: SimTask) -> np.ndarray:
    m = task.sim.model
    return np.stack([task.sim.data.xpos[m.body(i).id] for i in range(m.nbody) if m.body(i).name.startswith("obj_")])


def test_a_seed_gives_the_same_scene_and_another_seed_another(pick: TabletopPick) -> None:
    pick.reset(7)
    a = _object_poses(pick)
    pick.reset(8)
    b = _object_poses(pick)
    pick.reset(7)
    assert np.array_equal(_object_poses(pick), a)
    assert np.abs(a - b).max() > 0.01


def _place(task: SimTask, obj: str, pos: np.ndarray) -> None:
    """A hand-built state: the object's free joint moved to ``pos`` (tests only)."""
    m, d = task.sim.model, task.sim.data
    adr = m.jnt_qposadr[m.joint(f"obj_{obj}").id]
    d.qpos[adr : adr + 3] = pos
    mujoco.mj_forward(m, d)
    task.update()


def test_success_and_progress_on_hand_built_states(pick: TabletopPick) -> None:
    pick.reset(0)
    pick.update()
    assert not pick.success() and pick.progress() == 0.0 and pick.metrics() == {"max_object_lift_m": 0.0}
    cube = pick.sim.data.xpos[pick.sim.model.body("obj_cube").id].copy()
    palm = pick.sim.data.site_xpos[pick.sim.model.site(ik.palm_site("right")).id].copy()
    assert np.linalg.norm(cube - palm) > 0.2  # far from the hand at home
    _place(pick, "cube", cube + [0, 0, LIFT_SUCCESS_M - 0.01])
    assert not pick.success() and pick.progress() == 0.0
    _place(pick, "cube", cube + [0, 0, LIFT_SUCCESS_M + 0.01])
    assert pick.success() and pick.marks == {"reached": False, "grasped": False, "lifted": True}
    assert pick.progress() == pytest.approx(1 / 3)
    assert pick.metrics()["max_object_lift_m"] == pytest.approx(LIFT_SUCCESS_M + 0.01, abs=1e-3)
    _place(pick, "cube", cube)  # marks and the max lift are latched
    assert pick.success() and pick.progress() == pytest.approx(1 / 3)
    pick.reset(0)
    _place(pick, "tennis", palm - [0, 0, 0.05])  # under the palm (which is well above the table at home)
    assert pick.marks["reached"] and not pick.marks["grasped"]


def test_the_expert_lifts_in_some_of_three_seeds_and_marks_every_stage(pick: TabletopPick) -> None:
    results = [run_expert(pick, s) for s in range(3)]
    won = [r for r in results if r.success]
    assert won, [r.metrics for r in results]
    assert all(r.progress == 1.0 and r.steps < pick.info.max_steps for r in won)
    assert all(r.metrics["max_object_lift_m"] >= LIFT_SUCCESS_M for r in won)


def test_the_expert_presses_the_right_pedal_from_the_moment_the_hand_is_closed(pick: TabletopPick) -> None:
    pick.reset(1)
    expert = pick.expert(1)
    assert isinstance(expert, PickExpert)
    closed_at = round(expert.keys[3][0] * emb.CONTROL_HZ)  # the keyframe where the hand is closed
    state = pick.sim.state()
    cmds = [expert.act(state, k) for k in range(closed_at + 20)]
    first = [c.pedals.right for c in cmds].index(True)
    assert first in (closed_at, closed_at + 1)  # the tick that reaches the keyframe (float time)
    assert all(c.pedals.right for c in cmds[first:]) and not any(c.pedals.left for c in cmds)
    assert {c.pedals.skill for c in cmds} == {pick.info.skill} and {c.pedals.axis for c in cmds} == {pick.info.axis}
    closed = expert.keys[3][1][emb.RIGHT_HAND]
    assert np.allclose(cmds[first].targets.hand[emb.HAND_DOF :], closed)
    assert not np.allclose(cmds[first - 10].targets.hand[emb.HAND_DOF :], closed)  # still closing before


def test_ik_puts_the_palm_on_target_facing_down(pick: TabletopPick) -> None:
    sim = pick.sim
    sim.reset(3)
    target = np.array([0.55, -0.15, 0.90])
    q = ik.solve_palm(sim, "right", sim.data.ctrl[ik.chain_index("right")].copy(), ik.PalmGoal(target))
    d = mujoco.MjData(sim.model)
    d.qpos[:] = sim.data.qpos
    d.qpos[ik.chain_dofs(sim.model, ik.chain("right"))[0]] = q
    mujoco.mj_kinematics(sim.model, d)
    sid = sim.model.site(ik.palm_site("right")).id
    assert np.linalg.norm(d.site_xpos[sid] - target) < 5e-3
    assert d.site_xmat[sid].reshape(3, 3)[:, 2] @ np.array([0, 0, -1.0]) > 0.98


def test_a_video_is_a_gif_of_the_episode(pick: TabletopPick, tmp_path: Path) -> None:
    out = tmp_path / "pick.gif"
    res = run_expert(pick, seed=0, max_steps=10, video=out)
    assert res.steps == 10 and out.read_bytes()[:6] == b"GIF89a"


# --- the CLI, as a user runs it -------------------------------------------------------------


def _dexmode(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "MUJOCO_GL": "egl"}
    return subprocess.run([str(ROOT / ".venv/bin/dexmode"), "sim", *args], capture_output=True, text=True, env=env)


def test_cli_tasks_json() -> None:
    res = _dexmode("tasks", "--json")
    assert res.returncode == 0, res.stderr
    rows = {r["name"]: r for r in json.loads(res.stdout)}
    assert set(rows) == set(tasks.task_names())
    info = TASKS[PICK]
    assert rows[PICK] == {
        "name": PICK,
        "instructions": list(info.instructions),
        "hands": ["right"],
        "copilot": {"hand": "right", "skill": info.skill, "axis": info.axis},
        "max_steps": info.max_steps,
        "metrics": ["max_object_lift_m"],
    }


def test_cli_expert_json() -> None:
    res = _dexmode("expert", "--task", PICK, "--seeds", "2", "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert set(out) == {"task", "seeds", "success_rate", "progress_mean", "steps_mean", "wall_s"}
    assert out["task"] == PICK and out["seeds"] == 2
    assert 0.0 <= out["success_rate"] <= 1.0 and 0.0 <= out["progress_mean"] <= 1.0 and out["steps_mean"] > 0


def test_cli_expert_unknown_task_is_one_line() -> None:
    res = _dexmode("expert", "--task", "tabletop_pik", "--seeds", "1", "--json")
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr.strip().count("\n") == 0 and "Traceback" not in res.stderr
    assert "did you mean 'tabletop_pick'" in res.stderr and "known:" in res.stderr


def test_sim_strip_writes_a_key_frame_strip(tmp_path: Path) -> None:
    from PIL import Image

    out = tmp_path / "strip.png"
    res = subprocess.run(
        [str(ROOT / ".venv/bin/dexmode"), "sim", "strip", "--task", "tabletop_pick", "--frames", "3", "--out", out],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr[-1500:]
    w, h = Image.open(out).size
    assert w == 3 * 320 and h > 240 and "success True" in res.stdout

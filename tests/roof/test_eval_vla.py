"""`dexmode eval vla`: seeds disjoint from training, one-line refusals, real REST trials scored by the task, a
checkpoint that holds scoring 0 %, and `--table`'s cells (checked before any runs, resumed, rendered).

The real-process tests start their own VLA server, copilot server and lockstep gateway on free ports and point
``--gateway`` at them; the test that starts the compose stack (fixed ports) is marked slow.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from dexmode.demo_autonomous import DEMO_CHECKPOINT
from dexmode.eval_vla import (
    Trial,
    check_seeds,
    flag_warnings,
    parse_variants,
    plan_cells,
    run_table,
    summary,
    table_tasks,
    training_seeds,
)
from services.common.errors import ValidationError
from services.common.names import UnknownNameError

EXE = str(Path(sys.executable).with_name("dexmode"))


def test_the_demo_checkpoints_training_seeds_are_read_and_an_overlap_refused() -> None:
    assert training_seeds(DEMO_CHECKPOINT) == set(range(1000, 1240))  # its collection's seeds (pipeline.json)
    check_seeds(DEMO_CHECKPOINT, 5000, 20)
    with pytest.raises(ValidationError, match=r"seeds 1030\.\.1049 are among the checkpoint's training seeds"):
        check_seeds(DEMO_CHECKPOINT, 1030, 20)


def test_summary_by_hand() -> None:
    trials = [Trial(1, True, 1.0, 300), Trial(2, False, 0.5, 500), Trial(3, False, 0.0, 500), Trial(4, True, 1.0, 9)]
    s = summary("tabletop_pick", "ck", trials)
    assert (s["success_rate"], s["progress_mean"], s["trials"]) == (0.5, 0.625, 4)
    assert s["per_trial"][1] == {"seed": 2, "success": False, "progress": 0.5, "steps": 500}


def test_bad_input_is_one_line(tmp_path: Path) -> None:
    for args in (["--task", "tabletop_pik"], ["--task", "tabletop_pick", "--checkpoint", str(tmp_path)],
                 ["--task", "tabletop_pick", "--seed", "1000"]):  # fmt: skip
        res = subprocess.run([EXE, "eval", "vla", *args, "--trials", "2"], capture_output=True, text=True, timeout=120)
        assert res.returncode == 1 and res.stderr.count("\n") == 1 and res.stderr.startswith("error:"), res.stderr


@pytest.mark.slow
def test_trials_run_through_the_real_stack(tmp_path: Path) -> None:
    env = {**os.environ, "DEXMODE_DATA_DIR": str(tmp_path / "data")}
    cmd = [EXE, "eval", "vla", "--task", "tabletop_pick", "--trials", "2", "--json", "--out", str(tmp_path / "e")]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-2000:]
    report = json.loads(res.stdout)
    assert report["trials"] == 2 and [t["seed"] for t in report["per_trial"]] == [5000, 5001]
    assert all(t["steps"] == 500 for t in report["per_trial"] if not t["success"])


# --- --table --------------------------------------------------------------------------------------------


def _checkpoint(path: Path, **flags: bool) -> Path:
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"model": flags, "extra": {"training_seeds": [1, 2]}}))
    return path


class _FakeCells:
    """Stands in for ``evaluate``: SR = 0.5 for every cell, and it counts the cells it ran."""

    def __init__(self) -> None:
        self.ran: list[tuple[str, Path]] = []

    def __call__(self, task: str, ck: Path, trials: int, seed: int, gateway: str | None, log_dir: Path,
                 leave: bool = True) -> dict:  # fmt: skip
        self.ran.append((task, ck))
        return summary(task, str(ck), [Trial(seed + i, i % 2 == 0, 0.5, 10) for i in range(trials)])


def test_the_table_runs_each_cell_once_and_resumes(tmp_path: Path) -> None:
    full = _checkpoint(tmp_path / "full")
    per_task = tmp_path / "pi0"
    for task in ("apple_peeling", "gear_assembling"):
        _checkpoint(per_task / task, no_force=True, no_tactile=True)
    nc = _checkpoint(tmp_path / "nc", no_copilot=True)
    variants = {"full": full, "pi0": per_task, "no_copilot": nc}
    tasks, out, fake = ["apple_peeling", "gear_assembling"], tmp_path / "out", _FakeCells()
    doc = run_table(variants, tasks, 2, 5000, None, out, "cmd", run_cell=fake, progress_bar=False)
    # no_copilot on gear assembling (no copilot hand) is not applicable: not run, null in the table
    assert sorted(fake.ran) == sorted([("apple_peeling", full.resolve()), ("gear_assembling", full.resolve()),
                                       ("apple_peeling", (per_task / "apple_peeling").resolve()),
                                       ("gear_assembling", (per_task / "gear_assembling").resolve()),
                                       ("apple_peeling", nc.resolve())])  # fmt: skip
    assert doc["cells"]["no_copilot"] == {"apple_peeling": doc["cells"]["no_copilot"]["apple_peeling"],
                                          "gear_assembling": None}  # fmt: skip
    assert doc["averages"] == {"pi0": 0.5, "no_copilot": None, "full": 0.5}
    cell = json.loads((out / "table2" / "pi0" / "gear_assembling.json").read_text())
    assert (cell["trials"], cell["seed"], len(cell["per_trial"])) == (2, 5000, 2)
    assert json.loads((out / "table2.json").read_text()) == doc
    assert (out / "table2.md").read_text().count("| π0 | 50% |") == 1 and (out / "table2.png").stat().st_size > 0

    again = _FakeCells()  # the same checkpoints, trials and seed: nothing runs
    assert run_table(variants, tasks, 2, 5000, None, out, "cmd", run_cell=again, progress_bar=False) == doc
    assert again.ran == []
    other = _FakeCells()  # other trials: every cell again
    run_table(variants, tasks, 3, 5000, None, out, "cmd", run_cell=other, progress_bar=False)
    assert len(other.ran) == 5


def test_table_input_is_checked_before_anything_runs(tmp_path: Path) -> None:
    full, fake = _checkpoint(tmp_path / "full"), _FakeCells()
    with pytest.raises(UnknownNameError, match=r"unknown variant 'ful'; did you mean 'full'\?"):
        parse_variants([f"ful={full}"])
    with pytest.raises(ValidationError, match="expected NAME=PATH"):
        parse_variants(["full"])
    with pytest.raises(ValidationError, match="full given twice"):
        parse_variants([f"full={full}", f"full={full}"])
    assert parse_variants([f"pi0={full}"]) == {"pi0": full}
    assert table_tasks("all") == ["apple_peeling", "tube_rearranging", "gear_assembling", "charger_plugging"]
    assert table_tasks("gear_assembling, tabletop_pick") == ["gear_assembling", "tabletop_pick"]
    with pytest.raises(UnknownNameError, match="did you mean 'gear_assembling'"):
        table_tasks("gear_asembling")
    per_task = tmp_path / "pi0"
    _checkpoint(per_task / "apple_peeling")
    with pytest.raises(ValidationError, match=r"pi0: .*pi0 has neither config.json nor gear_assembling/config.json"):
        run_table({"full": full, "pi0": per_task}, ["apple_peeling", "gear_assembling"], 1, 5000, None,
                  tmp_path / "o", "cmd", run_cell=fake, progress_bar=False)  # fmt: skip
    with pytest.raises(ValidationError, match="among the checkpoint's training seeds"):
        run_table({"full": full}, ["apple_peeling"], 2, 1, None, tmp_path / "o", "cmd", run_cell=fake)
    with pytest.raises(ValidationError, match="--gateway: a running gateway serves one VLA checkpoint"):
        run_table({"full": full, "pi0": full}, ["apple_peeling"], 1, 5000, "http://x", tmp_path / "o", "cmd",
                  run_cell=fake)  # fmt: skip
    assert fake.ran == [] and not (tmp_path / "o").exists()


def test_a_checkpoint_without_the_variants_flags_is_named(tmp_path: Path) -> None:
    full = _checkpoint(tmp_path / "full")
    plan = plan_cells({"full": full, "no_force": full}, ["gear_assembling"], 1, 5000)
    assert flag_warnings(plan) == [f"warning: {full.resolve()}: variant no_force expects ['no_force'], "
                                   "the checkpoint has none"]  # fmt: skip


def test_bad_table_input_is_one_line(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    demo = f"full={DEMO_CHECKPOINT}"
    two = ["--variant", demo, "--variant", f"pi0={DEMO_CHECKPOINT}", "--gateway", "http://127.0.0.1:9"]
    cases = [
        ["--variant", f"ful={DEMO_CHECKPOINT}"],
        ["--variant", f"full={empty}"],
        two,
        ["--variant", demo, "--task", "tabletop_pick"],
        ["--variant", demo, "--tasks", "gear_asembling"],
    ]
    for args in cases:
        res = subprocess.run([EXE, "eval", "vla", "--table", *args, "--out", str(tmp_path / "o")],
                             capture_output=True, text=True, timeout=120)  # fmt: skip
        assert res.returncode == 1 and res.stderr.count("\n") == 1 and res.stderr.startswith("error:"), res.stderr
    assert not (tmp_path / "o").exists()


# --- through real processes on free ports -----------------------------------------------------------------


@contextlib.contextmanager
def _stack(log_dir: Path, checkpoint: Path, redis_url: str) -> Iterator[str]:
    """The VLA server on ``checkpoint``, the copilot server and a lockstep MuJoCo tabletop gateway on free
    ports, as the compose file wires them; yields the gateway's REST URL."""
    from services.common.net import free_port
    from tests.robot_gateway import procs

    rest, grpc_port, vla, copilot = free_port(), free_port(), free_port(), free_port()
    started = [procs.vla_server(vla, checkpoint, log_dir).start(), procs.copilot_server(copilot, log_dir).start()]
    try:
        procs.wait_grpc_serving(f"127.0.0.1:{vla}", started[0], timeout=180)
        procs.wait_grpc_serving(f"127.0.0.1:{copilot}", started[1], timeout=180)
        started.append(procs.Proc("robot", [*procs.DEXMODE, "serve", "robot", "--backend", "mujoco", "--scene",
                                            "tabletop", "--clock", "lockstep", "--port", str(rest), "--grpc-port",
                                            str(grpc_port), "--host", "127.0.0.1", "--vla-target", f"127.0.0.1:{vla}",
                                            "--copilot-target", f"127.0.0.1:{copilot}", "--redis-url", redis_url],
                                  log_dir, {"MUJOCO_GL": "egl"}).start())  # fmt: skip
        procs.wait_http_ready(f"http://127.0.0.1:{rest}/readyz", started[-1], timeout=180)
        yield f"http://127.0.0.1:{rest}"
    finally:
        for proc in reversed(started):
            proc.stop()


def _eval(*args: str, cwd: Path) -> dict:
    env = {**os.environ, "MUJOCO_GL": "egl", "OMP_NUM_THREADS": "1"}
    res = subprocess.run([EXE, "eval", "vla", *args, "--json"], capture_output=True, text=True, timeout=900,
                         env=env, cwd=cwd)  # fmt: skip
    assert res.returncode == 0, res.stderr[-2000:]
    return json.loads(res.stdout)


def _chunk_requests(url: str) -> dict[str, float]:
    """The last episode's VLA chunk requests by outcome (``ok``, ``failed``), from the gateway's /metrics."""
    import re

    import httpx

    text = httpx.get(f"{url}/metrics", timeout=10).text
    found = re.findall(r"^dexmode_gateway_chunk_requests_total\{(.*?)\} (\S+)$", text, re.M)
    return {re.search(r'outcome="(\w+)"', labels).group(1): float(v) for labels, v in found}  # type: ignore[union-attr]


def _hold_checkpoint(path: Path) -> Path:
    """The demo checkpoint's weights with its action stats set to mean = the home pose, std = 1e-6: whatever the
    network samples, the de-normalised chunk is the home pose with the trigger at 0, so the robot holds still."""
    from sim.robot import home_pose

    shutil.copytree(DEMO_CHECKPOINT, path, ignore=shutil.ignore_patterns("*.csv"))
    config = json.loads((path / "config.json").read_text())
    config["extra"]["norm_stats"]["mean"]["actions"] = [*home_pose(), 0.0]
    config["extra"]["norm_stats"]["std"]["actions"] = [1e-6] * 64
    (path / "config.json").write_text(json.dumps(config))
    return path


@pytest.mark.timeout(600)
def test_a_checkpoint_that_holds_scores_zero(tmp_path: Path, redis_url: str) -> None:
    hold = _hold_checkpoint(tmp_path / "hold")
    with _stack(tmp_path, hold, redis_url) as url:
        report = _eval("--task", "tabletop_pick", "--checkpoint", str(hold), "--trials", "2", "--gateway", url,
                       "--out", str(tmp_path / "e"), cwd=tmp_path)  # fmt: skip
        chunks = _chunk_requests(url)
        often = _eval("--task", "tabletop_pick", "--checkpoint", str(hold), "--trials", "1", "--gateway", url,
                      "--chunk-threshold", "45", "--out", str(tmp_path / "e45"), cwd=tmp_path)  # fmt: skip
        chunks_often = _chunk_requests(url)
    assert chunks["ok"] > 0 and chunks["failed"] == 0, chunks  # the VLA drove every tick: it held
    assert report["success_rate"] == 0.0 and report["progress_mean"] == 0.0, report
    assert [(t["seed"], t["steps"]) for t in report["per_trial"]] == [(5000, 500), (5001, 500)]
    assert "execution" not in report and often["execution"] == {"chunk_threshold": 45}
    per_episode, per_episode_often = chunks["ok"] / 2, chunks_often["ok"] - chunks["ok"]  # the counters are totals
    assert per_episode_often > 3 * per_episode, (chunks, chunks_often)  # a chunk each ~5 ticks, not each ~25


@pytest.mark.timeout(600)
def test_a_table_runs_through_the_real_stack_and_resumes(tmp_path: Path, redis_url: str) -> None:
    out = tmp_path / "e"
    args = ["--table", "--variant", f"full={DEMO_CHECKPOINT}", "--tasks", "tabletop_pick", "--trials", "1"]
    with _stack(tmp_path, DEMO_CHECKPOINT, redis_url) as url:
        doc = _eval(*args, "--gateway", url, "--out", str(out), cwd=tmp_path)
        cell = out / "table2" / "full" / "tabletop_pick.json"
        written = cell.stat().st_mtime_ns
        assert _eval(*args, "--gateway", url, "--out", str(out), cwd=tmp_path) == doc  # the cell is not run again
        assert cell.stat().st_mtime_ns == written
    report = json.loads(cell.read_text())
    assert (report["trials"], report["seed"], report["checkpoint"]) == (1, 5000, str(DEMO_CHECKPOINT.resolve()))
    assert doc["cells"]["full"]["tabletop_pick"]["success_rate"] == report["success_rate"]
    assert doc["averages"]["full"] == report["success_rate"] and doc["tasks"] == ["tabletop_pick"]
    md = (out / "table2.md").read_text()
    assert f"| **MoDE-VLA** | – | – | – | – | – | {report['success_rate']:.0%} |" in md
    assert (out / "table2.png").read_bytes()[:4] == b"\x89PNG"

"""`dexmode eval vla`: seeds disjoint from training, a one-line refusal, and real REST trials scored by the task."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dexmode.demo_autonomous import DEMO_CHECKPOINT
from dexmode.eval_vla import Trial, check_seeds, summary, training_seeds
from services.common.errors import ValidationError

EXE = str(Path(sys.executable).with_name("dexmode"))


def test_the_demo_checkpoints_training_seeds_are_read_and_an_overlap_refused() -> None:
    assert training_seeds(DEMO_CHECKPOINT) == set(range(1000, 1040))
    check_seeds(DEMO_CHECKPOINT, 5000, 20)
    with pytest.raises(ValidationError, match=r"seeds 1030\.\.1039 are among the checkpoint's training seeds"):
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

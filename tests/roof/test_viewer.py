"""`dexmode episodes view`: a Rerun recording of a logged or exported episode, read back with rerun's reader."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from services.common.episode_log.synthetic import record_synthetic_episode

pytest.importorskip("rerun")
EXE = str(Path(sys.executable).with_name("dexmode"))
EXPECTED = {"/trigger", "/force/arm_torque", "/state/right_hand", "/command/left_arm", "/tactile/right/thumb"}
EXPECTED |= {"/hand_source/left", "/hand_source/right", "/cameras/head_left", "/cameras/wrist_left"}


def _rows(path: Path) -> dict[str, int]:
    from rerun.chunk import RrdReader

    rows: dict[str, int] = {}
    for chunk in RrdReader(path).stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    return rows


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([EXE, *args], capture_output=True, text=True, timeout=120, env=dict(os.environ))


def test_a_logged_episode_and_its_export_view_the_same(redis_url: str, tmp_path: Path) -> None:
    eid = f"view-{os.getpid()}"
    record_synthetic_episode(redis_url, eid, ticks=60, image_every=20)
    logged = _run("episodes", "view", eid, "--redis-url", redis_url, "--out", str(tmp_path / "log.rrd"))
    assert logged.returncode == 0, logged.stderr
    rows = _rows(tmp_path / "log.rrd")
    assert set(rows) >= EXPECTED and rows["/trigger"] == 60 and rows["/cameras/head_left"] == 3
    exported = _run("dataset", "export", "--out", str(tmp_path / "ds"), "--episodes", eid, "--redis-url", redis_url)
    assert exported.returncode == 0, exported.stderr
    viewed = _run(
        "episodes", "view", "--dataset", str(tmp_path / "ds"), "--episode", "0", "--out", str(tmp_path / "d.rrd")
    )
    assert viewed.returncode == 0, viewed.stderr
    rows = _rows(tmp_path / "d.rrd")
    assert set(rows) >= EXPECTED and rows["/trigger"] == 60 and rows["/cameras/head_left"] == 60  # video: every tick


def test_bad_input_is_one_line(redis_url: str, tmp_path: Path) -> None:
    for args in (("episodes", "view"), ("episodes", "view", "nope", "--redis-url", redis_url)):
        res = _run(*args)
        assert res.returncode == 1 and res.stderr.count("\n") == 1 and res.stderr.startswith("error:"), res.stderr

"""The synthetic demo and the `dexmode episodes` commands, against real (embedded and shared) Redis."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dexmode.demo import run_synthetic_demo
from services.common.episode_log import EpisodeReader
from services.common.episode_log.synthetic import record_synthetic_episode

EXE = str(Path(sys.executable).with_name("dexmode"))


def test_synthetic_demo_writes_plot_and_gif(tmp_path, capsys):
    assert run_synthetic_demo(out=tmp_path, seconds=2.0) == 0
    out = capsys.readouterr().out
    assert "100 frames" in out and "read back: 100 ticks, steps 0..99, 2.00 s" in out
    assert (tmp_path / "episode.png").stat().st_size > 10_000
    assert (tmp_path / "head_left.gif").stat().st_size > 1_000


@pytest.fixture
def shared_redis_url():
    return os.environ.get("REDIS_URL", "redis://127.0.0.1:6379/0")


def _cli(*args, url):
    return subprocess.run([EXE, *args, "--redis-url", url], capture_output=True, text=True, timeout=60)


def test_episodes_list_show_delete(shared_redis_url):
    eid = f"cli-test-{os.getpid()}"
    record_synthetic_episode(shared_redis_url, eid, ticks=60, image_every=30)
    try:
        listed = _cli("episodes", "list", url=shared_redis_url)
        assert listed.returncode == 0 and f"{eid}  task=synthetic_pick" in listed.stdout
        shown = _cli("episodes", "show", eid, url=shared_redis_url)
        summary = json.loads(shown.stdout)
        assert summary["ticks"] == 60 and summary["first_step"] == 0 and summary["last_step"] == 59
        assert summary["events_by_kind"]["start"] == 1 and set(summary["cameras"]) == {
            "head_left",
            "wrist_left",
            "wrist_right",
        }
        assert _cli("episodes", "delete", eid, url=shared_redis_url).returncode == 0
    finally:
        with EpisodeReader(shared_redis_url) as reader:
            if reader.exists(eid):
                reader.delete(eid)
    missing = _cli("episodes", "show", eid, url=shared_redis_url)
    assert missing.returncode == 1 and missing.stderr.count("\n") == 1 and "not found" in missing.stderr


def test_episodes_without_redis_is_a_one_line_error():
    env = {k: v for k, v in os.environ.items() if k != "REDIS_URL"}
    res = subprocess.run([EXE, "episodes", "list"], capture_output=True, text=True, env=env, timeout=60)
    assert res.returncode == 1 and res.stderr.startswith("error: no Redis to read")

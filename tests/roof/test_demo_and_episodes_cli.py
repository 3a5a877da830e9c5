"""The synthetic demo, the embedded store and the `dexmode episodes` commands, against real Redis servers."""

import json
import os
import subprocess
import sys
from pathlib import Path

from dexmode.demo import run_synthetic_demo
from services.common.episode_log import EpisodeReader
from services.common.episode_log.synthetic import record_synthetic_episode
from services.common.redis_conn import connect
from services.common.store import open_store, running_store_url

EXE = str(Path(sys.executable).with_name("dexmode"))


def test_synthetic_demo_writes_plot_and_gif(tmp_path, capsys):
    assert run_synthetic_demo(out=tmp_path, seconds=2.0) == 0
    out = capsys.readouterr().out
    assert "100 frames" in out and "read back: 100 ticks, steps 0..99, 2.00 s" in out
    assert (tmp_path / "episode.png").stat().st_size > 10_000
    assert (tmp_path / "head_left.gif").stat().st_size > 1_000


def _run(*args, env=None):
    return subprocess.run([EXE, *args], capture_output=True, text=True, timeout=120, env=env)


def _cli(*args, url):
    return _run(*args, "--redis-url", url)


def _store_env(tmp_path: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k != "REDIS_URL"}
    return {**env, "DEXMODE_DATA_DIR": str(tmp_path / "data"), **extra}


def test_episodes_list_show_delete(redis_url):
    eid = f"cli-test-{os.getpid()}"
    record_synthetic_episode(redis_url, eid, ticks=60, image_every=30)
    try:
        listed = _cli("episodes", "list", url=redis_url)
        assert listed.returncode == 0 and f"{eid}  task=synthetic_pick" in listed.stdout
        shown = _cli("episodes", "show", eid, "--json", url=redis_url)
        summary = json.loads(shown.stdout)
        assert summary["ticks"] == 60 and summary["first_step"] == 0 and summary["last_step"] == 59
        assert summary["events_by_kind"]["start"] == 1 and set(summary["cameras"]) == {
            "head_left",
            "wrist_left",
            "wrist_right",
        }
        human = _cli("episodes", "show", eid, url=redis_url)
        assert human.returncode == 0 and "ticks     60 (steps 0..59)" in human.stdout
        assert "task=synthetic_pick" in human.stdout
        assert _cli("episodes", "delete", eid, url=redis_url).returncode == 0
    finally:
        with EpisodeReader(redis_url) as reader:
            if reader.exists(eid):
                reader.delete(eid)
    missing = _cli("episodes", "show", eid, url=redis_url)
    assert missing.returncode == 1 and missing.stderr.count("\n") == 1 and "not found" in missing.stderr


def test_a_demo_episode_is_found_again_with_no_flags_and_no_environment(tmp_path):
    env = _store_env(tmp_path)
    demo = _run("demo", "--synthetic", "--seconds", "1", "--out", str(tmp_path / "out"), env=env)
    assert demo.returncode == 0, demo.stderr
    eid = demo.stdout.split("dexmode episodes show ")[-1].split()[0]
    assert running_store_url(tmp_path / "data" / "redis") is None  # the demo stopped the store it started
    listed = _run("episodes", "list", env=env)
    assert listed.returncode == 0 and f"{eid}  task=synthetic_pick" in listed.stdout and "frames=50" in listed.stdout
    shown = json.loads(_run("episodes", "show", eid, "--json", env=env).stdout)
    assert shown["ticks"] == 50 and shown["cameras"]["head_left"] == 1
    assert running_store_url(tmp_path / "data" / "redis") is None  # and so did each command


def test_a_running_store_is_attached_and_left_running(tmp_path, monkeypatch):
    monkeypatch.setenv("DEXMODE_DATA_DIR", str(tmp_path / "data"))
    with open_store() as url:
        record_synthetic_episode(url, "attached-1", ticks=10, image_every=5)
        listed = _run("episodes", "list", env=_store_env(tmp_path))
        assert listed.returncode == 0 and "attached-1" in listed.stdout
        assert connect(url).ping() and running_store_url(tmp_path / "data" / "redis") == url


def test_redis_url_is_exactly_that_server(tmp_path, redis_url):
    eid = f"only-there-{os.getpid()}"
    record_synthetic_episode(redis_url, eid, ticks=10, image_every=5)
    try:
        listed = _run("episodes", "list", env=_store_env(tmp_path, REDIS_URL=redis_url))
        assert listed.returncode == 0 and eid in listed.stdout
        assert not (tmp_path / "data").exists()  # the store was never started
    finally:
        with EpisodeReader(redis_url) as reader:
            reader.delete(eid)


def test_no_redis_server_is_a_one_line_error(tmp_path):
    env = _store_env(tmp_path, DEXMODE_REDIS_SERVER=str(tmp_path / "no-such-redis-server"))
    res = _run("episodes", "list", env=env)
    assert res.returncode == 1 and res.stderr.count("\n") == 1
    assert res.stderr.startswith("error: DEXMODE_REDIS_SERVER=") and "not an executable redis-server" in res.stderr

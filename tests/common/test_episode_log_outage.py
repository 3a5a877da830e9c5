"""Redis outages: stopped, connections cut, hung, never there. Every frame lands exactly once, in order.

Each test runs its own embedded redis-server, so that killing or stopping it disturbs no one else.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from services.common.episode_log import EpisodeReader, EpisodeWriter, Event, Frame, WriterConfig, replay_spill
from services.common.episode_log.synthetic import random_frame
from services.common.errors import UnavailableError
from services.common.redis_conn import EmbeddedRedis, connect

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture
def server() -> Iterator[EmbeddedRedis]:
    with EmbeddedRedis() as srv:
        yield srv


def _dead_url() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"redis://127.0.0.1:{s.getsockname()[1]}/0"


def _frames(n: int, start: int = 0) -> list[Frame]:
    rng = np.random.default_rng(start)
    return [random_frame(i, rng) for i in range(start, start + n)]


def _assert_exactly_once(url: str, episode_id: str, frames: list[Frame]) -> None:
    back = list(EpisodeReader(url).frames(episode_id))
    assert [f.step for f in back] == [f.step for f in frames]  # each once, in order
    assert all(a.equals(b) for a, b in zip(frames, back, strict=True))


def _write_paced(w: EpisodeWriter, frames: list[Frame], hooks: dict[int, object]) -> None:
    for f in frames:
        if f.step in hooks:
            hooks[f.step]()  # type: ignore[operator]
        w.append_frame(f)  # must never raise
        if f.step % 10 == 0:
            time.sleep(0.001)


def test_redis_stopped_mid_episode_then_back(server: EmbeddedRedis, tmp_path: Path) -> None:
    frames = _frames(3_000)
    w = EpisodeWriter(server.url, "outage-stop", config=WriterConfig(spill_dir=tmp_path, queue_size=256))
    hooks = {
        800: lambda: server.stop(keep_data=True),
        1_000: lambda: w.append_event(Event("fault", 1_000, {"what": "redis down"})),
        2_000: server.start,
    }
    _write_paced(w, frames, hooks)
    w.close(timeout=30)
    stats = w.stats()
    assert stats.outages >= 1 and stats.pending == 0 and stats.rejected == 0
    _assert_exactly_once(server.url, "outage-stop", frames)
    assert [e.kind for e in EpisodeReader(server.url).events("outage-stop")] == ["fault"]
    assert EpisodeReader(server.url).metadata("outage-stop").status == "complete"
    assert not (tmp_path / "outage-stop").exists()


def test_connections_cut_again_and_again(server: EmbeddedRedis, tmp_path: Path) -> None:
    frames = _frames(4_000)
    stop = threading.Event()
    admin = connect(server.url)
    killed = []

    def killer() -> None:
        while not stop.wait(0.015):
            killed.append(int(admin.execute_command("CLIENT", "KILL", "TYPE", "normal", "SKIPME", "yes")))

    w = EpisodeWriter(server.url, "outage-kill", config=WriterConfig(spill_dir=tmp_path, batch_size=64))
    t = threading.Thread(target=killer)
    t.start()
    try:
        _write_paced(w, frames, {})
    finally:
        stop.set()
        t.join()
    w.close(timeout=30)
    # the writer's connections were cut while it wrote (whether a cut surfaced as an outage or was retried
    # inside the client depends on timing), and every frame still landed exactly once
    assert sum(killed) >= 5 and w.stats().pending == 0 and w.stats().rejected == 0
    _assert_exactly_once(server.url, "outage-kill", frames)


def test_hung_redis_is_detected_by_the_socket_timeout(server: EmbeddedRedis, tmp_path: Path) -> None:
    frames = _frames(1_500)
    pid = server.pid
    assert pid is not None
    cfg = WriterConfig(spill_dir=tmp_path, socket_timeout=0.2)
    w = EpisodeWriter(server.url, "outage-hang", config=cfg)
    hooks = {
        300: lambda: os.kill(pid, signal.SIGSTOP),
        600: lambda: time.sleep(0.8),  # the test's own pacing: the hang lasts longer than the socket timeout
        1_200: lambda: os.kill(pid, signal.SIGCONT),
    }
    _write_paced(w, frames, hooks)
    try:
        w.close(timeout=30)
    finally:
        os.kill(pid, signal.SIGCONT)
    assert w.stats().outages >= 1 and "Timeout" in w.stats().last_error
    _assert_exactly_once(server.url, "outage-hang", frames)


def test_never_reachable_then_replayed_or_resumed(server: EmbeddedRedis, tmp_path: Path) -> None:
    dead, cfg = _dead_url(), WriterConfig(spill_dir=tmp_path)
    frames = _frames(600)
    w = EpisodeWriter(dead, "outage-dead", task="t", config=cfg)
    t0 = time.perf_counter()
    for f in frames[:300]:
        w.append_frame(f)
    assert time.perf_counter() - t0 < 1.0  # the caller did not wait for Redis
    with pytest.raises(UnavailableError, match="unreachable since .*spilled in"):
        w.flush(timeout=0.3)
    with pytest.raises(UnavailableError, match="closed with records spilled"):
        w.close(timeout=0.3)
    assert list((tmp_path / "outage-dead").glob("*.spill"))
    # A new writer of the same episode replays the leftovers first, then its own records.
    with EpisodeWriter(server.url, "outage-dead", task="t", config=cfg) as again:
        for f in frames[300:]:
            again.append_frame(f)
    _assert_exactly_once(server.url, "outage-dead", frames)
    assert EpisodeReader(server.url).metadata("outage-dead").task == "t"
    assert not (tmp_path / "outage-dead").exists()


def test_unclosed_writer_spills_at_exit_and_replay_spill_restores(server: EmbeddedRedis, tmp_path: Path) -> None:
    script = textwrap.dedent(f"""
        import numpy as np
        from services.common.episode_log import EpisodeWriter, WriterConfig
        from services.common.episode_log.synthetic import random_frame
        cfg = WriterConfig(spill_dir={str(tmp_path)!r}, exit_flush_s=0.2)
        w = EpisodeWriter({_dead_url()!r}, "outage-exit", config=cfg)
        rng = np.random.default_rng(0)
        for i in range(400):
            w.append_frame(random_frame(i, rng))
        # no close(): the interpreter exits with records queued
    """)
    subprocess.run([sys.executable, "-c", script], cwd=REPO, check=True, timeout=60, capture_output=True)
    assert replay_spill(server.url, tmp_path) == 400 + 3  # frames + start metadata ops
    _assert_exactly_once(server.url, "outage-exit", _frames(400))
    assert EpisodeReader(server.url).metadata("outage-exit").status == "recording"  # never closed
    assert not (tmp_path / "outage-exit").exists()


def test_unclosed_writer_flushes_at_exit_before_the_embedded_redis_stops(tmp_path: Path) -> None:
    script = textwrap.dedent(f"""
        import numpy as np
        from services.common.episode_log import EpisodeWriter, WriterConfig
        from services.common.episode_log.synthetic import random_frame
        from services.common.redis_conn import EmbeddedRedis
        srv = EmbeddedRedis(data_dir={str(tmp_path / "redis")!r}).start()
        w = EpisodeWriter(srv.url, "exit-flush", config=WriterConfig(spill_dir={str(tmp_path / "spill")!r}))
        rng = np.random.default_rng(0)
        for i in range(400):
            w.append_frame(random_frame(i, rng))
        # no close(), no stop(): the writer's exit hook must run before the server's
    """)
    subprocess.run([sys.executable, "-c", script], cwd=REPO, check=True, timeout=60, capture_output=True)
    assert not list((tmp_path / "spill").rglob("*.spill"))
    with EmbeddedRedis(data_dir=tmp_path / "redis") as srv:  # the AOF of the first server
        _assert_exactly_once(srv.url, "exit-flush", _frames(400))

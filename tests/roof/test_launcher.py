"""`dexmode up` runs compose services as real local processes, waits on health, stops cleanly."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dexmode.compose import load_compose
from dexmode.launcher import Launcher, LaunchError, selection
from services.common.net import free_port

FAKE = """
name: t
services:
  redis:
    image: redis:7
    command: ["redis-server"]
    healthcheck: {{test: ["CMD", "redis-cli", "ping"]}}
  web:
    image: x
    command: ["{py}", "-m", "http.server", "{port}", "--bind", "127.0.0.1"]
    environment: {{REDIS_URL: "${{REDIS_URL:-redis://redis:6379/0}}"}}
    depends_on: {{redis: {{condition: service_healthy}}}}
    healthcheck: {{test: ["CMD", "{py}", "-c", "{probe}"], interval: 0.2s, retries: 50}}
  broken:
    image: x
    command: ["{py}", "-c", "import sys; print('boom'); sys.exit(3)"]
    healthcheck: {{test: ["CMD", "false"], interval: 0.2s, retries: 5}}
"""


@pytest.fixture
def compose_file(tmp_path: Path) -> Path:
    path = tmp_path / "compose.yml"
    port = free_port()
    probe = f"import urllib.request; urllib.request.urlopen('http://127.0.0.1:{port}/')"
    path.write_text(FAKE.format(py=sys.executable, port=port, probe=probe))
    return path


def test_selection_pulls_dependencies(compose_file):
    specs = load_compose(compose_file, env={})
    assert selection(specs, ["web"]) == ["redis", "web"]
    with pytest.raises(LaunchError, match="did you mean 'web'"):
        selection(specs, ["wbe"])


def test_up_starts_in_order_waits_for_health_and_stops(compose_file, tmp_path, monkeypatch, redis_url):
    monkeypatch.setenv("REDIS_URL", redis_url)
    launcher = Launcher(only=["web"], log_dir=tmp_path / "logs", compose_file=compose_file)
    seen = []
    launcher.start(on_healthy=seen.append)
    try:
        assert seen == ["redis", "web"]
        web = [r for r in launcher.running if r.spec.name == "web"][0]
        assert web.proc is not None and web.proc.poll() is None
        pid = web.proc.pid
    finally:
        launcher.stop(grace_s=5)
    assert web.proc.poll() is not None
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_a_crashing_service_fails_the_launch_with_its_log(compose_file, tmp_path):
    launcher = Launcher(only=["broken"], log_dir=tmp_path / "logs", compose_file=compose_file)
    with pytest.raises(LaunchError, match="(?s)broken exited with code 3.*boom"):
        launcher.start()
    assert launcher.running == []


def test_dexmode_up_embedded_redis_then_sigterm(tmp_path):
    """The real CLI: with no REDIS_URL it starts an embedded Redis, then SIGTERM stops it all."""
    env = {k: v for k, v in os.environ.items() if k != "REDIS_URL"}
    exe = Path(sys.executable).with_name("dexmode")
    proc = subprocess.Popen(
        [str(exe), "up", "--only", "redis", "--log-dir", str(tmp_path)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    lines = []
    deadline = time.monotonic() + 30
    assert proc.stdout is not None
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        lines.append(line)
        if "all healthy" in line:
            break
    assert any("all healthy" in line for line in lines), "".join(lines)
    url = [w for w in lines[-1].split() if w.startswith("REDIS_URL=")][0].split("=", 1)[1].rstrip(";")
    import redis

    assert redis.Redis.from_url(url).ping()
    proc.send_signal(signal.SIGTERM)
    assert proc.wait(20) == 0
    with pytest.raises(redis.ConnectionError):
        redis.Redis.from_url(url, socket_connect_timeout=1).ping()

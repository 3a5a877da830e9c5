"""``dexmode serve vla`` as a real process (health, ping, SIGTERM) and ``dexmode vla ping --json``."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

from typer.testing import CliRunner

from services.common.net import free_port
from services.vla_server.server import ServerThread
from tests.vla_server.conftest import health_status


def test_cli_module_imports_only_typer_and_stdlib() -> None:
    code = (
        "import sys, services.vla_server.cli as c; assert c.app and c.ping_app; "
        "heavy = [m for m in ('torch', 'grpc', 'numpy') if m in sys.modules]; assert not heavy, heavy"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)


def test_ping_json(server: ServerThread) -> None:
    from dexmode.cli import app

    result = CliRunner().invoke(app, ["vla", "ping", "--target", f"127.0.0.1:{server.port}", "--json"])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout.strip().splitlines()[-1])
    assert out["shape"] == [50, 64] and out["dtype"] == "float32"
    assert out["rtt_ms"] > 0 and 0 < out["server_ms"] <= out["rtt_ms"]


def test_ping_reports_unreachable_server() -> None:
    from services.vla_server.cli import ping_app

    result = CliRunner().invoke(ping_app, ["ping", "--target", "127.0.0.1:1", "--timeout", "0.5", "--json"])
    assert result.exit_code == 1 and "UNAVAILABLE" in result.output


def test_serve_process_turns_serving_then_stops_cleanly_on_sigterm() -> None:
    port = free_port()
    env = dict(os.environ, DEXMODE_LOG_FORMAT="json", DEXMODE_VLA_TOKEN="", OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "services.vla_server.cli", "--preset", "tiny", "--port", str(port), "--threads", "1"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 60
        status = ""
        while time.monotonic() < deadline and proc.poll() is None:
            try:
                status = health_status(port)
            except Exception:  # the port is not open yet
                status = ""
            if status == "SERVING":
                break
            time.sleep(0.1)
        assert status == "SERVING", proc.stderr.read() if proc.poll() is not None else "not serving in time"

        from services.vla_server.cli import ping_app

        result = CliRunner().invoke(ping_app, ["ping", "--target", f"127.0.0.1:{port}", "--json"])
        assert result.exit_code == 0 and json.loads(result.stdout)["shape"] == [50, 64]

        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    logs = [json.loads(line) for line in proc.stderr.read().splitlines() if line.startswith("{")]
    messages = [rec["msg"] for rec in logs]
    assert "vla server SERVING" in messages and "vla server stopped" in messages
    assert all({"ts", "level", "logger", "msg", "service"} <= set(rec) for rec in logs)


def test_serve_unknown_preset_fails_with_a_suggestion(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    from services.vla_server.cli import app

    monkeypatch.setenv("DEXMODE_LOG_FORMAT", "text")
    result = CliRunner().invoke(app, ["--preset", "tinyy", "--port", "0", "--host", "127.0.0.1"])
    assert result.exit_code == 1 and "did you mean 'tiny'" in result.output

"""One JSON log format: the VLA server, the copilot server, the robot gateway and the teleop gateway, each a real
process with ``DEXMODE_LOG_FORMAT=json`` (what compose and the k8s manifests set), write only JSON lines that
start with the same keys."""

from __future__ import annotations

import json
import signal
from pathlib import Path

from services.common.net import free_port
from tests.copilot_server.conftest import write_checkpoint
from tests.robot_gateway import procs

KEYS = ["ts", "level", "service", "logger", "msg"]
"""Every line's first keys, in this order; a record's extras follow."""
JSON = {"DEXMODE_LOG_FORMAT": "json"}


def _records(proc: procs.Proc) -> list[dict]:
    lines = [line for line in proc.log_path.read_text().splitlines() if line.strip()]
    assert lines, f"{proc.name} logged nothing"
    records = []
    for line in lines:
        try:
            records.append(json.loads(line))
        except json.JSONDecodeError:
            raise AssertionError(f"{proc.name} wrote a line that is not JSON: {line!r}") from None
    return records


def test_the_four_services_log_the_same_json_keys(tmp_path: Path, redis_url: str) -> None:
    ckpt = tmp_path / "copilot"
    write_checkpoint(ckpt, "rotate", ("z+", "z-"), seed=0)
    vla, copilot, rest, teleop_grpc, http, device_grpc = (free_port() for _ in range(6))
    dexmode, local = procs.DEXMODE, ["--host", "127.0.0.1"]
    commands = {
        "vla_server": [*dexmode, "serve", "vla", "--preset", "tiny", "--port", str(vla), "--threads", "1", *local],
        "copilot_server": [*dexmode, "serve", "copilot", "--port", str(copilot), "--checkpoints", str(ckpt), *local],
        "robot_gateway": [*dexmode, "serve", "robot", "--backend", "null", "--port", str(rest),
                          "--grpc-port", str(teleop_grpc), "--vla-target", "", "--copilot-target", "",
                          "--redis-url", redis_url, *local],
        "teleop_gateway": [*dexmode, "serve", "teleop", "--port", str(http), "--grpc-port", str(device_grpc),
                           "--robot-url", f"http://127.0.0.1:{rest}", "--robot-grpc", f"127.0.0.1:{teleop_grpc}",
                           *local],
    }  # fmt: skip
    running = {name: procs.Proc(name, cmd, tmp_path, JSON).start() for name, cmd in commands.items()}
    try:
        procs.wait_grpc_serving(f"127.0.0.1:{vla}", running["vla_server"], timeout=90)
        procs.wait_grpc_serving(f"127.0.0.1:{copilot}", running["copilot_server"], timeout=90)
        procs.wait_http_ready(f"http://127.0.0.1:{rest}/readyz", running["robot_gateway"], timeout=90)
        procs.wait_http_ready(f"http://127.0.0.1:{http}/readyz", running["teleop_gateway"], timeout=90)
    finally:
        codes = {name: proc.stop() for name, proc in running.items()}
    ended = {0, -signal.SIGTERM}  # uvicorn (the teleop gateway) re-raises the SIGTERM it caught once it is done
    assert all(code in ended for code in codes.values()), {name: (codes[name], running[name].tail()) for name in codes}
    for name, proc in running.items():
        records = _records(proc)
        for record in records:
            assert list(record)[: len(KEYS)] == KEYS, (name, record)
            assert record["service"] == name and record["level"] in ("debug", "info", "warning", "error")
        assert any("listening" in r["msg"] or "serving" in r["msg"].lower() for r in records), (name, records[:5])

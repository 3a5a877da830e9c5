"""Real processes for the end-to-end tests: VLA server, copilot server, reference driver, gateway."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

ROOT = Path(__file__).resolve().parents[2]
DEXMODE = [sys.executable, "-m", "dexmode.cli"]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env.update(OMP_NUM_THREADS="1", DEXMODE_LOG_FORMAT="text", PYTHONUNBUFFERED="1")
    return env


class Proc:
    """A child process with its log file; ``kill9`` and ``stop`` end it (and only it)."""

    def __init__(self, name: str, cmd: list[str], log_dir: Path, env: dict[str, str] | None = None) -> None:
        self.name, self.cmd, self.extra_env = name, cmd, env or {}
        self.log_path = log_dir / f"{name}.log"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> Proc:
        log = open(self.log_path, "ab")  # noqa: SIM115  (closed with the process)
        env = {**_env(), **self.extra_env}
        self.proc = subprocess.Popen(self.cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
        return self

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def kill9(self) -> None:
        if self.alive():
            assert self.proc is not None
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self, timeout: float = 10.0) -> int | None:
        if self.proc is None:
            return None
        if self.alive():
            self.proc.terminate()
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode

    def tail(self, n: int = 3000) -> str:
        return self.log_path.read_text(errors="replace")[-n:] if self.log_path.exists() else ""


def wait_grpc_serving(target: str, proc: Proc, timeout: float = 60.0) -> None:
    from dexmode.health import wait_grpc_serving as wait

    wait(target, timeout, alive=proc.alive, describe=proc.tail)


def wait_http_ready(url: str, proc: Proc, timeout: float = 60.0) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if not proc.alive():
            raise RuntimeError(f"{proc.name} exited:\n{proc.tail()}")
        try:
            if httpx.get(url, timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise TimeoutError(f"{proc.name} not ready within {timeout}s:\n{proc.tail()}")


def vla_server(port: int, checkpoint: Path, log_dir: Path) -> Proc:
    cmd = [*DEXMODE, "serve", "vla", "--checkpoint", str(checkpoint), "--port", str(port), "--threads", "1"]
    return Proc("vla", cmd, log_dir)


def copilot_server(port: int, log_dir: Path, checkpoints: Path | None = None) -> Proc:
    cmd = [*DEXMODE, "serve", "copilot", "--port", str(port)]
    return Proc("copilot", cmd + (["--checkpoints", str(checkpoints)] if checkpoints else []), log_dir)


def reference_driver(address: str, record: Path, log_dir: Path, robot: str = "null") -> Proc:
    cmd = [sys.executable, "-m", "services.robot_gateway.backends.driver", "--listen", address, "--robot", robot,
           "--record", str(record)]  # fmt: skip
    return Proc("driver", cmd, log_dir)


def gateway(port: int, grpc_port: int, driver: str, vla: str, copilot: str, redis_url: str, log_dir: Path) -> Proc:
    cmd = [*DEXMODE, "serve", "robot", "--backend", "hardware", "--driver-address", driver,
           "--port", str(port), "--grpc-port", str(grpc_port), "--host", "127.0.0.1",
           "--vla-target", vla, "--copilot-target", copilot, "--redis-url", redis_url]  # fmt: skip
    return Proc("gateway", cmd, log_dir)


def null_gateway(port: int, grpc_port: int, redis_url: str, log_dir: Path, token: str | None = None) -> Proc:
    """A gateway over the null backend (no sim, no servers): REST on ``port``, Teleop gRPC on ``grpc_port``;
    ``token`` sets ``DEXMODE_ROBOT_TOKEN``."""
    cmd = [*DEXMODE, "serve", "robot", "--backend", "null", "--port", str(port), "--grpc-port", str(grpc_port),
           "--host", "127.0.0.1", "--vla-target", "", "--copilot-target", "", "--redis-url", redis_url]  # fmt: skip
    return Proc("gateway", cmd, log_dir, {"DEXMODE_ROBOT_TOKEN": token} if token else None)


_OPERATOR = """
import sys, time
import numpy as np
from services.common.clients.robot import RobotGatewayClient
from services.common.teleop import TeleopCommand, TeleopTargets
target, arm, hand = sys.argv[1], float(sys.argv[2]), float(sys.argv[3])
targets = TeleopTargets(arm=np.full(14, arm, np.float32), hand=np.full(44, hand, np.float32))
with RobotGatewayClient(grpc_target=target, token="") as client, client.teleop() as stream:
    for seq in range(1, 10**9):
        stream.send(TeleopCommand(seq=seq, targets=targets))
        time.sleep(0.01)
"""


def teleop_operator(grpc_target: str, arm: float, hand: float, log_dir: Path) -> Proc:
    """An operator station in its own process: one Teleop stream to ``grpc_target`` sending every arm joint
    target ``arm`` and every hand joint target ``hand`` (rad) each 10 ms, until it is killed."""
    return Proc("operator", [sys.executable, "-c", _OPERATOR, grpc_target, str(arm), str(hand)], log_dir)

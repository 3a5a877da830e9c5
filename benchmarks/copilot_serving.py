"""Copilot serving latency: one policy step in-process, over a loopback ``Control`` stream, and via ``Act``.

    .venv/bin/python benchmarks/copilot_serving.py [--steps 2000] [--json]

Budget (DESIGN §10 / issue 6): a Control step's round trip p99 ≤ 2 ms on loopback. ``core_step`` is the engine's
own step as served (the numpy fast path), ``core_step_torch`` the same step through the torch policy, alternating.
Uses the shipped checkpoints when present, otherwise a same-shaped random student written to a temp dir.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from _machine import loopback_wakeup  # benchmarks/ is on sys.path when run as a script
from grpc_health.v1 import health_pb2, health_pb2_grpc

from dexmode.health import wait_grpc_serving
from services.common.clients.copilot import CopilotClient
from services.common.net import free_port
from services.common.types import HandObservation
from services.copilot_server.checkpoint import available_skills
from services.copilot_server.engine import CopilotEngine, Skill

BUDGET_P99_MS = 2.0


def _obs(rng: np.random.Generator, k: int) -> HandObservation:
    return HandObservation(
        side="right",
        joint_pos=rng.uniform(0, 1, 22),
        prev_target=rng.uniform(0, 1, 22),
        tactile=rng.normal(0, 0.5, 30),
        skill="rotate",
        axis="z+",
        step=k,
    )


def _pct(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1e3
    return {"p50_ms": round(float(np.percentile(a, 50)), 4), "p99_ms": round(float(np.percentile(a, 99)), 4)}


def _root() -> Path | None:
    if "rotate" in available_skills():
        return None
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from tests.copilot_server.conftest import write_checkpoint

    tmp = Path(tempfile.mkdtemp())
    write_checkpoint(tmp, "rotate")
    return tmp


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    torch.set_num_threads(1)
    root = _root()
    rng = np.random.default_rng(0)
    obs = [_obs(rng, k) for k in range(args.steps)]

    engine = CopilotEngine.from_checkpoints(root)
    reference = CopilotEngine({n: Skill(s.config, s.policy, fast_path=False) for n, s in engine.skills.items()})
    streams = {"numpy": (engine, engine.open_stream()), "torch": (reference, reference.open_stream())}
    for e, st in streams.values():
        for o in obs[:100]:
            e.step(st, o)
    core: dict[str, list[float]] = {k: [] for k in streams}
    for o in obs:  # alternating, so background load hits both alike
        for name, (e, st) in streams.items():
            t0 = time.perf_counter()
            e.step(st, o)
            core[name].append(time.perf_counter() - t0)

    port = free_port()
    # The server runs in its own process, as in deployment (a same-process server shares the client's GIL).
    cmd = [sys.executable, "-c", "from services.copilot_server.cli import serve_app; serve_app()"]
    cmd += ["--host", "127.0.0.1", "--port", str(port), "--grace-s", "1"]
    if root is not None:
        cmd += ["--checkpoints", str(root)]
    proc = subprocess.Popen(cmd, stderr=subprocess.DEVNULL)
    ctrl, act, null = [], [], []
    client = CopilotClient(f"127.0.0.1:{port}")
    client.wait_ready(30)
    wait_grpc_serving(f"127.0.0.1:{port}", 30.0, alive=lambda: proc.poll() is None)
    with client, client.control() as hand:
        for o in obs[:200]:
            hand.step(o)
            client.act(o)
        for o in obs:
            t0 = time.perf_counter()
            hand.step(o)
            ctrl.append(time.perf_counter() - t0)
        for o in obs[: args.steps // 2]:
            t0 = time.perf_counter()
            client.act(o)
            act.append(time.perf_counter() - t0)
        health = health_pb2_grpc.HealthStub(client._channel)
        for _ in range(args.steps // 2):  # the floor: a null unary (health Check) to the same server
            t0 = time.perf_counter()
            health.Check(health_pb2.HealthCheckRequest())
            null.append(time.perf_counter() - t0)
    proc.send_signal(signal.SIGTERM)
    proc.wait(15)

    result = {
        "steps": args.steps,
        "checkpoint": "shipped" if root is None else "random (same shape)",
        "core_step": _pct(core["numpy"]),
        "core_step_torch": _pct(core["torch"]),
        "grpc_control_step": _pct(ctrl),
        "grpc_act": _pct(act),
        "grpc_null_unary": _pct(null),
        "machine": loopback_wakeup(free_port()),
        "budget_p99_ms": BUDGET_P99_MS,
    }
    result["within_budget"] = result["grpc_control_step"]["p99_ms"] <= BUDGET_P99_MS
    result["control_over_null_p50_ms"] = round(
        result["grpc_control_step"]["p50_ms"] - result["grpc_null_unary"]["p50_ms"],
        4,  # type: ignore[index]
    )
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        for k, v in result.items():
            print(f"{k:>20}: {v}")


if __name__ == "__main__":
    main()

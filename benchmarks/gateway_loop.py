"""Robot gateway loop: tick overhead (null backend, no inference) and the end-to-end loop (sim + tiny VLA).

    .venv/bin/python benchmarks/gateway_loop.py [--ticks 5000] [--seconds 10] [--json]

1. Tick overhead: the loop on the ``null`` backend, logging through the real episode-log
   writer to Redis when ``REDIS_URL`` (or 127.0.0.1:6379) answers; once holding (teleop mode, no
   operator) and once executing chunks from an in-process constant source (the chunk path
   without inference). Budget (DESIGN §10): p99 <= 0.5 ms. It runs twice: ``lockstep`` (ticks back
   to back: the work of a tick with warm caches) and ``realtime`` (paced at 50 Hz, as on the robot).
   On a shared 2-vCPU VM the paced tick costs several times the back-to-back one even when the
   pacer spins instead of sleeping (measured: 0.068 vs 0.35 ms p50, one thread, memory sink), and
   re-running part of the tick during the spin halves it: what is lost between ticks is the cache
   contents, not the CPU. The pacer therefore runs the tick's side-effect-free parts (safety clamps,
   state/record constructors, the arbiter, the chunk lookup) during its final spin
   (``ControlLoop._warm_caches``), which brings the paced tick from p50 0.34-0.43 to 0.15-0.18 ms here.
   A dedicated core (isolcpus, as a robot host would give the loop) is the setting the budget is
   meant for. Back to back, the episode log's encoder thread takes the GIL
   between ticks that no longer have a sleep between them, so lockstep is judged on thread CPU time.
2. End to end: the ``mujoco`` backend in real time with a ``tiny`` VLA server process over gRPC
   (random weights: the figure is the loop, not the policy): tick rate, overruns, chunk latency.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from services.common import embodiment as emb
from services.common.types import ActionChunk, Observation
from services.robot_gateway.backends import make_backend
from services.robot_gateway.config import EpisodeSpec, GatewayConfig
from services.robot_gateway.loop import ControlLoop, LoopDeps
from services.robot_gateway.sinks import EpisodeSink, MemorySink

BUDGET_P99_MS = 0.5


def _sink(name: str, spec: EpisodeSpec) -> tuple[EpisodeSink, str]:
    url = os.environ.get("REDIS_URL", "redis://127.0.0.1:6379/0")
    try:
        import redis

        redis.Redis.from_url(url, socket_timeout=0.5).ping()
    except Exception:
        return MemorySink(keep=10), "memory"
    from services.robot_gateway.eplog import RedisSink

    return RedisSink(url, f"bench-{name}-{int(time.time())}", spec), "redis"


def _constant_chunks(obs: Observation) -> ActionChunk:
    a = np.zeros((emb.ACTION_HORIZON, emb.ACTION_DIM), dtype=np.float32)
    a[:, : emb.STATE_DIM] = obs.state
    return ActionChunk(a, step=obs.step)


def _pct(values: object, q: float) -> float:
    return round(float(np.percentile(np.asarray(values) * 1e3, q)), 4)


def tick_overhead(ticks: int, clock: str) -> dict[str, object]:
    """Null-backend loop, paced at 50 Hz (``realtime``) or unpaced (``lockstep``); tick work percentiles (ms)."""
    out: dict[str, object] = {"clock": clock}
    for name, mode, infer in (("hold", "teleop", None), ("chunks", "autonomous", _constant_chunks)):
        spec = EpisodeSpec("idle", "benchmark", mode=mode, max_steps=ticks, chunk_threshold=10)
        backend = make_backend("null", clock=clock)
        backend.connect()
        sink, kind = _sink(name, spec)
        cfg = GatewayConfig(backend="null", image_hz=0)
        loop = ControlLoop(f"bench-{name}", spec, cfg, LoopDeps(backend, sink, infer))
        t0 = time.perf_counter()
        loop.start()
        loop.join()
        wall = time.perf_counter() - t0
        st = loop.stats
        out[name] = {"sink": kind, "ticks": loop.step, "p50_ms": _pct(st.tick_s, 50), "p99_ms": _pct(st.tick_s, 99),
                     "max_ms": _pct(st.tick_s, 100), "cpu_p50_ms": _pct(st.tick_cpu_s, 50),
                     "cpu_p99_ms": _pct(st.tick_cpu_s, 99), "ticks_per_s": round(loop.step / wall, 1),
                     "overruns": st.overruns}  # fmt: skip
    out["budget_p99_ms"] = BUDGET_P99_MS
    key = "cpu_p99_ms" if clock == "lockstep" else "p99_ms"  # back to back, wall p99 counts the log thread's turns
    out["within_budget"] = all(out[k][key] <= BUDGET_P99_MS for k in ("hold", "chunks"))  # type: ignore[index]
    return out


def _start_vla(port: int) -> subprocess.Popen[bytes]:
    cmd = [sys.executable, "-m", "dexmode.cli", "serve", "vla", "--preset", "tiny", "--port", str(port)]
    cmd += ["--threads", "1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "DEXMODE_LOG_FORMAT": "text"}
    log = open(Path(tempfile.gettempdir()) / "bench-vla.log", "wb")  # noqa: SIM115
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT)
    from services.common.clients.vla import VlaClient
    from services.common.vla_values import synthetic_observation

    with VlaClient(f"127.0.0.1:{port}", timeout=2.0) as c:
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end:
            try:
                c.infer(synthetic_observation(), seed=1)
                return proc
            except Exception:
                time.sleep(0.5)
    proc.kill()
    raise RuntimeError("VLA server did not start")


def end_to_end(seconds: float) -> dict[str, object]:
    """The mujoco backend in real time with the tiny VLA over gRPC."""
    from services.common.net import free_port
    from services.robot_gateway.clients import vla_infer_factory

    port = free_port()
    proc = _start_vla(port)
    try:
        cfg = GatewayConfig(backend="mujoco", vla_target=f"127.0.0.1:{port}")
        make_infer, close = vla_infer_factory(cfg)
        backend = make_backend("mujoco", clock="realtime")
        backend.connect()
        spec = EpisodeSpec("idle", "pick up the cube", max_steps=int(seconds * emb.CONTROL_HZ))
        sink = MemorySink(keep=10)
        loop = ControlLoop("bench-e2e", spec, cfg, LoopDeps(backend, sink, make_infer(spec)))
        loop.start()
        loop.join()
        close()
        backend.disconnect()
        s = loop.stats.summary(loop.scheduler)
        return {k: s[k] for k in ("ticks", "tick_rate_hz", "tick_ms_p50", "tick_ms_p99", "overruns", "chunks",
                                  "hand_sources")}  # fmt: skip
    finally:
        proc.terminate()
        proc.wait(10)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=1500, help="ticks per tick-overhead run")
    ap.add_argument(
        "--clock", default="both", help="tick-overhead pacing: realtime (50 Hz) | lockstep (unpaced) | both"
    )
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--skip-e2e", action="store_true")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    from services.robot_gateway.server import SWITCH_INTERVAL_S

    sys.setswitchinterval(SWITCH_INTERVAL_S)  # as the gateway process runs
    clocks = ("lockstep", "realtime") if args.clock == "both" else (args.clock,)
    res: dict[str, object] = {f"tick_overhead_{c}": tick_overhead(args.ticks, c) for c in clocks}
    if not args.skip_e2e:
        res["end_to_end"] = end_to_end(args.seconds)
    if args.json:
        print(json.dumps(res, indent=2))
        return
    for c in clocks:
        to = res[f"tick_overhead_{c}"]
        for name in ("hold", "chunks"):
            r = to[name]  # type: ignore[index]
            verdict = "OK" if r["p99_ms"] <= BUDGET_P99_MS else "MISSED"
            if c == "lockstep":  # back to back the log thread wants the GIL every tick: wall p99 counts its turns
                verdict = f"(judged on thread CPU: {'OK' if r['cpu_p99_ms'] <= BUDGET_P99_MS else 'MISSED'})"
            print(f"tick overhead [{name:6s}] null backend, {c:8s}, {r['sink']} log: wall p50 {r['p50_ms']:.3f} ms "
                  f"p99 {r['p99_ms']:.3f} ms max {r['max_ms']:.2f} ms | thread CPU p50 {r['cpu_p50_ms']:.3f} "
                  f"p99 {r['cpu_p99_ms']:.3f} ms | budget p99 <= {BUDGET_P99_MS} ms: {verdict}")  # type: ignore[index]  # fmt: skip
    if len(clocks) == 2:
        warm, paced = (res[f"tick_overhead_{c}"]["hold"]["p50_ms"] for c in clocks)  # type: ignore[index]
        print(f"(the same tick costs {paced / warm:.1f}x more paced at 50 Hz than back to back: between ticks the "
              "machine evicts its code and data from the caches; see the module docstring)")  # fmt: skip
    if "end_to_end" in res:
        e = res["end_to_end"]
        ch = e["chunks"]  # type: ignore[index]
        print(
            f"end to end [mujoco realtime + tiny VLA over gRPC]: {e['tick_rate_hz']} Hz over {e['ticks']} ticks, "  # type: ignore[index]
            f"overruns {e['overruns']}, tick p50 {e['tick_ms_p50']} ms p99 {e['tick_ms_p99']} ms, "  # type: ignore[index]
            f"chunk latency p50 {ch['latency_ms_p50']} ms p99 {ch['latency_ms_p99']} ms ({ch['received']} chunks)"
        )


if __name__ == "__main__":
    main()

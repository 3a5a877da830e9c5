"""A fleet of robots against one VLA server: chunk latency and accelerator load as the fleet grows.

    .venv/bin/python benchmarks/vla_fleet.py [--preset tiny] [--device cpu] [--robots 1,4,8,16,32] [--seconds 10]
        [--period-ms 500] [--max-batch 32] [--compile] [--cuda-graphs] [--json]

Each simulated robot asks for a chunk every ``--period-ms`` (500 ms: a 50-step chunk at 50 Hz, replanned at half
the chunk, DESIGN §4) with its own three 224² views, prompt and state, starting at a random phase, as robots of
a fleet do. A robot whose answer comes after its next tick asks again as soon as the answer arrives (it does not
queue requests behind itself) and counts the tick as late. All robots share one ``dexmode serve vla`` process
(dynamic batching, ``--max-batch``, ``--max-queue-delay-ms``) over loopback gRPC; requests are encoded once
per robot beforehand so the client process measures the server, not its own protobuf work.

Per fleet size it prints p50/p99 chunk latency (the caller's round trip), the chunk rate achieved against the
rate asked, late ticks, the server's mean batch (from its Prometheus histogram) and the load: GPU utilisation
sampled with ``nvidia-smi`` every 100 ms on CUDA, otherwise the server process's CPU use in cores.

Budget (issue 20, ``paper`` on one GPU): 16 robots at 2 chunks/s each, p99 ≤ 100 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import re
import shutil
import subprocess
import sys
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common.clients.vla import AsyncVlaClient  # noqa: E402
from services.common.net import free_port  # noqa: E402
from services.common.proto_gen.dexmode.v1 import vla_pb2  # noqa: E402
from services.common.vla_values import synthetic_observation  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from vla_serving import ServerProcess  # noqa: E402

BUDGET_P99_MS_16 = 100.0


class Server(ServerProcess):
    """``dexmode serve vla`` in its own process, with its Prometheus port for the batch histogram."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.metrics_port = free_port()
        extra = ["--metrics-port", str(self.metrics_port)]
        extra += ["--compile" if args.compile else "--no-compile"]
        extra += ["--cuda-graphs" if args.cuda_graphs else "--no-cuda-graphs"]
        super().__init__(args, args.max_batch, args.max_queue_delay_ms, tuple(extra))

    def batch_histogram(self) -> tuple[float, float]:
        """``(sum, count)`` of ``dexmode_vla_batch_size`` so far."""
        text = urllib.request.urlopen(f"http://127.0.0.1:{self.metrics_port}/metrics", timeout=5).read().decode()
        get = lambda name: float(re.search(rf"^{name} (\S+)$", text, re.M).group(1))  # noqa: E731
        return get("dexmode_vla_batch_size_sum"), get("dexmode_vla_batch_size_count")

    def cpu_seconds(self) -> float:
        """User + system CPU time of the server process (Linux ``/proc``)."""
        fields = Path(f"/proc/{self.proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class GpuSampler:
    """``nvidia-smi`` utilisation samples every 100 ms on a thread, while a window runs."""

    def __init__(self) -> None:
        self.available = shutil.which("nvidia-smi") is not None
        self.samples: list[float] = []
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __enter__(self) -> GpuSampler:
        if self.available:
            self._thread = threading.Thread(target=self._run, daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        cmd = ["nvidia-smi", "--query-gpu=utilization.gpu", "--format=csv,noheader,nounits", "-i", "0"]
        while not self._stop.wait(0.1):
            out = subprocess.run(cmd, capture_output=True, text=True, check=False).stdout.strip()
            if out:
                self.samples.append(float(out.splitlines()[0]))

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()


def requests(n: int, seed: int) -> list[vla_pb2.InferRequest]:
    """One pre-encoded request per robot (its own views, prompt, state; raw RGB8 on the wire)."""
    out = []
    for i in range(n):
        obs = synthetic_observation(1000 * seed + i)
        out.append(vla_pb2.InferRequest(observation=obs.to_proto("raw"), seed=i))
    return out


async def fleet(target: str, n: int, seconds: float, period_s: float, seed: int) -> dict[str, Any]:
    """``n`` robots for ``seconds``; latencies and late ticks."""
    reqs = requests(n, seed)
    rng = random.Random(seed)
    lat: list[float] = []
    late = 0
    async with AsyncVlaClient(target, timeout=60, token="") as client:
        await asyncio.gather(*[client.infer_proto(r) for r in reqs])  # connect and warm each robot's shape
        t_start = time.perf_counter()
        t_end = t_start + seconds

        async def robot(i: int) -> int:
            nonlocal late
            asked = 0
            tick = t_start + rng.uniform(0.0, period_s)
            while tick < t_end:
                await asyncio.sleep(max(0.0, tick - time.perf_counter()))
                t0 = time.perf_counter()
                await client.infer_proto(reqs[i])
                t1 = time.perf_counter()
                lat.append(1e3 * (t1 - t0))
                asked += 1
                tick += period_s
                if t1 > tick:
                    late += 1
                    tick = t1
            return asked

        done = await asyncio.gather(*[robot(i) for i in range(n)])
        wall = time.perf_counter() - t_start
    return {"lat": lat, "late": late, "chunks": sum(done), "wall_s": wall}


def run(args: argparse.Namespace) -> dict[str, Any]:
    server = Server(args)
    rows: dict[str, Any] = {}
    try:
        server.wait_serving(args.startup_timeout)
        target = f"127.0.0.1:{server.port}"
        for n in args.robots:
            s0, c0 = server.batch_histogram()
            cpu0 = server.cpu_seconds()
            with GpuSampler() as gpu:
                r = asyncio.run(fleet(target, n, args.seconds, args.period_ms / 1e3, seed=n))
            s1, c1 = server.batch_histogram()
            lat = np.asarray(r["lat"])
            rows[str(n)] = {
                "p50_ms": float(np.percentile(lat, 50)),
                "p99_ms": float(np.percentile(lat, 99)),
                "chunks_per_s": r["chunks"] / r["wall_s"],
                "asked_per_s": n * 1e3 / args.period_ms,
                "late_frac": r["late"] / max(1, r["chunks"]),
                "mean_batch": (s1 - s0) / max(1.0, c1 - c0),
                "gpu_util_pct": float(np.mean(gpu.samples)) if gpu.samples else None,
                "server_cpu_cores": (server.cpu_seconds() - cpu0) / r["wall_s"],
            }
    finally:
        server.stop()
    return rows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="tiny")
    p.add_argument("--device", default="cpu")
    p.add_argument("--dtype", default="auto")
    p.add_argument("--robots", type=lambda s: [int(x) for x in s.split(",")], default=[1, 4, 8, 16, 32])
    p.add_argument("--seconds", type=float, default=10.0, help="window per fleet size")
    p.add_argument("--period-ms", type=float, default=500.0, help="each robot's chunk period")
    p.add_argument("--max-batch", type=int, default=32)
    p.add_argument("--max-queue-delay-ms", type=float, default=5.0)
    p.add_argument("--threads", type=int, default=1, help="the server's torch threads (CPU)")
    p.add_argument("--compile", action="store_true")
    p.add_argument("--cuda-graphs", action="store_true")
    p.add_argument("--startup-timeout", type=float, default=900.0, help="seconds to load, compile and capture")
    p.add_argument("--json", action="store_true")
    args = p.parse_args()
    rows = run(args)
    mode = "+".join(m for m, on in (("compile", args.compile), ("cuda_graphs", args.cuda_graphs)) if on) or "eager"
    print(f"== fleet: preset {args.preset} on {args.device} ({mode}), a chunk every {args.period_ms:.0f} ms per robot,")
    print(f"   {args.seconds:.0f} s per fleet size, max batch {args.max_batch}, delay {args.max_queue_delay_ms} ms ==")
    head = f"{'robots':>6} {'p50 ms':>8} {'p99 ms':>8} {'chunks/s':>9} {'asked/s':>8} {'late':>6} {'batch':>6}"
    print(f"{head} {'load':>12}")
    for n, r in rows.items():
        load = (
            f"{r['gpu_util_pct']:.0f}% GPU" if r["gpu_util_pct"] is not None else f"{r['server_cpu_cores']:.2f} cores"
        )
        print(
            f"{n:>6} {r['p50_ms']:8.2f} {r['p99_ms']:8.2f} {r['chunks_per_s']:9.1f} {r['asked_per_s']:8.1f} "
            f"{r['late_frac']:6.1%} {r['mean_batch']:6.2f} {load:>12}"
        )
    if "16" in rows:
        ok = rows["16"]["p99_ms"] <= BUDGET_P99_MS_16
        print(
            f"16 robots p99 {rows['16']['p99_ms']:.1f} ms, budget {BUDGET_P99_MS_16:.0f} ms: {'OK' if ok else 'MISSED'}"
        )
    if args.json:
        print(json.dumps({"preset": args.preset, "device": args.device, "mode": mode, "fleet": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

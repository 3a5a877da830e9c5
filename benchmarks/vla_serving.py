"""VLA serving: in-process vs gRPC latency, and throughput with concurrent clients, batching on and off.

    .venv/bin/python benchmarks/vla_serving.py [--preset tiny] [--device cpu] [--iters 60] [--seconds 4] [--json]

Latency: one client, 3 cameras at 224² (raw RGB8 and JPEG on the wire). "in-process" is
``await engine.infer(obs)`` timed on the server's own event loop (the same queue and batch path the
servicer uses, minus protobuf and the network); "gRPC" is ``VlaClient.infer`` on loopback, timed by the
caller, so it includes client-side encoding (JPEG too) and server-side decoding. Calls alternate so
machine noise hits both alike.

Three overhead figures: the p50 difference (the budget's definition; on a busy machine it also counts
the waits for a core at each extra thread hop), the p50 of ``round trip - server handler time`` per
call (transport alone), and the extra CPU time per gRPC call (client + server; what the overhead would
be on an idle machine).

Throughput: N closed-loop clients (1, 4, 8, 16) for a fixed time against one server with batching on
(max_batch 16, 2 ms window) and off (max_batch 1).

Budgets (DESIGN §10, issue 5): gRPC overhead ≤ 2 ms p50 over in-process; 8 clients ≥ 1.5× one client's
throughput on CPU (≥ 4× is the GPU goal).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time
from typing import Any

import numpy as np
import torch

from services.common.clients.vla import AsyncVlaClient, VlaClient, synthetic_observation
from services.vla_server.engine import EngineConfig, VlaEngine
from services.vla_server.server import ServerThread, VlaServer, VlaServerConfig

BUDGET_OVERHEAD_P50_MS = 2.0
BUDGET_SPEEDUP_8_CPU = 1.5
BUDGET_SPEEDUP_8_GPU = 4.0
CLIENTS = (1, 4, 8, 16)


def _pct(xs: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(xs), q))


def _server(args: argparse.Namespace, max_batch: int, delay_ms: float) -> ServerThread:
    engine = VlaEngine.load(
        args.preset,
        device=args.device,
        dtype=args.dtype,
        config=EngineConfig(max_batch=max_batch, max_queue_delay_ms=delay_ms),
    )
    return ServerThread(VlaServer(VlaServerConfig(host="127.0.0.1", port=0), engine)).start()


def latency(args: argparse.Namespace) -> dict[str, Any]:
    """p50/p99 of in-process and gRPC calls, one at a time, raw and JPEG."""
    srv = _server(args, max_batch=16, delay_ms=2.0)
    engine = srv.server.engine
    assert engine is not None
    obs = synthetic_observation(0)

    async def timed_in_process(seed: int) -> float:
        t0 = time.perf_counter()
        await engine.infer(obs, seed=seed, num_steps=args.num_steps)
        return 1e3 * (time.perf_counter() - t0)

    out: dict[str, Any] = {}
    try:
        for encoding in ("raw", "jpeg"):
            with VlaClient(f"127.0.0.1:{srv.port}", timeout=30, token="", image_encoding=encoding) as client:
                for k in range(5):  # warm the channel and the JIT-free paths
                    client.infer(obs, seed=k, num_steps=args.num_steps)
                    srv.call(timed_in_process(k))
                local, remote, server_ms = [], [], []
                cpu_local = cpu_remote = 0.0
                for k in range(args.iters):
                    c0 = time.process_time()
                    local.append(srv.call(timed_in_process(k)))
                    c1 = time.process_time()
                    t0 = time.perf_counter()
                    chunk = client.infer(obs, seed=k, num_steps=args.num_steps)
                    remote.append(1e3 * (time.perf_counter() - t0))
                    cpu_local, cpu_remote = cpu_local + c1 - c0, cpu_remote + time.process_time() - c1
                    server_ms.append(chunk.server_ms)
            out[encoding] = {
                "in_process_p50_ms": _pct(local, 50),
                "in_process_p99_ms": _pct(local, 99),
                "grpc_p50_ms": _pct(remote, 50),
                "grpc_p99_ms": _pct(remote, 99),
                "server_p50_ms": _pct(server_ms, 50),
                "wire_p50_ms": _pct([r - s for r, s in zip(remote, server_ms, strict=True)], 50),
                "overhead_p50_ms": _pct(remote, 50) - _pct(local, 50),
                # CPU time of the whole process (client, server, model) per call: immune to waiting for a core.
                "cpu_overhead_ms": 1e3 * (cpu_remote - cpu_local) / args.iters,
            }
    finally:
        srv.stop()
    return out


async def _closed_loop(target: str, n: int, seconds: float) -> tuple[float, list[float]]:
    """``n`` clients each sending the next request as soon as the last one answers."""
    obs = [synthetic_observation(i) for i in range(n)]
    async with AsyncVlaClient(target, timeout=60, token="") as client:
        await client.infer(obs[0], seed=0)
        lat: list[float] = []
        stop_at = time.perf_counter() + seconds

        async def worker(i: int) -> int:
            done = 0
            while time.perf_counter() < stop_at:
                t0 = time.perf_counter()
                await client.infer(obs[i], seed=done)
                lat.append(1e3 * (time.perf_counter() - t0))
                done += 1
            return done

        t0 = time.perf_counter()
        counts = await asyncio.gather(*[worker(i) for i in range(n)])
        elapsed = time.perf_counter() - t0
    return sum(counts) / elapsed, lat


def throughput(args: argparse.Namespace) -> dict[str, Any]:
    """Rounds interleave the client counts, so a change in background load hits every count alike."""
    out: dict[str, Any] = {}
    for label, max_batch, delay in (("batching_on", 16, 2.0), ("batching_off", 1, 0.0)):
        srv = _server(args, max_batch=max_batch, delay_ms=delay)
        try:
            engine = srv.server.engine
            assert engine is not None
            done = dict.fromkeys(CLIENTS, 0.0)
            lats: dict[int, list[float]] = {n: [] for n in CLIENTS}
            calls = dict.fromkeys(CLIENTS, 0)
            for _ in range(args.rounds):
                for n in CLIENTS:
                    calls0 = engine.model_calls
                    rate, lat = asyncio.run(_closed_loop(f"127.0.0.1:{srv.port}", n, args.seconds / args.rounds))
                    calls[n] += engine.model_calls - calls0
                    done[n] += rate / args.rounds
                    lats[n] += lat
            rows = {
                n: {
                    "req_per_s": done[n],
                    "speedup": done[n] / done[1],
                    "mean_batch": len(lats[n]) / max(1, calls[n] - args.rounds),  # minus each round's warm-up call
                    "p50_ms": _pct(lats[n], 50),
                    "p99_ms": _pct(lats[n], 99),
                }
                for n in CLIENTS
            }
            out[label] = rows
        finally:
            srv.stop()
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--dtype", default="auto")
    parser.add_argument("--iters", type=int, default=60, help="latency samples per encoding")
    parser.add_argument("--seconds", type=float, default=4.0, help="throughput window per client count")
    parser.add_argument("--rounds", type=int, default=4, help="interleaved rounds over the client counts")
    parser.add_argument("--num-steps", type=int, default=10, help="Euler steps in the latency section")
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--json", action="store_true", help="print one JSON object at the end")
    parser.add_argument("--skip-throughput", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    lat = latency(args)
    import os

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\n== latency, 1 client, 3x224² images, {args.num_steps} steps, preset {args.preset} on {args.device} ==")
    print(f"(load average {load:.1f} on {os.cpu_count()} cores; torch threads {args.threads})")
    head = f"{'wire':6} {'in-proc p50':>12} {'p99':>8} {'gRPC p50':>10} {'p99':>8} {'overhead p50':>13}"
    print(f"{head} {'rtt-server':>11} {'cpu overhead':>13}")
    for enc, r in lat.items():
        print(
            f"{enc:6} {r['in_process_p50_ms']:12.2f} {r['in_process_p99_ms']:8.2f} {r['grpc_p50_ms']:10.2f} "
            f"{r['grpc_p99_ms']:8.2f} {r['overhead_p50_ms']:13.2f} {r['wire_p50_ms']:11.2f} "
            f"{r['cpu_overhead_ms']:13.2f}"
        )
    print("(overhead = gRPC p50 - in-process p50; rtt-server = p50 of round trip minus the server's handler time;")
    print(
        " cpu overhead = extra CPU ms per gRPC call, client + server, which waiting for a busy core does not inflate)"
    )

    if args.skip_throughput:
        return
    thr = throughput(args)
    print(f"\n== throughput, closed-loop clients, {args.seconds:.0f} s each in {args.rounds} interleaved rounds ==")
    print(f"{'batching':13} {'clients':>7} {'req/s':>8} {'speedup':>8} {'mean batch':>11} {'p50 ms':>8} {'p99 ms':>8}")
    for label, rows in thr.items():
        for n, r in rows.items():
            print(
                f"{label:13} {n:7d} {r['req_per_s']:8.1f} {r['speedup']:8.2f} {r['mean_batch']:11.2f} "
                f"{r['p50_ms']:8.2f} {r['p99_ms']:8.2f}"
            )

    overhead = max(r["overhead_p50_ms"] for r in lat.values())
    speedup = thr["batching_on"][8]["speedup"]
    goal = BUDGET_SPEEDUP_8_GPU if args.device.startswith("cuda") else BUDGET_SPEEDUP_8_CPU
    budgets = {
        "grpc_overhead_p50_ms": {"value": overhead, "budget": BUDGET_OVERHEAD_P50_MS, "ok": overhead <= 2.0},
        "speedup_8_clients": {"value": speedup, "budget": goal, "ok": speedup >= goal},
    }
    print("\n== budgets ==")
    for name, b in budgets.items():
        print(f"{name:22} {b['value']:7.2f}  budget {b['budget']:.1f}  {'OK' if b['ok'] else 'MISSED'}")
    if args.json:
        print(json.dumps({"latency": lat, "throughput": thr, "budgets": budgets, "preset": args.preset}))


if __name__ == "__main__":
    main()

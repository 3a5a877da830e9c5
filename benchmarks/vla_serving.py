"""VLA serving: in-process vs gRPC latency, and throughput with concurrent clients, batching on and off.

    .venv/bin/python benchmarks/vla_serving.py [--preset tiny] [--device cpu] [--iters 60] [--seconds 4] [--json]

Latency: one client, 3 cameras at 224² (raw RGB8 and JPEG on the wire), against ``dexmode serve vla`` in its
own process. "in-process" is ``await engine.infer(obs)`` on an identical engine in this process (the same
queue and batch path the servicer uses, minus protobuf and the network); "gRPC" is ``VlaClient.infer`` on
loopback, timed by the caller, so it includes client-side encoding (JPEG too) and server-side decoding.
Calls alternate so machine noise hits both alike.

Overhead figures: the p50 difference (the budget's definition), the p50 of ``round trip - server handler
time`` (transport and codecs), the p50 of a null RPC (``GetMetadata``) after the same idle gap, and the
overhead minus that null RPC (what our code adds over what any unary gRPC call costs on this machine). A
calibration line first prints the loopback TCP round trip back to back and after 50 ms idle: on a VM, waking
a halted vCPU makes every thread hop after an idle gap expensive.

Throughput: N closed-loop clients (1, 4, 8, 16) for a fixed time against one server with batching on
(max_batch 16, 2 ms window) and off (max_batch 1).

Budgets (DESIGN §10, issue 5): gRPC overhead ≤ 2 ms p50 over in-process; 8 clients ≥ 1.5× one client's
throughput on CPU (≥ 4× is the GPU goal).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import subprocess
import sys
import time
from typing import Any

import numpy as np
import torch
from _machine import loopback_wakeup  # benchmarks/ is on sys.path when run as a script

from dexmode.health import wait_grpc_serving
from services.common.clients.vla import AsyncVlaClient, VlaClient
from services.common.net import free_port
from services.common.vla_values import synthetic_observation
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


class ServerProcess:
    """``dexmode serve vla`` in its own process, as a robot would meet it (no shared GIL with the client);
    ``extra`` flags go on its command line (``benchmarks/vla_fleet.py``: metrics port, sampling modes)."""

    def __init__(self, args: argparse.Namespace, max_batch: int, delay_ms: float, extra: tuple[str, ...] = ()) -> None:
        self.port = free_port()
        cmd = [sys.executable, "-m", "dexmode.cli", "serve", "vla", "--preset", args.preset, "--device", args.device]
        cmd += ["--dtype", args.dtype, "--host", "127.0.0.1", "--port", str(self.port), "--threads", str(args.threads)]
        cmd += ["--max-batch", str(max_batch), "--max-queue-delay-ms", str(delay_ms), "--log-level", "warning"]
        cmd += list(extra)
        self.proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)

    def wait_serving(self, timeout: float = 180.0) -> None:
        wait_grpc_serving(
            f"127.0.0.1:{self.port}",
            timeout,
            alive=lambda: self.proc.poll() is None,
            describe=lambda: self.proc.stderr.read() if self.proc.stderr and self.proc.poll() is not None else "",
        )

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(15)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def latency(args: argparse.Namespace) -> dict[str, Any]:
    """p50/p99 of in-process and gRPC calls, one at a time, raw and JPEG, against a server process.

    Each round runs, in turn: the in-process call (this process's own engine, same preset and threads), the gRPC
    ``Infer``, and a null RPC (``GetMetadata``: a small unary through the same server, interceptors included)
    issued after the same idle gap as the ``Infer`` (the length of one in-process call). The null RPC is the
    floor any unary call pays on this machine; ``overhead - null`` is what our code adds on top of it.
    """
    engine = VlaEngine.load(
        args.preset, device=args.device, dtype=args.dtype, config=EngineConfig(max_batch=16, max_queue_delay_ms=2.0)
    )
    loop = asyncio.new_event_loop()
    loop.run_until_complete(engine.start())
    server = ServerProcess(args, max_batch=16, delay_ms=2.0)
    obs = synthetic_observation(0)

    def in_process(seed: int) -> float:
        t0 = time.perf_counter()
        loop.run_until_complete(engine.infer(obs, seed=seed, num_steps=args.num_steps))
        return 1e3 * (time.perf_counter() - t0)

    out: dict[str, Any] = {}
    try:
        for encoding in ("raw", "jpeg"):
            with VlaClient(f"127.0.0.1:{server.port}", timeout=60, token="", image_encoding=encoding) as client:
                server.wait_serving()
                for k in range(5):  # warm the channel, the allocator and both engines
                    client.infer(obs, seed=k, num_steps=args.num_steps)
                    in_process(k)
                local, remote, server_ms, null = [], [], [], []
                for k in range(args.iters):
                    local.append(in_process(k))
                    t0 = time.perf_counter()
                    chunk = client.infer(obs, seed=k, num_steps=args.num_steps)
                    remote.append(1e3 * (time.perf_counter() - t0))
                    server_ms.append(chunk.server_ms)
                    time.sleep(local[-1] / 1e3)  # the same idle gap the server saw before the Infer
                    t0 = time.perf_counter()
                    client.metadata()
                    null.append(1e3 * (time.perf_counter() - t0))
            overhead = _pct(remote, 50) - _pct(local, 50)
            out[encoding] = {
                "in_process_p50_ms": _pct(local, 50),
                "in_process_p99_ms": _pct(local, 99),
                "grpc_p50_ms": _pct(remote, 50),
                "grpc_p99_ms": _pct(remote, 99),
                "server_p50_ms": _pct(server_ms, 50),
                "wire_p50_ms": _pct([r - s for r, s in zip(remote, server_ms, strict=True)], 50),
                "overhead_p50_ms": overhead,
                "null_rpc_p50_ms": _pct(null, 50),
                "overhead_over_null_p50_ms": overhead - _pct(null, 50),
            }
    finally:
        server.stop()
        loop.run_until_complete(engine.stop())
        loop.close()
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

    cal = loopback_wakeup(free_port())
    lat = latency(args)
    import os

    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\n== latency, 1 client, 3x224² images, {args.num_steps} steps, preset {args.preset} on {args.device} ==")
    print(f"(load average {load:.1f} on {os.cpu_count()} cores; torch threads {args.threads})")
    print(
        f"(machine: loopback TCP round trip {cal['tcp_rtt_back_to_back_us']:.0f} us back to back, "
        f"{cal['tcp_rtt_after_50ms_idle_us']:.0f} us after a 50 ms idle gap)"
    )
    head = f"{'wire':6} {'in-proc p50':>12} {'p99':>8} {'gRPC p50':>10} {'p99':>8} {'overhead p50':>13}"
    print(f"{head} {'rtt-server':>11} {'null RPC':>9} {'over null':>10}")
    for enc, r in lat.items():
        print(
            f"{enc:6} {r['in_process_p50_ms']:12.2f} {r['in_process_p99_ms']:8.2f} {r['grpc_p50_ms']:10.2f} "
            f"{r['grpc_p99_ms']:8.2f} {r['overhead_p50_ms']:13.2f} {r['wire_p50_ms']:11.2f} "
            f"{r['null_rpc_p50_ms']:9.2f} {r['overhead_over_null_p50_ms']:10.2f}"
        )
    print("(overhead = gRPC p50 - in-process p50; rtt-server = p50 of round trip minus the server's handler time;")
    print(" null RPC = GetMetadata after the same idle gap: what any unary call costs here; over null = overhead - it)")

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
        report = {"latency": lat, "throughput": thr, "budgets": budgets, "machine": cal, "preset": args.preset}
        print(json.dumps(report))


if __name__ == "__main__":
    main()

"""Episode-log throughput and caller latency (DESIGN §10: no tick waits on Redis; >= 10k frames/s).

    .venv/bin/python benchmarks/episode_log.py [--frames N] [--json] [--url redis://...]

For a full-size frame (63 state, 64 action, 64 VLA action, 14 force, 60 tactile, float32) it measures,
with Redis up and with Redis down (a dead port, so every record spills to disk):

- sustained frames/s: frames built and appended back to back, until all are in Redis (up) or on
  disk (down);
- caller latency per frame, p50/p99/max: ``append_frame`` alone, and building the validated
  ``Frame`` plus ``append_frame`` (what a control tick pays), both back to back and paced at
  ``--rate`` (default 10,000/s, the throughput budget) as a control loop that sleeps between ticks.

Back to back, the caller thread holds the GIL almost all the time, so its tail includes waits for
the drain thread's share of the interpreter; a paced loop leaves it room.

Redis: ``--url``, else ``REDIS_URL``, else a private embedded redis-server.
Budget: >= 10,000 frames/s back to back, and caller p99 <= 0.2 ms at 10,000 frames/s.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import socket
import tempfile
import time
import uuid

import numpy as np

from services.common.episode_log import EpisodeReader, EpisodeWriter, Frame, WriterConfig
from services.common.errors import UnavailableError
from services.common.redis_conn import EmbeddedRedis, redis_url_from_env

BUDGET_FPS = 10_000
BUDGET_P99_MS = 0.2


def _inputs(n: int) -> list[dict[str, object]]:
    rng = np.random.default_rng(0)
    f32 = np.float32
    return [
        dict(
            step=i,
            state=rng.standard_normal(63, dtype=f32),
            action=rng.standard_normal(64, dtype=f32),
            force=rng.standard_normal(14, dtype=f32),
            tactile=rng.standard_normal(60, dtype=f32),
            vla_action=rng.standard_normal(64, dtype=f32),
            hand_source=("vla", "copilot"),
            trigger=0.5,
            sim_time=i * 0.02,
            wall_time=1.8e9 + i * 0.02,
        )
        for i in range(n)
    ]


def _pct(ns: list[int]) -> dict[str, float]:
    a = np.asarray(ns, dtype=np.float64) / 1e6
    return {"p50_ms": float(np.percentile(a, 50)), "p99_ms": float(np.percentile(a, 99)), "max_ms": float(a.max())}


def run_case(url: str, n: int, up: bool, spill_dir: str, rate: float | None, batch: int) -> dict[str, object]:
    """Build and append ``n`` frames, back to back (``rate`` None) or paced at ``rate`` per second.

    Each call is timed twice: ``append_frame`` alone, and ``Frame(...)`` (validation) plus ``append_frame``.
    """
    inputs = _inputs(n)
    eid = f"bench-{uuid.uuid4().hex[:8]}"
    w = EpisodeWriter(url, eid, task="benchmark", config=WriterConfig(spill_dir=spill_dir, batch_size=batch))
    append_ns, total_ns = [], []
    clock, tick = time.perf_counter_ns, time.perf_counter
    t0 = tick()
    for i, kw in enumerate(inputs):
        if rate is not None and (wait := t0 + i / rate - tick()) > 0:
            time.sleep(wait)  # a control loop sleeps between ticks
        a = clock()
        frame = Frame(**kw)  # type: ignore[arg-type]
        b = clock()
        w.append_frame(frame)
        c = clock()
        append_ns.append(c - b)
        total_ns.append(c - a)
    t_appended = tick()
    with contextlib.suppress(UnavailableError):  # Redis down: the records are on disk when append returns
        w.flush(timeout=60 if up else 0.0)
    t_done = tick() if up else t_appended
    stats = w.stats()
    with contextlib.suppress(UnavailableError):  # down: close leaves the spill in spill_dir (removed below)
        w.close(timeout=10 if up else 0.0)
    stored = EpisodeReader(url).frame_count(eid) if up else 0
    if up:
        EpisodeReader(url).delete(eid)
    return {
        "redis": "up" if up else "down (spilling)",
        "load": "back to back" if rate is None else f"paced {rate:.0f}/s",
        "frames": n,
        "frames_per_s": n / (t_done - t0),
        "drain_lag_s": t_done - t_appended,
        "caller_append": _pct(append_ns),
        "caller_build_and_append": _pct(total_ns),
        "stored_in_redis": stored,
        "spilled": stats.spilled,
        "mean_batch": stats.submitted / max(stats.batches, 1),
    }


def _dead_url() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"redis://127.0.0.1:{s.getsockname()[1]}/0"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=20_000)
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--url", default=None, help="Redis URL (default: REDIS_URL, else embedded)")
    ap.add_argument("--rate", type=float, default=float(BUDGET_FPS), help="paced rows: frames per second")
    ap.add_argument("--batch", type=int, default=WriterConfig().batch_size, help="ops per pipeline")
    args = ap.parse_args()
    url = args.url or redis_url_from_env()
    server = None if url else EmbeddedRedis().start()
    url = url or (server.url if server else "")
    try:
        with tempfile.TemporaryDirectory(prefix="dexmode-bench-spill-") as spill:
            run_case(url, min(args.frames, 2_000), True, spill, None, args.batch)  # warm-up
            results = [
                run_case(target, args.frames, up, spill, rate, args.batch)
                for rate in (None, args.rate)
                for target, up in ((url, True), (_dead_url(), False))
            ]
    finally:
        if server:
            server.stop()
    burst = [r for r in results if r["load"] == "back to back"]
    paced = [r for r in results if r["load"] != "back to back"]
    ok_fps = all(r["frames_per_s"] >= BUDGET_FPS for r in burst)  # type: ignore[operator]
    ok_p99 = all(r["caller_build_and_append"]["p99_ms"] <= BUDGET_P99_MS for r in paced)  # type: ignore[index]
    report = {
        "budget": {"frames_per_s": BUDGET_FPS, "caller_p99_ms": BUDGET_P99_MS},
        "within_budget": ok_fps and ok_p99,
    }
    report |= {"redis_url": "embedded" if server else url, "batch": args.batch, "results": results}
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"episode log, full-size frame (265 float32), {args.frames} frames per row, Redis {report['redis_url']}")
    print(
        f"{'redis':<16} {'load':<14} {'frames/s':>9} {'append p50/p99/max ms':>23} {'build+append p50/p99/max ms':>29}"
    )
    for r in results:
        a, b = r["caller_append"], r["caller_build_and_append"]
        cols = [f"{d['p50_ms']:.4f}/{d['p99_ms']:.4f}/{d['max_ms']:.2f}" for d in (a, b)]  # type: ignore[index]
        print(f"{r['redis']:<16} {r['load']:<14} {r['frames_per_s']:>9.0f} {cols[0]:>23} {cols[1]:>29}")
    print(f"budget >= {BUDGET_FPS} frames/s back to back: {'met' if ok_fps else 'NOT met'}; ", end="")
    print(f"caller p99 <= {BUDGET_P99_MS} ms at {args.rate:.0f} frames/s: {'met' if ok_p99 else 'NOT met'}")


if __name__ == "__main__":
    main()

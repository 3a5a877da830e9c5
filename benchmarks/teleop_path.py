"""The teleop path's cost (DESIGN §12): device -> robot latency, feedback rate, link loss to hold.

    .venv/bin/python benchmarks/teleop_path.py [--commands N] [--kills K] [--json]

Real processes on loopback ports of their own: a robot gateway (null backend) and a teleop gateway, with an
embedded Redis for the episode log.

- **Latency.** The robot gateway runs lockstep teleop, so a tick runs the moment a command arrives and its
  feedback acknowledges it. A WebSocket device sends a reading and waits for the feedback that acknowledges it;
  the baseline, in the same run, is an operator on the robot gateway's own Teleop stream doing the same. The
  teleop path's added round trip (device -> teleop gateway -> robot, and the feedback back through it) bounds
  what it adds one way. Budget: <= 5 ms p99 added.
- **Feedback rate.** Real time at 50 Hz: feedback messages and stereo frame sets per second at a device.
- **Link loss to hold.** Real time; a device streams, the teleop gateway is killed (SIGKILL), and the episode log
  says when the robot's hands went to ``hold``. Budget: <= 100 ms.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.common import embodiment as emb  # noqa: E402
from services.common.clients.robot import RobotGatewayClient  # noqa: E402
from services.common.net import free_port  # noqa: E402
from services.common.redis_conn import EmbeddedRedis  # noqa: E402
from services.common.teleop import TeleopCommand, TeleopTargets  # noqa: E402
from tests.robot_gateway import procs  # noqa: E402
from tests.teleop_gateway.test_gateway import ARM, GLOVE, Device  # noqa: E402

LATENCY_BUDGET_MS, HOLD_BUDGET_MS = 5.0, 100.0


def robot(tmp: Path, redis_url: str, clock: str) -> tuple[procs.Proc, int, int]:
    rest, grpc_port = free_port(), free_port()
    cmd = [*procs.DEXMODE, "serve", "robot", "--backend", "null", "--clock", clock, "--port", str(rest),
           "--grpc-port", str(grpc_port), "--host", "127.0.0.1", "--vla-target", "", "--copilot-target", "",
           "--redis-url", redis_url]  # fmt: skip
    proc = procs.Proc(f"robot-{clock}", cmd, tmp).start()
    procs.wait_http_ready(f"http://127.0.0.1:{rest}/readyz", proc)
    return proc, rest, grpc_port


def teleop(tmp: Path, rest: int, grpc_port: int) -> tuple[procs.Proc, int]:
    http = free_port()
    cmd = [*procs.DEXMODE, "serve", "teleop", "--port", str(http), "--grpc-port", str(free_port()),
           "--host", "127.0.0.1", "--robot-url", f"http://127.0.0.1:{rest}",
           "--robot-grpc", f"127.0.0.1:{grpc_port}"]  # fmt: skip
    proc = procs.Proc("teleop", cmd, tmp).start()
    procs.wait_http_ready(f"http://127.0.0.1:{http}/readyz", proc)
    return proc, http


def pct(xs: list[float], q: float) -> float:
    return round(float(np.percentile(np.asarray(xs) * 1e3, q)), 3)


def latency(tmp: Path, redis_url: str, n: int) -> dict[str, Any]:
    rb, rest, grpc_port = robot(tmp, redis_url, "lockstep")
    tg, http = teleop(tmp, rest, grpc_port)
    out: dict[str, Any] = {}
    try:
        gw = RobotGatewayClient(f"http://127.0.0.1:{rest}", f"127.0.0.1:{grpc_port}")
        # the baseline: an operator on the robot's own stream
        eid = gw.create_episode({"task": "idle", "mode": "teleop", "max_steps": 1_000_000})["id"]
        direct = []
        with gw.teleop() as stream:
            arm = np.r_[ARM["left"], ARM["right"]].astype(np.float32)
            for seq in range(1, n + 1):
                t0 = time.perf_counter()
                stream.send(TeleopCommand(seq, TeleopTargets(arm=arm)))
                while stream.recv(timeout=5).acked_seq < seq:
                    pass
                direct.append(time.perf_counter() - t0)
        gw.stop_episode(eid)
        time.sleep(0.3)
        eid = gw.create_episode({"task": "idle", "mode": "teleop", "max_steps": 1_000_000})["id"]
        dev = Device(f"ws://127.0.0.1:{http}/v1/devices")
        path = []
        for _ in range(n):
            t0 = time.perf_counter()
            seq = dev.reading(arm=ARM)
            dev.until(lambda m, seq=seq: m["type"] == "feedback" and m["acked_seq"] >= seq)
            path.append(time.perf_counter() - t0)
        dev.close()
        gw.stop_episode(eid)
        gw.close()
        warm = n // 10  # connections and caches warm up on the first ones
        direct, path = direct[warm:], path[warm:]
        out = {"samples": len(path), "direct_rtt_ms": {"p50": pct(direct, 50), "p99": pct(direct, 99)},
               "path_rtt_ms": {"p50": pct(path, 50), "p99": pct(path, 99)}}  # fmt: skip
        out["added_ms"] = {q: round(out["path_rtt_ms"][q] - out["direct_rtt_ms"][q], 3) for q in ("p50", "p99")}
    finally:
        tg.stop()
        rb.stop()
    return out


def realtime(tmp: Path, redis_url: str, kills: int, seconds: float = 5.0) -> dict[str, Any]:
    from services.common.episode_log.reader import EpisodeReader

    rb, rest, grpc_port = robot(tmp, redis_url, "realtime")
    gw = RobotGatewayClient(f"http://127.0.0.1:{rest}", None)
    holds: list[float] = []
    try:
        n_fb, n_img = _feedback_rate(tmp, gw, rest, grpc_port, seconds)
        for k in range(kills):
            tg, http = teleop(tmp, rest, grpc_port)
            eid = gw.create_episode({"task": "idle", "mode": "teleop", "max_steps": 1_000_000})["id"]
            dev = Device(f"ws://127.0.0.1:{http}/v1/devices", device=f"exo{k}")
            for _ in range(50):
                dev.reading(arm=ARM, glove=GLOVE)
                time.sleep(1 / emb.CONTROL_HZ)
            killed_at = time.time()
            tg.kill9()
            time.sleep(0.5)
            gw.stop_episode(eid)
            time.sleep(0.3)
            with EpisodeReader(redis_url) as reader:
                held = [f for f in reader.frames(eid) if f.wall_time >= killed_at and f.hand_source == ("hold", "hold")]
            holds.append(held[0].wall_time - killed_at if held else float("inf"))
    finally:
        gw.close()
        rb.stop()
    return {"feedback_hz": round(n_fb / seconds, 1), "stereo_frames_hz": round(n_img / seconds, 1),
            "link_loss_to_hold_ms": {"median": pct(holds, 50), "max": round(max(holds) * 1e3, 3),
                                     "trials": len(holds)}}  # fmt: skip


def _feedback_rate(tmp: Path, gw: RobotGatewayClient, rest: int, grpc_port: int, seconds: float) -> tuple[int, int]:
    """Feedback messages and stereo frame sets a device with ``images`` receives in ``seconds`` of real time."""
    from websockets.sync.client import connect

    from services.teleop_gateway.readings import decode_frame, encode_frame

    tg, http = teleop(tmp, rest, grpc_port)
    eid = gw.create_episode({"task": "idle", "mode": "teleop", "max_steps": 1_000_000})["id"]
    try:
        with connect(f"ws://127.0.0.1:{http}/v1/devices", max_size=None) as ws:
            ws.send(encode_frame({"type": "hello", "station": "s", "device": "vr", "feedback": True, "images": True}))
            decode_frame(ws.recv(timeout=5))
            n_fb = n_img = seq = 0
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                seq += 1
                ws.send(encode_frame({"type": "reading", "seq": seq, "t": time.monotonic(), "arm": ARM}))
                try:
                    while True:
                        msg = decode_frame(ws.recv(timeout=0.0))
                        if msg.get("type") == "feedback":
                            n_fb += 1
                            n_img += int({"head_left", "head_right"} <= set(msg.get("images") or {}))
                except TimeoutError:
                    time.sleep(1 / emb.CONTROL_HZ)
    finally:
        gw.stop_episode(eid)
        tg.stop()
    return n_fb, n_img


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--commands", type=int, default=1000)
    parser.add_argument("--kills", type=int, default=5)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    with EmbeddedRedis() as redis, tempfile.TemporaryDirectory() as tmp:
        report = {"latency": latency(Path(tmp), redis.url, args.commands),
                  **realtime(Path(tmp), redis.url, args.kills)}  # fmt: skip
    report["budgets"] = {"added_p99_ms": LATENCY_BUDGET_MS, "link_loss_to_hold_ms": HOLD_BUDGET_MS}
    report["within_budget"] = bool(report["latency"]["added_ms"]["p99"] <= LATENCY_BUDGET_MS
                                   and report["link_loss_to_hold_ms"]["max"] <= HOLD_BUDGET_MS)  # fmt: skip
    if args.json:
        print(json.dumps(report, indent=2))
        return
    lat = report["latency"]
    for name, key in (("the robot's own stream", "direct_rtt_ms"), ("through the teleop gateway", "path_rtt_ms")):
        print(f"round trip, {name}: p50 {lat[key]['p50']} ms, p99 {lat[key]['p99']} ms")
    print(f"added by the teleop path: p50 {lat['added_ms']['p50']} ms, p99 {lat['added_ms']['p99']} ms "
          f"(budget {LATENCY_BUDGET_MS} ms)")  # fmt: skip
    print(f"feedback {report.get('feedback_hz')} Hz, stereo frames {report.get('stereo_frames_hz')} Hz")
    hold = report["link_loss_to_hold_ms"]
    print(f"link loss to hold: median {hold['median']} ms, max {hold['max']} ms over {hold['trials']} kills "
          f"(budget {HOLD_BUDGET_MS} ms)")  # fmt: skip


if __name__ == "__main__":
    main()

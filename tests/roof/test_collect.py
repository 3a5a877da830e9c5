"""`dexmode collect` through the whole real path, and what the episodes it logs hold.

Real processes on free ports: a copilot server (the shipped skills), a robot gateway on the lockstep MuJoCo
tabletop in teleop mode, a teleop gateway; the expert is the virtual operator over the device protocol; the log
is a Redis this session started. Then `dexmode episodes list/show` read it back as a user would.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from services.common import embodiment as emb
from services.common.net import free_port
from tests.robot_gateway import procs

pytestmark = pytest.mark.timeout(600)


def _dexmode(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*procs.DEXMODE, *args], capture_output=True, text=True, env=env, cwd=procs.ROOT, check=False)


def test_collect_logs_training_ready_teleop_episodes(tmp_path: Path, redis_url: str) -> None:
    from services.common.episode_log.reader import EpisodeReader

    rest, grpc_port, http, copilot = free_port(), free_port(), free_port(), free_port()
    started = [procs.copilot_server(copilot, tmp_path).start()]
    try:
        procs.wait_grpc_serving(f"127.0.0.1:{copilot}", started[0], timeout=120)
        started.append(procs.Proc("robot", [*procs.DEXMODE, "serve", "robot", "--backend", "mujoco", "--scene",
                                            "tabletop", "--clock", "lockstep", "--port", str(rest), "--grpc-port",
                                            str(grpc_port), "--host", "127.0.0.1", "--vla-target", "",
                                            "--copilot-target", f"127.0.0.1:{copilot}", "--redis-url", redis_url],
                                  tmp_path, {"MUJOCO_GL": "egl"}).start())  # fmt: skip
        procs.wait_http_ready(f"http://127.0.0.1:{rest}/readyz", started[-1], timeout=120)
        started.append(procs.Proc("teleop", [*procs.DEXMODE, "serve", "teleop", "--port", str(http), "--grpc-port",
                                             str(free_port()), "--host", "127.0.0.1", "--robot-url",
                                             f"http://127.0.0.1:{rest}", "--robot-grpc", f"127.0.0.1:{grpc_port}"],
                                  tmp_path).start())  # fmt: skip
        procs.wait_http_ready(f"http://127.0.0.1:{http}/readyz", started[-1])
        env = {**os.environ, "REDIS_URL": redis_url, "MUJOCO_GL": "egl"}
        targets = ["--gateway", f"http://127.0.0.1:{rest}", "--teleop", f"http://127.0.0.1:{http}"]
        args = ["--task", "tabletop_pick", "--episodes", "2", "--seed", "3", "--json", *targets]
        done = _dexmode("collect", *args, env=env)
        assert done.returncode == 0, done.stderr[-2000:]
        report = json.loads(done.stdout)
        assert [e["seed"] for e in report["episodes"]] == [3, 4]
        assert set(report) >= {"episodes", "success_rate", "wall_s"}
        ids = [e["id"] for e in report["episodes"]]
        listed = _dexmode("episodes", "list", env=env)
        assert listed.returncode == 0 and all(i in listed.stdout for i in ids), listed.stdout + listed.stderr
        with EpisodeReader(redis_url) as reader:
            for eid, ep in zip(ids, report["episodes"], strict=True):
                shown = _dexmode("episodes", "show", eid, "--json", env=env)
                assert shown.returncode == 0, shown.stderr
                summary = json.loads(shown.stdout)
                assert summary["ticks"] == ep["steps"] > 0
                assert summary["cameras"] == dict.fromkeys(emb.VLA_CAMERAS, summary["ticks"])
                frames = list(reader.frames(eid))
                owned = np.array(["copilot" in f.hand_source for f in frames])
                trigger = np.array([f.trigger for f in frames])
                command_trigger = np.array([f.action[emb.TRIGGER] for f in frames])
                assert owned.any(), "the expert's pedal hands the hand to the copilot while it lifts"
                assert (trigger[owned] == 1.0).all() and (command_trigger[owned] == 1.0).all()
                assert (trigger[~owned] == 0.0).all()  # teleop: no VLA, so c = 0 unless a copilot owns a hand
                held = [f.step for f in frames if f.hand_source[0] != "teleop"]
                assert not held, (held[:5], held[-5:], len(frames))
    finally:
        for proc in reversed(started):
            proc.stop()

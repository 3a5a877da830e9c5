"""The autonomous demo: the whole stack on the embedded default, one episode through REST.

``dexmode up`` semantics (the compose file's services as local processes, embedded Redis), then
``POST /v1/episodes`` with the shipped demo checkpoint driving the robot in ``tabletop``; a summary
line every second; at the end a head-camera GIF and a plot read back from the episode log in ``out/``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

from services.common import embodiment as emb
from services.common.tasks import DEMO_TASK

REPO = Path(__file__).resolve().parent.parent
DEMO_CHECKPOINT = REPO / "services/vla_server/checkpoints/demo"
DEMO_SEED = 5000
"""The first evaluation seed (``dexmode eval vla``'s default): a scene the demo checkpoint was not trained on."""
GATEWAY = "http://127.0.0.1:8080"


def demo_instruction(seed: int) -> str:
    """The instruction the demo checkpoint was trained with for this scene seed (the rightmost object)."""
    from sim.simulator import Simulator
    from sim.tasks.tabletop_pick import OBJECT_WORDS, choose_target

    sim = Simulator("tabletop")
    try:
        sim.reset(seed)
        return f"pick up the {OBJECT_WORDS[choose_target(sim)]}"
    finally:
        sim.close()


def _line(snap: dict[str, Any]) -> str:
    m = snap.get("metrics", {})
    chunks = m.get("chunks", {})
    src = m.get("hand_sources", {})
    fmt_src = " ".join(
        f"{side}:{'/'.join(f'{k}={v}' for k, v in sorted(c.items()))}" for side, c in sorted(src.items())
    )
    return (
        f"[demo] step {snap.get('step', 0):4d}  {m.get('tick_rate_hz', 0):5.1f} Hz  "
        f"chunk p50 {chunks.get('latency_ms_p50') or 0:6.1f} ms ({chunks.get('received', 0)} recv, "
        f"{chunks.get('failures', 0)} fail)  copilot ticks {m.get('copilot_ticks', 0):4d}  "
        f"overruns {m.get('overruns', 0)}  hands {fmt_src}"
    )


def run_autonomous_demo(out: Path, seconds: float = 10.0, seed: int = DEMO_SEED) -> int:
    from dexmode.launcher import Launcher, LaunchError
    from dexmode.report import load_series, plot_episode, write_gif
    from services.common.clients.robot import RobotGatewayClient
    from services.common.episode_log import EpisodeReader
    from services.common.errors import DexmodeError
    from services.common.store import store_dir

    os.environ.setdefault("MUJOCO_GL", "egl")
    if DEMO_CHECKPOINT.is_dir():
        os.environ.setdefault("VLA_CHECKPOINT", str(DEMO_CHECKPOINT))
    launcher = Launcher(log_dir=out / "logs")
    print(f"[demo] starting the stack from docker-compose.yml as local processes (logs in {out / 'logs'}/)")
    try:
        launcher.start(on_healthy=lambda n: print(f"[demo]   {n} healthy"))
    except LaunchError as exc:
        print(f"[demo] the stack did not start: {exc}")
        return 1
    try:
        instruction = demo_instruction(seed)
        spec = {
            "task": DEMO_TASK,
            "instruction": instruction,
            "mode": "autonomous",
            "seed": seed,
            "max_steps": int(round(seconds * emb.CONTROL_HZ)),
            "policy": {"copilot_hand": "right", "skill": "hold"},
        }
        gateway = RobotGatewayClient(GATEWAY, grpc_target=None, timeout=30.0)
        try:
            snap = gateway.create_episode(spec)
        except DexmodeError as exc:  # "POST /v1/episodes answered <status>: <detail>", or unreachable
            print(f"[demo] {exc}")
            return 1
        eid = snap["id"]
        print(f"[demo] episode {eid}: {instruction!r} (seed {seed}, {spec['max_steps']} ticks at {emb.CONTROL_HZ} Hz)")
        while True:
            time.sleep(1.0)
            snap = gateway.get_episode(eid)
            print(_line(snap), flush=True)
            if snap.get("status") not in ("running", "starting", "pending"):
                break
            if dead := launcher.dead():
                print(f"[demo] service(s) died: {dead}")
                return 1
        print(
            f"[demo] episode {eid} {snap.get('status')} ({snap.get('reason')}) after {snap.get('step')} steps; "
            f"task success {snap.get('success')}, measured {snap.get('task')}"
        )
        url = launcher.redis_url
        assert url is not None
        with EpisodeReader(url) as reader:
            s = reader.summary(eid)
            print(f"[demo] logged: {s.ticks} ticks (steps {s.first_step}..{s.last_step}), {s.duration_s:.2f} s, "
                  f"events {dict(s.events_by_kind)}, cameras {dict(s.cameras)}")  # fmt: skip
            out.mkdir(parents=True, exist_ok=True)
            plot = plot_episode(load_series(reader, eid), out / "episode.png", title=f"{eid}: {instruction}")
            n = write_gif(reader, eid, out / "head_left.gif")
            print(f"[demo] wrote {plot} and {out / 'head_left.gif'} ({n} frames), both read back from Redis")
        if not os.environ.get("REDIS_URL"):
            print(f"[demo] the episode stays in the embedded store ({store_dir()}): dexmode episodes show {eid}")
        return 0 if snap.get("status") == "completed" else 1
    finally:
        launcher.stop()
        print("[demo] all services stopped")

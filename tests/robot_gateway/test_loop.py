"""The control loop in-process on the null backend: logging, alignment, lockstep, outages, copilot, e-stop."""

from __future__ import annotations

import threading
import time

import numpy as np

from services.common import embodiment as emb
from services.common.teleop import Feedback, Pedals
from services.common.types import ActionChunk, Observation
from services.robot_gateway.backends import make_backend
from services.robot_gateway.config import EpisodeSpec, GatewayConfig
from services.robot_gateway.loop import ControlLoop, LoopDeps
from services.robot_gateway.sinks import MemorySink
from services.robot_gateway.teleop import FeedbackHub

from .conftest import ScriptedCopilot, ScriptedPolicy, wait_until


def run_loop(spec: EpisodeSpec, policy=None, copilot=None, clock="realtime", latency_ticks=None, start=True, **cfg_kw):
    backend = make_backend("null", clock=clock)
    backend.connect()
    backend.record = True
    sink = MemorySink(keep=100_000)
    cfg = GatewayConfig(backend="null", lockstep_latency_ticks=latency_ticks, copilot_stale_s=0.15, **cfg_kw)
    deps = LoopDeps(backend, sink, policy, copilot.open if copilot else None)
    loop = ControlLoop("t", spec, cfg, deps)
    if start:
        loop.start()
    return loop, backend, sink


def spec(task: str = "tabletop_pick", **kw) -> EpisodeSpec:
    return EpisodeSpec(task, "pick up the cube", **kw)


def kinds(sink: MemorySink) -> list[str]:
    return [k for k, _, _ in sink.events]


def test_frames_are_the_ticks_that_ran_and_what_the_backend_received(policy: ScriptedPolicy) -> None:
    loop, backend, sink = run_loop(spec(max_steps=60), policy)
    assert loop.join(10) and loop.status == "completed"
    steps = [f.step for f in sink.frames]
    assert steps == list(range(60))
    assert len(backend.received) == 60
    for f, got in zip(sink.frames, backend.received, strict=True):
        assert np.array_equal(f.command[: emb.STATE_DIM], got)
    assert kinds(sink)[0] == "start" and kinds(sink)[-1] == "stop"
    assert {f.hand_sources for f in list(sink.frames)[5:]} == {("vla", "vla")}


def test_lockstep_places_chunks_latency_ticks_ahead() -> None:
    pol = ScriptedPolicy(latency_s=0.05)  # 50 ms = 2.5 ticks -> 3 ticks when measured
    loop, _, sink = run_loop(spec(max_steps=120, chunk_threshold=10), pol, clock="lockstep")
    assert loop.join(30)
    chunks = [f for k, _, f in sink.events if k == "chunk"]
    assert chunks and all(c["arrival"] - c["obs_step"] == 3 for c in chunks)
    first = chunks[0]["arrival"]
    assert all(f.hand_sources == ("hold", "hold") for f in list(sink.frames)[:first])
    assert sink.frames[first].hand_sources == ("vla", "vla")
    loop2, _, sink2 = run_loop(spec(max_steps=80), ScriptedPolicy(), clock="lockstep", latency_ticks=5)
    assert loop2.join(30)
    assert all(f["arrival"] - f["obs_step"] == 5 for k, _, f in sink2.events if k == "chunk")


def test_dead_vla_holds_within_one_tick_and_resumes() -> None:
    pol = ScriptedPolicy()
    loop, backend, sink = run_loop(spec(max_steps=100_000, chunk_threshold=49), pol)
    wait_until(lambda: loop.step > 20)
    pol.down = True
    wait_until(lambda: "vla_lost" in kinds(sink))
    lost_step = next(s for k, s, _ in sink.events if k == "vla_lost")
    wait_until(lambda: loop.step > lost_step + 10)
    after = [f for f in list(sink.frames) if f.step >= lost_step]
    assert all(f.hand_sources == ("hold", "hold") and f.arm_source == "hold" for f in after)
    held = [f.command[: emb.STATE_DIM] for f in after]
    assert all(np.array_equal(h, held[0]) for h in held)  # hold = the last command, never a stale chunk
    pol.down = False
    wait_until(lambda: "vla_restored" in kinds(sink), timeout=5)
    wait_until(lambda: sink.frames[-1].hand_sources == ("vla", "vla"), timeout=5)
    loop.stop()
    assert loop.join(5)


def test_trigger_engages_copilot_for_the_configured_hand_and_copilot_outage_holds() -> None:
    pol, cop = ScriptedPolicy(trigger_from=40), ScriptedCopilot()
    loop, backend, sink = run_loop(spec("tabletop_pick_left", max_steps=100_000, chunk_threshold=49), pol, cop)
    wait_until(lambda: any(f.hand_sources == ("copilot", "vla") for f in list(sink.frames)), timeout=10)
    engage = next((s, f) for k, s, f in sink.events if k == "copilot_engage")
    assert engage[1]["side"] == "left" and engage[1]["skill"] == "hold" and engage[0] >= 40
    wait_until(lambda: loop.step > engage[0] + 30)
    frames = [f for f in list(sink.frames) if f.step > engage[0] + 5]
    assert all(f.hand_sources == ("copilot", "vla") for f in frames) and all(f.trigger == 1.0 for f in frames)
    # the copilot's targets (prev + 0.002 per copilot step) reach the backend: the left hand keeps moving
    lh = [backend.received[f.step][emb.LEFT_HAND] for f in frames]
    assert np.all(lh[-1] > lh[0])
    cop.down = True
    wait_until(lambda: "copilot_lost" in kinds(sink), timeout=5)
    lost = next(s for k, s, _ in sink.events if k == "copilot_lost")
    wait_until(lambda: loop.step > lost + 3)
    assert [f.hand_sources for f in list(sink.frames) if f.step > lost][:3] == [("hold", "vla")] * 3
    cop.down = False
    wait_until(lambda: sink.frames[-1].hand_sources == ("copilot", "vla"), timeout=5)
    loop.stop()
    assert loop.join(5)
    assert kinds(sink)[-2:] == ["copilot_release", "stop"]


def test_a_pedal_engaged_copilot_is_logged_as_trigger_one() -> None:
    loop, _, sink = run_loop(spec(mode="teleop", max_steps=100_000), copilot=ScriptedCopilot())
    stop = threading.Event()

    def operator() -> None:  # the right pedal pressed from the 20th command on
        for seq in range(1, 100_000):
            if stop.wait(0.01):
                return
            loop.deps.teleop.update(seq, None, None, None, Pedals(right=seq >= 20))

    sender = threading.Thread(target=operator, daemon=True)
    sender.start()
    wait_until(lambda: sum(f.hand_sources[1] == "copilot" for f in list(sink.frames)) > 20, timeout=10)
    stop.set()
    sender.join(5)
    loop.stop()
    assert loop.join(5)
    frames = list(sink.frames)
    engaged = [f for f in frames if "copilot" in f.hand_sources]
    assert engaged and all(f.trigger == 1.0 and f.command[emb.TRIGGER] == 1.0 for f in engaged)
    assert all(f.trigger == 0.0 for f in frames if "copilot" not in f.hand_sources)  # no VLA in teleop: c = 0


def test_lockstep_teleop_without_an_operator_holds_each_tick_after_the_wait() -> None:
    t0 = time.monotonic()
    loop, backend, sink = run_loop(spec(mode="teleop", max_steps=8), clock="lockstep", lockstep_teleop_wait_s=0.05)
    assert loop.join(10) and loop.status == "completed"
    assert time.monotonic() - t0 >= 8 * 0.05  # each tick waited for a command that never came...
    assert all(f.arm_source == "hold" and f.hand_sources == ("hold", "hold") for f in sink.frames)  # ...and held
    assert all(np.array_equal(b, backend.received[0]) for b in backend.received)


def test_estop_holds_until_reset(policy: ScriptedPolicy) -> None:
    loop, backend, sink = run_loop(spec(max_steps=100_000), policy)
    wait_until(lambda: loop.step > 10)
    loop.deps.estop.set()
    s0 = loop.step + 1
    wait_until(lambda: loop.step > s0 + 10)
    held = [f for f in list(sink.frames) if f.step >= s0]
    assert all(f.hand_sources == ("hold", "hold") for f in held)
    assert all(np.array_equal(f.command[:63], held[0].command[:63]) for f in held)
    loop.deps.estop.clear()
    wait_until(lambda: sink.frames[-1].hand_sources == ("vla", "vla"), timeout=5)
    loop.stop()
    assert loop.join(5)


def test_lockstep_on_the_sim_is_deterministic_with_a_fixed_latency() -> None:
    runs = []
    for _ in range(2):
        backend = make_backend("mujoco", clock="lockstep", lockstep_latency_ticks=3)
        backend.connect()
        sink = MemorySink(keep=1000)
        deps = LoopDeps(backend, sink, ScriptedPolicy(latency_s=0.01))
        loop = ControlLoop("det", spec(max_steps=80, seed=5), GatewayConfig(image_hz=0), deps)
        loop.start()
        assert loop.join(60) and loop.status == "completed"
        backend.disconnect()
        runs.append(np.stack([f.command for f in sink.frames]))
    assert runs[0].shape == (80, emb.ACTION_DIM) and np.array_equal(runs[0], runs[1])


def test_robot_lost_mid_episode_fails_the_episode_with_a_fault() -> None:
    from services.robot_gateway.backends.hardware import HardwareBackend

    backend = HardwareBackend(spawn="null", request_timeout_s=0.5)
    backend.connect()
    sink = MemorySink()
    loop = ControlLoop("lost", spec(mode="teleop", max_steps=100_000), GatewayConfig(), LoopDeps(backend, sink))
    loop.start()
    wait_until(lambda: loop.step > 10)
    backend._proc.kill()  # the robot driver dies
    assert loop.join(10) and loop.status == "failed"
    assert kinds(sink)[-2:] == ["fault", "stop"] and "driver" in loop.reason
    backend.disconnect()


def test_temporal_ensembling_runs_and_blends(policy: ScriptedPolicy) -> None:
    loop, _, sink = run_loop(spec(max_steps=80, chunk_threshold=45, temporal_ensemble=True), policy)
    assert loop.join(10) and loop.status == "completed"
    assert {f.hand_sources for f in list(sink.frames)[10:]} == {("vla", "vla")}


def test_real_time_chunking_sends_the_tail_and_the_next_chunk_continues_it() -> None:
    """A real tiny VLA in-process: with RTC each new chunk starts where the old one was at the switch tick."""
    import torch

    from services.vla_server.engine import EngineConfig, VlaEngine
    from services.vla_server.rtc import parse_prefix

    torch.set_num_threads(1)
    engine = VlaEngine.load("tiny", config=EngineConfig(warmup=False))
    sent: list[dict] = []
    chunks: dict[int, np.ndarray] = {}

    def infer(obs, **rtc):  # type: ignore[no-untyped-def]
        sent.append({"step": obs.step, **rtc})
        prefix = parse_prefix(rtc.get("previous_tail"), rtc.get("expected_delay_steps", 0), engine.horizon)
        chunk = engine.infer_blocking(obs, seed=obs.step, num_steps=4, prefix=prefix)
        chunks[obs.step] = chunk.actions
        return chunk

    gaps = {}
    for rtc_on in (False, True):
        sent.clear()
        chunks.clear()
        loop, _, sink = run_loop(
            spec(max_steps=160, chunk_threshold=20, real_time_chunking=rtc_on), infer, clock="lockstep", latency_ticks=4
        )
        assert loop.join(120) and loop.status == "completed"
        placed = [(f["obs_step"], f["arrival"]) for k, _, f in sink.events if k == "chunk"]
        assert len(placed) >= 3
        # at each switch tick: the new chunk's action vs the action the old chunk had planned for that tick
        gaps[rtc_on] = float(np.mean([
            np.abs(chunks[new][a - new, :63] - chunks[old][a - old, :63]).mean()
            for (old, _), (new, a) in zip(placed, placed[1:], strict=False)
        ]))  # fmt: skip
        if rtc_on:
            with_tail = [s for s in sent if "previous_tail" in s]
            assert len(with_tail) == len(sent) - 1 and all(s["expected_delay_steps"] == 4 for s in with_tail)
            first = placed[0][0]
            for s in with_tail[:1]:  # the old chunk from the new observation's tick on
                np.testing.assert_array_equal(s["previous_tail"], chunks[first][s["step"] - first :])
        else:
            assert all("previous_tail" not in s for s in sent)
    assert gaps[True] < 0.2 * gaps[False], gaps


def test_cache_warming_between_ticks_changes_nothing_the_loop_does() -> None:
    def run(warm: bool):  # type: ignore[no-untyped-def]
        loop, backend, sink = run_loop(
            spec(max_steps=80, chunk_threshold=10), ScriptedPolicy(), clock="lockstep", latency_ticks=3, start=False
        )
        tick = loop._tick

        def warmed_tick() -> None:
            for _ in range(3 if warm else 0):
                loop._warm_caches()  # what the pacer's spin runs before each paced tick
            tick()

        loop._tick = warmed_tick  # type: ignore[method-assign]
        loop.start()
        assert loop.join(30) and loop.status == "completed"
        return [f.command.copy() for f in sink.frames], list(backend.received), kinds(sink)

    plain, warmed = run(False), run(True)
    assert all(np.array_equal(a, b) for a, b in zip(plain[0], warmed[0], strict=True))
    assert all(np.array_equal(a, b) for a, b in zip(plain[1], warmed[1], strict=True))
    assert plain[2] == warmed[2]


def test_sim_cameras_render_off_the_loop_thread_from_the_capture_ticks_state() -> None:
    backend = make_backend("mujoco", clock="realtime")
    backend.connect()
    try:
        backend.reset(3)
        now = backend.render(["head_left"], 64, 64)["head_left"]
        snap = backend.render_async(["head_left"], 64, 64)  # the state of this instant...
        for _ in range(25):  # ...while the arms move on
            backend.send_command(backend.read_state().qpos + 0.04)
        later = backend.render(["head_left"], 64, 64)["head_left"]
        assert np.array_equal(snap.result()["head_left"], now) and not np.array_equal(now, later)

        policy = ScriptedPolicy()
        seen: list[Observation] = []

        def infer(obs: Observation) -> ActionChunk:
            seen.append(obs)
            return policy(obs)

        sink = MemorySink(keep=10_000)
        cfg = GatewayConfig(backend="mujoco", image_hz=10.0, log_image_size=64)
        loop = ControlLoop("cams", spec(max_steps=60, chunk_threshold=45), cfg, LoopDeps(backend, sink, infer))
        loop.start()
        assert loop.join(60) and loop.status == "completed"
        assert [s for s, _ in sink.images] == list(range(0, 60, 5))  # every log frame, in step order
        assert seen and all(sorted(o.images) == sorted(emb.VLA_CAMERAS) for o in seen)
        assert all(o.images["head_left"].shape == emb.IMAGE_SHAPE for o in seen)
        chunks = [f for k, _, f in sink.events if k == "chunk"]
        assert [c["obs_step"] for c in chunks] == [o.step for o in seen][: len(chunks)]
    finally:
        backend.disconnect()


def test_while_an_operator_watches_the_sim_sends_stereo_frames_at_feedback_hz_and_its_state() -> None:
    backend = make_backend("mujoco", clock="realtime")
    backend.connect()
    hub = FeedbackHub()
    hub.streams = 1  # an operator stream is open
    seen: list[Feedback] = []

    def operator() -> None:
        version = 0
        while loop.active or not seen:
            version, fb = hub.wait_newer(version, 0.5)
            if fb is not None and (not seen or fb.step != seen[-1].step):
                seen.append(fb)
                if fb.step >= 99:
                    hub.streams = 0  # the operator leaves: no more frames, no privileged state

    try:
        cfg = GatewayConfig(backend="mujoco", image_hz=0)
        loop = ControlLoop(
            "op", spec("idle", mode="teleop", max_steps=150), cfg, LoopDeps(backend, MemorySink(), feedback=hub)
        )
        reader = threading.Thread(target=operator, daemon=True)
        reader.start()
        loop.start()
        assert loop.join(60) and loop.status == "completed"
        reader.join(5)
    finally:
        backend.disconnect()
    left_at = next(fb.step for fb in seen if fb.step >= 99)
    watched = [fb for fb in seen if fb.step <= left_at]
    frames = {id(fb.images): fb for fb in watched if fb.images}
    assert all(f.images["head_left"].shape == (224, 224, 3) and sorted(f.images) == ["head_left", "head_right"]
               for f in frames.values())  # fmt: skip
    rate = len(frames) / (watched[-1].timestamp - watched[0].timestamp)
    assert rate >= 15.0, rate  # new stereo frames per robot second
    assert all(fb.sim_state for fb in watched)
    alone = [fb for fb in seen if fb.step > left_at + 2]
    assert alone and all(not fb.images and fb.sim_state == b"" for fb in alone)

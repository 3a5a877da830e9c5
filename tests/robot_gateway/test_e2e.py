"""End to end with real processes on loopback and real Redis (issue 7, "what must be shown").

VLA server (a tiny checkpoint whose trigger head is biased so c = 1), copilot server, the
reference driver (the MuJoCo robot behind the driver protocol, in its own process, recording
every target it receives) and the gateway process, driven through REST; the episode is read back
from Redis.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from services.common import embodiment as emb
from services.common.clients.robot import RobotGatewayClient
from services.common.episode_log.reader import EpisodeReader
from services.common.errors import ConflictError, ValidationError
from services.common.net import free_port
from services.common.teleop import Pedals, TeleopCommand

from . import procs
from .conftest import wait_until

pytestmark = pytest.mark.timeout(240)


def make_trigger_checkpoint(out: Path) -> Path:
    """``tiny`` with a zero velocity head and trigger bias -20: every chunk has c = noise + 20 (> 0.5)."""
    import torch

    from services.vla_server.model import build_model, save_checkpoint

    torch.set_num_threads(1)
    model = build_model("tiny")
    with torch.no_grad():
        model.action_out_proj.weight.zero_()
        model.action_out_proj.bias.zero_()
        model.action_out_proj.bias[emb.TRIGGER] = -20.0  # x0 = eps - mean(v): trigger = eps + 20
    return save_checkpoint(model, out, extra={"purpose": "robot gateway trigger-path test"})


def make_copilot_checkpoints(root: Path) -> Path:
    """``hold`` and ``rotate`` students whose output is a constant Δθ = +0.5 (fingers close 0.025 rad a step).

    Written through the copilot's own checkpoint format (the shipped skills may still be training).
    """
    import json

    import torch
    from safetensors.torch import save_file

    from services.copilot_server.checkpoint import ObsSpec, SkillConfig
    from services.copilot_server.policy import StudentPolicy

    torch.manual_seed(0)
    for skill in ("hold", "rotate"):
        spec = ObsSpec()
        policy = StudentPolicy(spec.obs_dim, 8, emb.HAND_DOF, (32, 32), (32, 16))
        with torch.no_grad():
            policy.head[-1].weight.zero_()
            policy.head[-1].bias.fill_(0.5)
        cfg = SkillConfig(
            skill=skill, axes=("z+", "z-"), control_hz=20.0, action_scale=0.05, obs=spec,
            joint_lower=(-0.4,) * emb.HAND_DOF, joint_upper=(1.5,) * emb.HAND_DOF,
            head_hidden=(32, 32), adapt_hidden=(32, 16), checkpoint_id=f"{skill}-gateway-test",
        )  # fmt: skip
        d = root / skill
        d.mkdir(parents=True, exist_ok=True)
        save_file({k: v.contiguous() for k, v in policy.state_dict().items()}, str(d / "student.safetensors"))
        (d / "config.json").write_text(json.dumps(cfg.to_json()))
    return root


class System:
    def __init__(self, tmp: Path, redis_url: str) -> None:
        self.tmp, self.redis_url = tmp, redis_url
        self.vla_port, self.cop_port, self.port, self.grpc_port = (free_port() for _ in range(4))
        self.ckpt = make_trigger_checkpoint(tmp / "ckpt")
        self.record = tmp / "received.f32"
        self.driver_addr = f"unix:{tmp}/robot.sock"
        self.vla = procs.vla_server(self.vla_port, self.ckpt, tmp)
        self.copilot = procs.copilot_server(self.cop_port, tmp, make_copilot_checkpoints(tmp / "copilot"))
        self.driver = procs.reference_driver(self.driver_addr, self.record, tmp, robot="mujoco")
        self.gw = procs.gateway(self.port, self.grpc_port, self.driver_addr, f"127.0.0.1:{self.vla_port}",
                                f"127.0.0.1:{self.cop_port}", redis_url, tmp)  # fmt: skip
        self.client = RobotGatewayClient(f"http://127.0.0.1:{self.port}", f"127.0.0.1:{self.grpc_port}", timeout=10)

    def start(self) -> None:
        for p in (self.vla, self.copilot, self.driver):
            p.start()
        procs.wait_grpc_serving(f"127.0.0.1:{self.vla_port}", self.vla)
        self.gw.start()
        procs.wait_http_ready(f"http://127.0.0.1:{self.port}/readyz", self.gw)
        self.copilot_ok, self.skill = True, "hold"
        try:
            procs.wait_grpc_serving(f"127.0.0.1:{self.cop_port}", self.copilot, timeout=60)
        except (RuntimeError, TimeoutError):
            self.copilot_ok = False
            return
        from services.common.clients.copilot import CopilotClient

        with CopilotClient(f"127.0.0.1:{self.cop_port}") as c:
            names = [k.name for k in c.list_skills()]
        self.skill = "hold" if "hold" in names else names[0]  # the shipped skills; hold is the task's default

    def stop(self) -> None:
        self.client.close()
        for p in (self.gw, self.driver, self.copilot, self.vla):
            p.stop()

    def received(self) -> np.ndarray:
        if not self.record.exists():
            return np.zeros((0, emb.STATE_DIM), dtype=np.float32)
        return np.fromfile(self.record, dtype="<f4").reshape(-1, emb.STATE_DIM)

    def episode(self, **body) -> str:
        return self.client.create_episode({"max_steps": 100_000, "instruction": "pick up the cube", **body})["id"]

    def step(self, eid: str) -> int:
        return self.client.get_episode(eid)["step"]

    def stop_episode(self, eid: str) -> dict:
        return self.client.stop_episode(eid)


@pytest.fixture(scope="module")
def system(tmp_path_factory, redis_url):
    s = System(tmp_path_factory.mktemp("e2e"), redis_url)
    try:
        s.start()
        yield s
    finally:
        s.stop()


def read(system: System, eid: str):
    with EpisodeReader(system.redis_url) as r:
        return list(r.frames(eid)), r.events(eid)


def faults(events, what: str):
    return [e for e in events if e.kind == "fault" and e.payload.get("what") == what]


def test_frames_are_exactly_the_ticks_that_ran_and_what_the_robot_received(system: System) -> None:
    before = len(system.received())
    eid = system.episode(task="idle", instruction="stay still")
    wait_until(lambda: system.step(eid) >= 60, timeout=30)
    snap = system.stop_episode(eid)
    frames, events = read(system, eid)
    assert [f.step for f in frames] == list(range(snap["step"]))
    got = system.received()[before:]
    assert len(got) == len(frames)
    assert np.array_equal(np.stack([f.action[: emb.STATE_DIM] for f in frames]), got)
    assert events[0].kind == "start" and events[-1].kind == "stop"
    assert any(e.kind == "chunk_received" for e in events)
    assert {f.hand_source for f in frames[-10:]} == {("vla", "vla")}


def test_kill9_vla_holds_within_one_tick_and_resumes_after_restart(system: System) -> None:
    eid = system.episode(task="idle", policy={"chunk_threshold": 49})
    wait_until(lambda: system.step(eid) >= 30, timeout=30)
    t_kill = time.time()
    system.vla.kill9()
    time.sleep(1.0)
    system.vla.start()
    procs.wait_grpc_serving(f"127.0.0.1:{system.vla_port}", system.vla)
    wait_until(lambda: system.client.get_episode(eid)["metrics"]["events"].get("vla_restored"), 40)
    time.sleep(0.5)
    system.stop_episode(eid)
    frames, events = read(system, eid)
    lost, back = faults(events, "vla_lost")[0], faults(events, "vla_restored")[0]
    held = [f for f in frames if lost.step <= f.step < back.step]
    assert held and all(f.hand_source == ("hold", "hold") for f in held)
    assert all(np.array_equal(f.action[:63], held[0].action[:63]) for f in held)  # the last command, not a stale chunk
    first_hold = next(f for f in frames if f.wall_time > t_kill and f.hand_source == ("hold", "hold"))
    assert first_hold.wall_time - t_kill < 0.25  # the in-flight request fails at once: hold on the next tick
    assert frames[-1].hand_source == ("vla", "vla")


def test_trigger_engages_copilot_for_the_configured_hand(system: System) -> None:
    if not system.copilot_ok:
        pytest.skip(f"copilot server did not start:\n{system.copilot.tail(800)}")
    before = len(system.received())
    eid = system.episode(task="tabletop_pick", policy={"skill": system.skill})
    wait_until(lambda: system.client.get_episode(eid)["metrics"]["copilot_ticks"] > 40, timeout=40)
    system.stop_episode(eid)
    frames, events = read(system, eid)
    engage = next(e for e in events if e.kind == "copilot_engage")
    assert engage.payload["side"] == "right" and engage.payload["by"] == "trigger"
    assert engage.payload["skill"] == system.skill
    after = [f for f in frames if f.step > engage.step + 5]
    assert after and all(f.hand_source[1] == "copilot" and f.trigger == 1.0 for f in after)
    got = system.received()[before:]
    rh = np.stack([got[f.step][emb.RIGHT_HAND] for f in after])
    assert np.array_equal(rh, np.stack([f.action[emb.RIGHT_HAND] for f in after]))  # copilot targets reached the robot
    assert (rh[-1] >= rh[0] - 1e-6).all() and (rh[-1] > rh[0] + 0.1).any()  # Δθ = +0.5: the copilot closes the hand


def test_a_pedal_hands_the_hand_to_the_copilot_and_the_log_labels_it_c_1(system: System) -> None:
    if not system.copilot_ok:
        pytest.skip("copilot server did not start")
    eid = system.episode(task="tabletop_pick", mode="teleop")
    stop = threading.Event()
    with system.client.teleop(timeout=120) as stream:

        def operator() -> None:  # the right pedal pressed from the 10th command on
            for seq in range(1, 10**9):
                stream.send(TeleopCommand(seq=seq, pedals=Pedals(right=seq >= 10, skill=system.skill)))
                if stop.wait(0.01):
                    return

        sender = threading.Thread(target=operator, daemon=True)
        sender.start()
        wait_until(lambda: system.client.get_episode(eid)["metrics"]["copilot_ticks"] > 40, timeout=40)
        stop.set()
        sender.join(5)
    system.stop_episode(eid)
    frames, events = read(system, eid)
    assert next(e for e in events if e.kind == "copilot_engage").payload["by"] == "pedal"
    engaged = [f for f in frames if "copilot" in f.hand_source]
    assert len(engaged) > 20 and all(f.trigger == 1.0 and f.action[emb.TRIGGER] == 1.0 for f in engaged)
    assert all(f.trigger == 0.0 for f in frames if "copilot" not in f.hand_source)  # no VLA in teleop


def test_kill9_copilot_while_engaged_holds_the_hand_and_resumes(system: System) -> None:
    if not system.copilot_ok:
        pytest.skip("copilot server did not start")
    eid = system.episode(task="tabletop_pick", policy={"skill": system.skill})
    wait_until(lambda: system.client.get_episode(eid)["metrics"]["copilot_ticks"] > 20, timeout=40)
    system.copilot.kill9()
    time.sleep(0.5)
    system.copilot.start()
    procs.wait_grpc_serving(f"127.0.0.1:{system.cop_port}", system.copilot)
    wait_until(lambda: system.client.get_episode(eid)["metrics"]["events"].get("copilot_up", 0) >= 2, 40)
    time.sleep(0.3)
    system.stop_episode(eid)
    frames, events = read(system, eid)
    lost = faults(events, "copilot_lost")[0]
    back = faults(events, "copilot_up")[-1]
    held = [f for f in frames if lost.step < f.step < back.step]
    assert held and all(f.hand_source[1] == "hold" for f in held)
    assert frames[-1].hand_source[1] == "copilot"


def test_estop_holds_and_refuses_until_reset_and_rest_errors(system: System) -> None:
    eid = system.episode(task="idle")
    wait_until(lambda: system.step(eid) >= 20, timeout=30)
    with pytest.raises(ConflictError):
        system.client.create_episode({"task": "idle", "instruction": "x"})
    with pytest.raises(ValidationError):
        system.client.create_episode({"task": "nope", "instruction": "x"})
    system.client.estop("test")
    s0 = system.step(eid)
    wait_until(lambda: system.step(eid) >= s0 + 25, timeout=30)
    system.client.reset_estop()
    s1 = system.step(eid)
    wait_until(lambda: system.step(eid) >= s1 + 25, timeout=30)
    system.stop_episode(eid)
    frames, events = read(system, eid)
    stop_at = next(e.step for e in events if e.kind == "estop")
    reset_at = next(e.step for e in events if e.kind == "estop_reset")
    held = [f for f in frames if stop_at < f.step < reset_at]
    moved = [(f.step, f.hand_source) for f in held if f.hand_source != ("hold", "hold")]
    assert held and not moved, f"e-stop at {stop_at}, reset at {reset_at}: {moved[:5]}"
    assert all(np.array_equal(f.action[:63], held[0].action[:63]) for f in held)
    assert frames[-1].hand_source == ("vla", "vla")

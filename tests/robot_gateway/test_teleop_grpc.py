"""The Teleop gRPC adapter over a real core: operator targets move the robot, pedals hand a hand to the copilot."""

from __future__ import annotations

import threading
import time

import grpc
import numpy as np
import pytest

from dexmode.health import grpc_serving
from services.common import embodiment as emb
from services.common.clients.robot import RobotGatewayClient
from services.common.errors import ConflictError, DexmodeError, ValidationError
from services.common.proto_gen.dexmode.v1 import robot_pb2_grpc
from services.common.teleop import Pedals, TeleopCommand, TeleopTargets
from services.robot_gateway.backends import make_backend
from services.robot_gateway.backends.mujoco import restore_state
from services.robot_gateway.config import EpisodeSpec, GatewayConfig
from services.robot_gateway.core import GatewayCore
from services.robot_gateway.grpc_teleop import SERVICE_NAME, start_grpc

from . import procs
from .conftest import ScriptedCopilot, wait_until

pytestmark = pytest.mark.timeout(120)


@pytest.fixture
def core():
    core = GatewayCore(GatewayConfig(backend="null"), make_backend("null", clock="realtime"),
                       open_copilot=ScriptedCopilot().open)  # fmt: skip
    core.start()
    yield core
    core.shutdown()


@pytest.fixture
def served(core: GatewayCore):
    server = start_grpc(core, 0, "127.0.0.1")
    with RobotGatewayClient(grpc_target=f"127.0.0.1:{server.port}") as client:
        yield core, client, server
    server.stop(0)


@pytest.fixture
def serve():
    """``serve(robot, **cfg)``: a started core over a fresh backend with its Teleop server, and a client."""
    opened: list[tuple[GatewayCore, object]] = []

    def start(robot, **cfg) -> tuple[GatewayCore, RobotGatewayClient]:
        core = GatewayCore(GatewayConfig(backend=robot.name, **cfg), robot)
        core.start()
        server = start_grpc(core, 0, "127.0.0.1")
        opened.append((core, server))
        return core, RobotGatewayClient(grpc_target=f"127.0.0.1:{server.port}")

    yield start
    for core, server in opened:
        server.stop(0)  # type: ignore[attr-defined]
        core.shutdown()


def test_teleop_stream_drives_the_robot_and_pedal_engages_copilot(served) -> None:
    core, client, server = served
    assert grpc_serving(f"127.0.0.1:{server.port}") and grpc_serving(f"127.0.0.1:{server.port}", service=SERVICE_NAME)
    eid = core.create_episode(EpisodeSpec("tabletop_pick", mode="teleop", max_steps=100_000))["id"]
    arm = (core.backend.limits().center()[emb.ARM] + 0.2).astype(np.float32)
    press, stop = threading.Event(), threading.Event()
    stream = client.teleop()

    def commands() -> None:
        for seq in range(1, 1000):
            if stop.is_set():
                return
            pedals = Pedals(right=press.is_set(), skill="hold")
            stream.send(TeleopCommand(seq=seq, targets=TeleopTargets(arm=arm), pedals=pedals))
            stop.wait(0.01)

    sender = threading.Thread(target=commands, daemon=True)
    sender.start()
    wait_until(lambda: stream.received > 30, timeout=10)
    seen = [stream.recv(timeout=1) for _ in range(30)]
    last = stream.latest()
    assert last is not None
    stereo = [fb for fb in seen if fb.images]  # sent when new: the stereo head frames at feedback_hz (25)
    assert stereo and all(sorted(fb.images) == ["head_left", "head_right"] for fb in stereo)
    assert stereo[0].images["head_left"].shape == (224, 224, 3)  # JPEG on the wire
    assert len(stereo) / (seen[-1].timestamp - seen[0].timestamp) >= 15.0  # frames per robot second
    assert {fb.episode_id for fb in seen} == {eid} and {fb.sim_state for fb in seen} == {b""}  # null: no sim
    assert np.allclose(last.state[emb.ARM], arm, atol=1e-5)  # delta-limited ramp reached the operator's target
    assert last.hand_sources == ("hold", "hold")  # no hand targets sent: hands hold
    assert last.acked_seq > 0 and len(last.contacts()) == 10
    press.set()
    wait_until(lambda: core.get_episode(eid)["metrics"]["hand_sources"]["right"].get("copilot", 0) > 5, timeout=5)
    kinds = [e["kind"] for e in core.get_episode(eid, events=200)["events"]]
    assert "pedal" in kinds and "copilot_engage" in kinds
    stop.set()
    sender.join(5)
    stream.close()
    assert stream.wait(5) is None  # a half-close ends the stream cleanly
    core.stop_episode(eid)


def test_bad_teleop_command_is_invalid_argument(served) -> None:
    _, client, _ = served
    with client.teleop(timeout=5) as stream:
        stream.send(TeleopCommand(seq=1, targets=TeleopTargets(arm=np.full(2 * emb.ARM_DOF, np.inf))))
        err = stream.wait(5)
    assert isinstance(err, ValidationError) and "arm" in str(err)


def test_a_token_guards_teleop_but_not_health(core: GatewayCore) -> None:
    server = start_grpc(core, 0, "127.0.0.1", token="s3cret")
    target = f"127.0.0.1:{server.port}"
    try:
        assert grpc_serving(target)  # probes need no secret
        with RobotGatewayClient(grpc_target=target) as anonymous, anonymous.teleop(timeout=5) as stream:
            err = stream.wait(5)
        assert isinstance(err, DexmodeError) and "UNAUTHENTICATED" in str(err)
        with RobotGatewayClient(grpc_target=target, token="s3cret") as client, client.teleop(timeout=5) as stream:
            stream.send(TeleopCommand(seq=1))
            wait_until(lambda: core.teleop.seq == 1, timeout=5)
    finally:
        server.stop(0)
    assert not grpc_serving(target, timeout=0.5)


def test_a_second_operator_stream_is_refused_and_the_first_goes_on(served) -> None:
    core, client, server = served
    eid = core.create_episode(EpisodeSpec("idle", mode="teleop", max_steps=100_000))["id"]
    first = client.teleop()
    first.send(TeleopCommand(seq=1))
    wait_until(lambda: core.teleop.seq == 1, timeout=5)
    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as channel, pytest.raises(grpc.RpcError) as err:
        list(robot_pb2_grpc.RobotGatewayServiceStub(channel).Teleop(iter(()), timeout=5))
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert err.value.details() == "robot robot0 already has an operator stream"
    with client.teleop(timeout=5) as second:
        refused = second.wait(5)
    assert isinstance(refused, ConflictError) and "robot robot0 already has an operator stream" in str(refused)
    first.send(TeleopCommand(seq=2))  # the first stream is unaffected
    wait_until(lambda: first.recv(timeout=1).acked_seq == 2, timeout=5)
    first.close()
    assert first.wait(5) is None
    with client.teleop(timeout=10) as third:  # the robot is free again
        third.send(TeleopCommand(seq=3))
        wait_until(lambda: third.recv(timeout=1).acked_seq == 3, timeout=5)
    core.stop_episode(eid)


def test_a_killed_operator_holds_at_once_and_a_new_stream_starts_from_its_own_targets(serve, tmp_path) -> None:
    core, client = serve(make_backend("null", clock="realtime"), teleop_timeout_s=5.0)
    eid = core.create_episode(EpisodeSpec("idle", mode="teleop", max_steps=100_000))["id"]
    arm = emb.ARM.start
    operator = procs.teleop_operator(client.grpc_target or "", 2.0, 0.5, tmp_path).start()  # arm 2 rad: a 0.8 s ramp
    try:
        wait_until(lambda: core.robot_state()["qpos"][arm] > 0.8, timeout=30)
        t_kill = time.monotonic()
        operator.kill9()
        wait_until(lambda: core.teleop.link_down, timeout=5)
        assert time.monotonic() - t_kill < 2.0  # the stream's end, not the 5 s silence timeout
        down_at = core.get_episode(eid)["step"]
    finally:
        operator.stop()
    with client.teleop(timeout=30) as stream:
        before = [fb for fb in (stream.recv(timeout=5) for _ in range(5)) if fb.step > down_at][-3:]
        held = before[0].state[emb.ARM]
        assert all(fb.hand_sources == ("hold", "hold") and np.array_equal(fb.state[emb.ARM], held) for fb in before)
        assert 0.8 < held[0] < 1.9  # held where the ramp was when the operator died
        stream.send(TeleopCommand(seq=1, targets=TeleopTargets(hand=np.full(2 * emb.HAND_DOF, 0.2, np.float32))))

        def hands_there():  # type: ignore[no-untyped-def]
            fb = stream.recv(timeout=1)
            return fb if np.allclose(fb.state[emb.HAND], 0.2, atol=1e-5) else None

        fb = wait_until(hands_there)
        assert fb.hand_sources == ("teleop", "teleop")  # the new stream's hand targets arrive...
        assert np.array_equal(fb.state[emb.ARM], held)  # ...and the dead stream's arm target does not come back
    core.stop_episode(eid)


def test_lockstep_teleop_runs_one_tick_per_operator_command(serve) -> None:
    backend = make_backend("null", clock="lockstep")
    core, client = serve(backend)
    backend.record = True
    with client.teleop(timeout=60) as stream:
        wait_until(lambda: core.feedback.watched, timeout=5)
        eid = core.create_episode(EpisodeSpec("idle", mode="teleop", max_steps=40))["id"]
        seen = []
        for _ in range(30):  # a virtual operator: each feedback answered by one command, for the next tick
            fb = stream.recv(timeout=5)
            seen.append(fb)
            arm = seen[0].state[emb.ARM] + 0.01 * (fb.step + 2)
            stream.send(TeleopCommand(seq=fb.step + 2, targets=TeleopTargets(arm=arm)))
    t_closed = time.monotonic()
    wait_until(lambda: core.get_episode(eid)["status"] == "completed", timeout=10)
    assert time.monotonic() - t_closed < 1.5  # the stream is gone: the last ticks hold without waiting 2 s each
    assert [fb.step for fb in seen] == list(range(-1, 29))  # every tick's feedback, the initial state first
    assert all(fb.acked_seq == fb.step + 1 for fb in seen[1:])  # tick k ran on the command answering tick k - 1
    sent = np.stack(backend.received)[:, emb.ARM]
    expected = seen[0].state[emb.ARM] + 0.01 * np.arange(1, 31, dtype=np.float32)[:, None]
    assert len(sent) == 40 and np.allclose(sent[:30], expected, atol=1e-6)  # no tick lost, none repeated
    assert (sent[30:] == sent[29]).all()  # then hold


def test_a_virtual_operator_mirrors_the_sim_from_its_feedback(serve) -> None:
    from sim.simulator import Simulator

    core, client = serve(make_backend("mujoco", clock="lockstep"))
    mirror = Simulator("tabletop")  # the virtual operator's own copy of the scene
    with client.teleop(timeout=60) as stream:
        wait_until(lambda: core.feedback.watched, timeout=5)
        eid = core.create_episode(EpisodeSpec("idle", mode="teleop", max_steps=12, seed=2))["id"]
        seen = []
        for _ in range(12):  # each command computed from the mirrored state of the tick before
            fb = stream.recv(timeout=30)
            seen.append(fb)
            restore_state(mirror.model, mirror.data, fb.sim_state)
            arm = mirror.state().qpos[emb.ARM].astype(np.float32) + 0.02
            stream.send(TeleopCommand(seq=fb.step + 2, targets=TeleopTargets(arm=arm)))
        wait_until(lambda: core.get_episode(eid)["status"] == "completed", timeout=30)
    assert [fb.step for fb in seen] == list(range(-1, 11)) and {fb.episode_id for fb in seen} == {eid}
    for fb, after in zip(seen, seen[1:], strict=False):  # the state after tick k is what tick k + 1 reads
        restore_state(mirror.model, mirror.data, fb.sim_state)
        assert np.allclose(mirror.state().qpos, after.state, atol=1e-6)
    assert np.mean(seen[-1].state[emb.ARM] - seen[0].state[emb.ARM]) > 0.02  # the operator's commands moved it
    stereo = [fb.step for fb in seen if fb.images]  # lockstep waits for them: every other tick, and the initial one
    assert stereo == [-1, 0, 2, 4, 6, 8, 10]
    assert all(sorted(fb.images) == ["head_left", "head_right"] for fb in seen if fb.images)

"""The Teleop gRPC adapter over a real core: operator targets move the robot, pedals hand a hand to the copilot."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from dexmode.health import grpc_serving
from services.common import embodiment as emb
from services.common.clients.robot import RobotGatewayClient
from services.common.errors import DexmodeError, ValidationError
from services.common.teleop import Pedals, TeleopCommand, TeleopTargets
from services.robot_gateway.backends import make_backend
from services.robot_gateway.config import EpisodeSpec, GatewayConfig
from services.robot_gateway.core import GatewayCore
from services.robot_gateway.grpc_teleop import SERVICE_NAME, start_grpc

from .conftest import ScriptedCopilot, wait_until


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
    frames = [fb.images["head_left"] for fb in seen if "head_left" in fb.images]
    assert frames and frames[0].shape == (224, 224, 3)  # low-rate camera frames, JPEG on the wire
    assert len(frames) < len(seen) / 3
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

"""The Teleop gRPC adapter over a real core: operator targets move the robot, pedals hand a hand to the copilot."""

from __future__ import annotations

import queue
import threading

import grpc
import numpy as np
import pytest

from services.common import embodiment as emb
from services.common.codec import decode_tensor, encode_tensor
from services.common.proto_gen.dexmode.v1 import robot_pb2, robot_pb2_grpc
from services.robot_gateway.backends import make_backend
from services.robot_gateway.config import EpisodeSpec, GatewayConfig
from services.robot_gateway.core import GatewayCore
from services.robot_gateway.grpc_teleop import start_grpc

from .conftest import ScriptedCopilot, wait_until


@pytest.fixture
def served():
    backend = make_backend("null", clock="realtime")
    core = GatewayCore(GatewayConfig(backend="null"), backend, open_copilot=ScriptedCopilot().open)
    core.start()
    server, port = start_grpc(core, 0, "127.0.0.1")
    channel = grpc.insecure_channel(f"127.0.0.1:{port}")
    yield core, robot_pb2_grpc.RobotGatewayServiceStub(channel)
    channel.close()
    server.stop(0)
    core.shutdown()


def test_teleop_stream_drives_the_robot_and_pedal_engages_copilot(served) -> None:
    core, stub = served
    eid = core.create_episode(EpisodeSpec("tabletop_pick", mode="teleop", max_steps=100_000))["id"]
    lim = core.backend.limits()
    arm = (lim.center()[emb.ARM] + 0.2).astype(np.float32)
    out: queue.Queue = queue.Queue()
    press = threading.Event()

    def commands():
        for seq in range(1, 400):
            pedals = robot_pb2.PedalState(right_copilot=press.is_set(), skill="hold")
            yield robot_pb2.TeleopCommand(seq=seq, arm=encode_tensor(arm), pedals=pedals)
            threading.Event().wait(0.01)

    stream = stub.Teleop(commands())

    def read() -> None:
        try:
            for fb in stream:
                out.put(fb)
        except grpc.RpcError:
            pass  # cancelled at the end of the test

    threading.Thread(target=read, daemon=True).start()
    wait_until(lambda: out.qsize() > 30, timeout=10)
    seen = []
    while not out.empty():
        seen.append(out.get_nowait())
    last = seen[-1]
    jpegs = [fb.images["head_left"] for fb in seen if "head_left" in fb.images]
    assert jpegs and jpegs[0].encoding == jpegs[0].JPEG and jpegs[0].height == 224  # low-rate camera frames
    assert len(jpegs) < len(seen) / 3
    state = decode_tensor(last.state, shape=(emb.STATE_DIM,))
    assert np.allclose(state[emb.ARM], arm, atol=1e-5)  # delta-limited ramp reached the operator's target
    assert list(last.hand_sources) == ["hold", "hold"]  # no hand targets sent: hands hold
    assert last.acked_seq > 0 and len(last.contacts) == 10
    press.set()
    wait_until(lambda: core.get_episode(eid)["metrics"]["hand_sources"]["right"].get("copilot", 0) > 5, timeout=5)
    kinds = [e["kind"] for e in core.get_episode(eid, events=200)["events"]]
    assert "pedal" in kinds and "copilot_engage" in kinds
    stream.cancel()
    core.stop_episode(eid)


def test_bad_teleop_command_is_invalid_argument(served) -> None:
    _, stub = served
    bad = robot_pb2.TeleopCommand(seq=1, arm=encode_tensor(np.zeros(13, np.float32)))
    with pytest.raises(grpc.RpcError) as err:
        for _ in stub.Teleop(iter([bad]), timeout=5):
            pass
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "arm" in err.value.details()

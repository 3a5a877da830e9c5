"""The teleop gateway end to end: real robot gateway and teleop gateway processes, devices over WebSocket and gRPC.

Devices speak the protocol of PROTOCOL.md; the robot gateway runs the null backend (a perfect position-controlled
robot) in real time, logging to a Redis this session started.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from typing import Any

import grpc
import httpx
import numpy as np
import pytest
from websockets.sync.client import ClientConnection, connect

from services.common import embodiment as emb
from services.common.clients.robot import RobotGatewayClient
from services.common.net import free_port
from services.common.proto_gen.dexmode.v1 import teleop_pb2, teleop_pb2_grpc
from services.teleop_gateway.readings import decode_frame, encode_frame
from tests.robot_gateway import procs

pytestmark = pytest.mark.timeout(180)


class Stack:
    """A robot gateway and a teleop gateway, as processes on free ports."""

    def __init__(self, tmp: Any, redis_url: str) -> None:
        self.rest, self.grpc = free_port(), free_port()
        self.http, self.dev_grpc = free_port(), free_port()
        self.robot = procs.null_gateway(self.rest, self.grpc, redis_url, tmp)
        self.robot.start()
        procs.wait_http_ready(f"http://127.0.0.1:{self.rest}/readyz", self.robot)
        self.teleop = self.start_teleop(tmp)
        self.gw = RobotGatewayClient(f"http://127.0.0.1:{self.rest}", None)

    def start_teleop(self, tmp: Any) -> procs.Proc:
        cmd = [*procs.DEXMODE, "serve", "teleop", "--port", str(self.http), "--grpc-port", str(self.dev_grpc),
               "--host", "127.0.0.1", "--robot-url", f"http://127.0.0.1:{self.rest}",
               "--robot-grpc", f"127.0.0.1:{self.grpc}"]  # fmt: skip
        proc = procs.Proc("teleop", cmd, tmp, {"DEXMODE_TELEOP_RECONNECT_S": "0.2"}).start()
        procs.wait_http_ready(f"http://127.0.0.1:{self.http}/readyz", proc)
        return proc

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.http}/v1/devices"

    def status(self) -> dict[str, Any]:
        return httpx.get(f"http://127.0.0.1:{self.http}/v1/status", timeout=5).json()

    def stop(self) -> None:
        self.gw.close()
        self.teleop.stop()
        self.robot.stop()


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory, redis_url: str) -> Iterator[Stack]:
    s = Stack(tmp_path_factory.mktemp("teleop-stack"), redis_url)
    yield s
    s.stop()


@pytest.fixture
def episode(stack: Stack) -> Iterator[str]:
    eid = stack.gw.create_episode({"task": "idle", "mode": "teleop", "max_steps": 100_000})["id"]
    yield eid
    stack.gw.stop_episode(eid)


class Device:
    """One WebSocket device of the protocol."""

    def __init__(self, url: str, station: str = "s1", device: str = "exo", feedback: bool = True) -> None:
        self._connection = connect(url, open_timeout=10, max_size=None)
        self.ws: ClientConnection = self._connection.__enter__()
        self.send({"type": "hello", "station": station, "device": device, "feedback": feedback})
        self.first = self.recv()
        self.seq = 0

    def send(self, msg: dict[str, Any]) -> None:
        self.ws.send(encode_frame(msg))

    def recv(self, timeout: float = 10.0) -> dict[str, Any]:
        return dict(decode_frame(self.ws.recv(timeout=timeout)))

    def reading(self, **fields: Any) -> int:
        self.seq += 1
        self.send({"type": "reading", "seq": self.seq, "t": time.monotonic(), **fields})
        return self.seq

    def until(self, pred: Any, timeout: float = 10.0) -> dict[str, Any]:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            msg = self.recv(timeout=max(0.01, t_end - time.monotonic()))
            if pred(msg):
                return msg
        raise AssertionError("no such message")

    def close(self) -> None:
        self._connection.__exit__(None, None, None)


ARM = {"left": [0.1, 0.2, 0.0, -0.5, 0.0, 0.1, 0.0], "right": [-0.1, -0.2, 0.0, -0.5, 0.0, 0.1, 0.0]}
GLOVE = {"left": [0.3] * emb.HAND_DOF, "right": [0.6] * emb.HAND_DOF}


def test_a_device_drives_the_robot_and_gets_its_feedback(stack: Stack, episode: str) -> None:
    dev = Device(stack.ws_url)
    try:
        assert dev.first["type"] == "welcome" and dev.first["calibration"] == "identity"
        seq = 0
        for _ in range(60):  # the null robot moves at most max_delta per tick toward the target
            seq = dev.reading(arm=ARM, glove=GLOVE)
            time.sleep(0.02)
        fb = dev.until(lambda m: m["type"] == "feedback" and m["acked_seq"] >= seq)
        assert fb["link"] == "up" and fb["episode"] == episode
        assert len(fb["torque"]) == 14 and len(fb["wrench"]) == 60
        assert len(fb["vibro"]) == 10 and all(0.0 <= v <= 1.0 for v in fb["vibro"])
        assert len(fb["contacts"]) == 10 and fb["hand_sources"] == ["teleop", "teleop"]
        state = np.asarray(stack.gw.robot_state()["qpos"], dtype=np.float32)
        np.testing.assert_allclose(state[emb.LEFT_ARM], ARM["left"], atol=1e-3)
        np.testing.assert_allclose(state[emb.RIGHT_ARM], ARM["right"], atol=1e-3)
    finally:
        dev.close()


def test_a_bad_reading_is_answered_and_moves_nothing(stack: Stack, episode: str) -> None:
    dev, other = Device(stack.ws_url, device="glove"), Device(stack.ws_url, device="pedals")
    try:
        before = stack.status()["counters"]["forwarded"]
        dev.send({"type": "reading", "seq": 1, "t": 0.0, "glove": {"left": [0.5] * 21}})
        err = dev.until(lambda m: m["type"] == "error")
        assert err["code"] == 400 and err["seq"] == 1 and "glove.left" in err["error"] and "22" in err["error"]
        dev.send({"type": "reading", "seq": 2, "t": 0.0, "arm": {"left": [float("nan")] * 7}})
        assert "arm.left" in dev.until(lambda m: m["type"] == "error")["error"]
        dev.send(b"\xc1 not msgpack")  # type: ignore[arg-type]
        assert dev.until(lambda m: m["type"] == "error")["code"] == 400
        assert stack.status()["counters"]["forwarded"] == before  # no robot command from any of them
        # out of order: seq 5 then 4
        dev.send({"type": "reading", "seq": 5, "t": 0.0, "pedals": {"left": False, "right": False}})
        dev.send({"type": "reading", "seq": 4, "t": 0.0, "pedals": {"left": False, "right": False}})
        assert "seq" in dev.until(lambda m: m["type"] == "error")["error"]
        assert stack.status()["counters"]["forwarded"] == before + 1
        # the other device of the station is unaffected
        seq = other.reading(pedals={"left": False, "right": False})
        assert other.until(lambda m: m["type"] == "feedback" and m["acked_seq"] >= seq)["link"] == "up"
    finally:
        dev.close()
        other.close()


def test_out_of_range_values_are_clamped_and_counted(stack: Stack, episode: str) -> None:
    limits = stack.gw.limits()
    dev = Device(stack.ws_url)
    try:
        far = {"left": [10.0] * 7, "right": ARM["right"]}
        for _ in range(80):
            seq = dev.reading(arm=far)
            time.sleep(0.02)
        fb = dev.until(lambda m: m["type"] == "feedback" and m["acked_seq"] >= seq)
        assert fb["clamped"] >= 80
        state = np.asarray(stack.gw.robot_state()["qpos"], dtype=np.float32)
        np.testing.assert_allclose(state[emb.LEFT_ARM], np.asarray(limits["upper"])[emb.LEFT_ARM], atol=1e-3)
        metrics = httpx.get(f"http://127.0.0.1:{stack.http}/metrics", timeout=5).text
        assert f"dexmode_teleop_clamped_total {stack.status()['clamped']}" in metrics
    finally:
        dev.close()


def test_a_second_station_is_refused(stack: Stack, episode: str) -> None:
    dev = Device(stack.ws_url, station="s1")
    try:
        intruder = Device(stack.ws_url, station="s2")
        assert intruder.first["type"] == "error" and intruder.first["code"] == 409
        assert "s1" in intruder.first["error"]
        with grpc.insecure_channel(f"127.0.0.1:{stack.dev_grpc}") as ch:
            stub = teleop_pb2_grpc.TeleopDeviceServiceStub(ch)
            replies = stub.Connect(iter([teleop_pb2.DeviceMessage(type="hello", station="s3", device="exo")]))
            with pytest.raises(grpc.RpcError) as err:
                list(replies)
            assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        seq = dev.reading(arm=ARM)  # the station that holds the robot goes on
        assert dev.until(lambda m: m["type"] == "feedback" and m["acked_seq"] >= seq)
    finally:
        dev.close()


def test_a_grpc_device_speaks_the_same_fields(stack: Stack, episode: str) -> None:
    def messages() -> Iterator[teleop_pb2.DeviceMessage]:
        yield teleop_pb2.DeviceMessage(type="hello", station="s1", device="exo-grpc", feedback=True)
        for seq in range(1, 41):
            yield teleop_pb2.DeviceMessage(type="reading", seq=seq, t=seq * 0.02, arm_left=ARM["left"])
            time.sleep(0.02)
        yield teleop_pb2.DeviceMessage(type="reading", seq=41, t=1.0, glove_left=[0.5] * 21)
        time.sleep(0.5)

    with grpc.insecure_channel(f"127.0.0.1:{stack.dev_grpc}") as ch:
        stub = teleop_pb2_grpc.TeleopDeviceServiceStub(ch)
        replies = list(stub.Connect(messages(), timeout=30))
    assert replies[0].type == "welcome"
    errors = [r for r in replies if r.type == "error"]
    assert len(errors) == 1 and errors[0].seq == 41 and "glove.left" in errors[0].error
    feedback = [r for r in replies if r.type == "feedback"]
    assert feedback and max(r.acked_seq for r in feedback) == 40 and len(feedback[-1].vibro) == 10
    state = np.asarray(stack.gw.robot_state()["qpos"], dtype=np.float32)
    np.testing.assert_allclose(state[emb.LEFT_ARM], ARM["left"], atol=1e-3)


def test_the_robot_holds_when_the_teleop_gateway_dies(stack: Stack, redis_url: str, tmp_path: Any) -> None:
    """Kill -9 the teleop gateway mid-stream: the robot's hands go to hold within the 100 ms budget."""
    from services.common.episode_log.reader import EpisodeReader

    eid = stack.gw.create_episode({"task": "idle", "mode": "teleop", "max_steps": 100_000})["id"]
    dev = Device(stack.ws_url)
    try:
        for _ in range(25):
            dev.reading(arm=ARM, glove=GLOVE)
            time.sleep(0.02)
        killed_at = time.time()
        stack.teleop.kill9()
        time.sleep(0.5)
    finally:
        stack.gw.stop_episode(eid)
        stack.teleop = stack.start_teleop(tmp_path)  # the module's other tests go on with a fresh one
    time.sleep(0.5)
    with EpisodeReader(redis_url) as reader:
        frames = list(reader.frames(eid))
    before = [f for f in frames if f.wall_time < killed_at]
    after = [f for f in frames if f.wall_time >= killed_at]
    assert before and before[-1].hand_source == ("teleop", "teleop")
    held = next(f for f in after if f.hand_source == ("hold", "hold"))
    assert held.wall_time - killed_at <= 0.1


def test_with_a_token_devices_and_the_view_need_it(tmp_path: Any, redis_url: str) -> None:
    from websockets.exceptions import InvalidStatus

    rest, grpc_port, http, dev_grpc = free_port(), free_port(), free_port(), free_port()
    robot = procs.null_gateway(rest, grpc_port, redis_url, tmp_path).start()
    teleop = None
    try:
        procs.wait_http_ready(f"http://127.0.0.1:{rest}/readyz", robot)
        cmd = [*procs.DEXMODE, "serve", "teleop", "--port", str(http), "--grpc-port", str(dev_grpc),
               "--host", "127.0.0.1", "--robot-url", f"http://127.0.0.1:{rest}",
               "--robot-grpc", f"127.0.0.1:{grpc_port}"]  # fmt: skip
        teleop = procs.Proc("teleop-auth", cmd, tmp_path, {"DEXMODE_TELEOP_TOKEN": "s3cret"}).start()
        procs.wait_http_ready(f"http://127.0.0.1:{http}/readyz", teleop)  # the probes stay open
        for path in ("/v1/devices", "/v1/view"):
            with pytest.raises(InvalidStatus):
                connect(f"ws://127.0.0.1:{http}{path}", open_timeout=5).__enter__()
        with connect(f"ws://127.0.0.1:{http}/v1/devices", additional_headers={"authorization": "Bearer s3cret"},
                     open_timeout=5) as ws:  # fmt: skip
            ws.send(encode_frame({"type": "hello", "station": "s", "device": "d"}))
            assert decode_frame(ws.recv(timeout=10))["type"] == "welcome"
        with connect(f"ws://127.0.0.1:{http}/v1/view?token=s3cret", open_timeout=5) as view:
            assert json.loads(view.recv(timeout=10))["view"] == "status"
        with grpc.insecure_channel(f"127.0.0.1:{dev_grpc}") as ch:
            stub = teleop_pb2_grpc.TeleopDeviceServiceStub(ch)
            with pytest.raises(grpc.RpcError) as err:
                list(stub.Connect(iter([teleop_pb2.DeviceMessage(type="hello", station="s", device="g")]), timeout=10))
            assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
    finally:
        if teleop is not None:
            teleop.stop()
        robot.stop()

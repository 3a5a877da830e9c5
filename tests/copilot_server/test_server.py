"""The copilot server on a real loopback port: skills, stream semantics, bad-input codes, health, SIGTERM."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from services.common.clients.copilot import CopilotClient
from services.common.codec import encode_tensor
from services.common.errors import ValidationError
from services.common.net import free_port
from services.common.proto_gen.dexmode.v1 import copilot_pb2, copilot_pb2_grpc
from services.copilot_server.engine import CopilotEngine
from services.copilot_server.server import serve_locally
from tests.copilot_server.test_engine import hand_obs


class LoopbackServer:
    """A real copilot server on its own event loop thread (``serve_locally``), stopped by :meth:`stop`."""

    def __init__(self, root: Path, token: str | None = None) -> None:
        self._stack = contextlib.ExitStack()
        self.target = self._stack.enter_context(serve_locally(root, token))

    def stop(self) -> None:
        self._stack.close()


@pytest.fixture
def server(ckpt_root: Path) -> Iterator[LoopbackServer]:
    s = LoopbackServer(ckpt_root)
    yield s
    s.stop()


@pytest.fixture
def client(server: LoopbackServer) -> Iterator[CopilotClient]:
    with CopilotClient(server.target) as c:
        yield c


def test_list_skills(client: CopilotClient) -> None:
    skills = {s.name: s for s in client.list_skills()}
    assert set(skills) == {"rotate", "hold"}
    assert skills["rotate"].axes == ("z+", "z-")
    assert skills["rotate"].control_hz == 20.0 and skills["rotate"].history == 3
    assert skills["rotate"].checkpoint_id == "rotate-test0"
    assert skills["rotate"].action_scale == pytest.approx(0.05)


def test_cli_skills_with_a_target_lists_what_that_server_serves(server: LoopbackServer, monkeypatch) -> None:
    import json

    from typer.testing import CliRunner

    from services.copilot_server.cli import ping_app

    monkeypatch.delenv("DEXMODE_COPILOT_TOKEN", raising=False)
    res = CliRunner().invoke(ping_app, ["skills", "--target", server.target, "--json"])
    assert res.exit_code == 0, res.output
    rows = {r["name"]: r for r in json.loads(res.output)}
    assert set(rows) == {"rotate", "hold"} and rows["rotate"]["checkpoint_id"] == "rotate-test0"


def test_health_serving(server: LoopbackServer) -> None:
    with grpc.insecure_channel(server.target) as ch:
        resp = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service="dexmode.v1.CopilotService"))
    assert resp.status == health_pb2.HealthCheckResponse.SERVING


def test_stream_matches_core_and_keeps_history_per_stream(client: CopilotClient, ckpt_root: Path) -> None:
    core = CopilotEngine.from_checkpoints(ckpt_root)
    ref_a, ref_b = core.open_stream(), core.open_stream()
    with client.control() as a, client.control() as b:
        for k in range(6):  # interleaved: each stream's history must see only its own observations
            got_a = a.step(hand_obs(k))
            got_b = b.step(hand_obs(10 - k, axis="z-"))
            np.testing.assert_allclose(got_a.target, core.step(ref_a, hand_obs(k)).target, atol=1e-6)
            np.testing.assert_allclose(got_b.target, core.step(ref_b, hand_obs(10 - k, axis="z-")).target, atol=1e-6)
            assert got_a.step == k and got_a.checkpoint_id == "rotate-test0"


def test_new_stream_starts_fresh(client: CopilotClient) -> None:
    stateless = client.act(hand_obs(4))
    with client.control() as s:
        for k in range(5):
            s.step(hand_obs(k))
        warm = s.step(hand_obs(4))
    with client.control() as s:
        fresh = s.step(hand_obs(4))
    np.testing.assert_allclose(fresh.target, stateless.target, atol=1e-6)
    assert not np.allclose(warm.target, fresh.target)


def _raw_obs(**over: object) -> copilot_pb2.HandObservation:
    msg = hand_obs(1).to_proto()
    for k, v in over.items():
        if isinstance(v, np.ndarray):
            getattr(msg, k).CopyFrom(encode_tensor(v))
        else:
            setattr(msg, k, v)
    return msg


BAD = {
    "wrong joint count": {"joint_pos": np.zeros(21, dtype=np.float32)},
    "wrong target count": {"prev_target": np.zeros(23, dtype=np.float32)},
    "wrong tactile count": {"tactile": np.zeros(60, dtype=np.float32)},
    "NaN joint": {"joint_pos": np.array([np.nan] + [0.0] * 21, dtype=np.float32)},
    "Inf tactile": {"tactile": np.array([np.inf] + [0.0] * 29, dtype=np.float32)},
    "unknown skill": {"skill": "juggle"},
    "unknown axis": {"axis": "w+"},
    "unknown side": {"side": "middle"},
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_input_is_invalid_argument_on_act_and_control(server: LoopbackServer, case: str) -> None:
    with grpc.insecure_channel(server.target) as ch:
        stub = copilot_pb2_grpc.CopilotServiceStub(ch)
        with pytest.raises(grpc.RpcError) as err:
            stub.Act(_raw_obs(**BAD[case]), timeout=5)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        with pytest.raises(grpc.RpcError) as err:
            list(stub.Control(iter([_raw_obs(), _raw_obs(**BAD[case])]), timeout=5))
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
        assert err.value.details()  # names the field


def test_undecodable_bytes_are_invalid_argument_on_act_and_control(server: LoopbackServer) -> None:
    """Bytes that are no HandObservation: INVALID_ARGUMENT (not UNKNOWN), also mid-stream after a good message."""
    garbage = b"\xff\xff\xff\xff"
    with grpc.insecure_channel(server.target) as ch:
        with pytest.raises(grpc.RpcError) as err:
            ch.unary_unary("/dexmode.v1.CopilotService/Act")(garbage, timeout=5)
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and "do not parse" in err.value.details()
        control = ch.stream_stream("/dexmode.v1.CopilotService/Control")
        with pytest.raises(grpc.RpcError) as err:
            list(control(iter([_raw_obs().SerializeToString(), garbage]), timeout=5))
        assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    with CopilotClient(server.target) as client:  # and the server goes on serving
        assert client.act(hand_obs(1)).checkpoint_id == "rotate-test0"


def test_a_control_stream_keeps_one_request_id(server: LoopbackServer) -> None:
    with grpc.insecure_channel(server.target) as ch:
        call = copilot_pb2_grpc.CopilotServiceStub(ch).Control(
            iter([_raw_obs(), _raw_obs()]), metadata=(("x-request-id", "hand-right-1"),), timeout=5
        )
        assert len(list(call)) == 2
        assert dict(call.trailing_metadata())["x-request-id"] == "hand-right-1"
    with CopilotClient(server.target) as client, client.control(request_id="hand-left-2") as hand:
        hand.step(hand_obs(1))
        assert hand.request_id == "hand-left-2"
        with client.control() as fresh:
            assert len(fresh.request_id) == 16 and fresh.request_id != hand.request_id


def test_client_maps_invalid_argument(client: CopilotClient) -> None:
    with pytest.raises(ValidationError, match="skill"):
        client.act(hand_obs(1, skill="juggle"))


def test_cli_serve_ping_and_sigterm(ckpt_root: Path) -> None:
    port = free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    code = "from services.copilot_server.cli import serve_app; serve_app()"
    args = ["--host", "127.0.0.1", "--port", str(port), "--checkpoints", str(ckpt_root), "--grace-s", "1"]
    proc = subprocess.Popen([sys.executable, "-c", code, *args], env=env, stderr=subprocess.PIPE, text=True)
    try:
        ping = [sys.executable, "-c", "from services.copilot_server.cli import ping_app; ping_app()", "ping"]
        deadline = time.time() + 30
        while True:
            out = subprocess.run([*ping, "--target", f"127.0.0.1:{port}", "--json"], capture_output=True, text=True)
            if out.returncode == 0 or time.time() > deadline:
                break
            time.sleep(0.3)
        assert out.returncode == 0, out.stdout + out.stderr
        assert '"health": "SERVING"' in out.stdout and '"rotate"' in out.stdout
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
    finally:
        if proc.poll() is None:
            proc.kill()


def test_a_token_server_refuses_anonymous_calls_and_clients_send_the_env_token(ckpt_root: Path, monkeypatch) -> None:
    from services.common.errors import DexmodeError

    srv = LoopbackServer(ckpt_root, token="s3cret")
    try:
        with CopilotClient(srv.target, token="") as anonymous, pytest.raises(DexmodeError, match="UNAUTHENTICATED"):
            anonymous.list_skills()
        monkeypatch.setenv("DEXMODE_COPILOT_TOKEN", "s3cret")  # what compose gives the robot gateway
        with CopilotClient(srv.target) as c:
            assert {s.name for s in c.list_skills()}
    finally:
        srv.stop()

"""RobotGatewayClient against a real gateway process (null backend, real Redis): REST episodes, Teleop, errors."""

from __future__ import annotations

import time

import numpy as np
import pytest

from services.common import embodiment as emb
from services.common.clients.robot import RobotGatewayClient
from services.common.errors import ConflictError, DexmodeError, NotFoundError, UnavailableError, ValidationError
from services.common.net import free_port
from services.common.teleop import Pedals, TeleopCommand, TeleopTargets
from tests.robot_gateway import procs
from tests.robot_gateway.conftest import wait_until

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def gateway(tmp_path_factory, redis_url):
    port, grpc_port = free_port(), free_port()
    proc = procs.null_gateway(port, grpc_port, redis_url, tmp_path_factory.mktemp("gateway")).start()
    try:
        procs.wait_http_ready(f"http://127.0.0.1:{port}/readyz", proc)
        procs.wait_grpc_serving(f"127.0.0.1:{grpc_port}", proc)
        with RobotGatewayClient(f"http://127.0.0.1:{port}", f"127.0.0.1:{grpc_port}") as client:
            yield client
    finally:
        t0 = time.monotonic()
        code = proc.stop()
    assert code == 0 and time.monotonic() - t0 < 10, f"gateway did not stop cleanly ({code}):\n{proc.tail()}"


def test_episode_lifecycle_and_conflict(gateway: RobotGatewayClient) -> None:
    assert gateway.ready()
    eid = gateway.create_episode({"task": "tabletop_pick", "mode": "teleop", "max_steps": 100_000})["id"]
    with pytest.raises(ConflictError) as err:
        gateway.create_episode({"task": "tabletop_pick", "mode": "teleop"})
    assert str(err.value).startswith("POST /v1/episodes answered 409: ") and eid in str(err.value)
    wait_until(lambda: gateway.get_episode(eid)["step"] > 10)
    assert gateway.robot_state()["episode"] == eid
    stopped = gateway.stop_episode(eid)
    assert stopped["status"] == "stopped" and stopped["metrics"]["ticks"] == stopped["step"]
    assert eid in [e["id"] for e in gateway.list_episodes()]


def test_estop_refuses_episodes_until_reset(gateway: RobotGatewayClient) -> None:
    assert gateway.estop("test") == {"estop": True} and gateway.robot_state()["estop"] is True
    with pytest.raises(ConflictError, match="e-stop"):
        gateway.create_episode({"task": "idle", "mode": "teleop", "max_steps": 5})
    assert gateway.reset_estop() == {"estop": False}
    eid = gateway.create_episode({"task": "idle", "mode": "teleop", "max_steps": 5})["id"]
    wait_until(lambda: gateway.get_episode(eid)["status"] == "completed")


def test_rest_errors_are_one_line_domain_errors(gateway: RobotGatewayClient) -> None:
    with pytest.raises(ValidationError) as err:
        gateway.create_episode({"task": "tabletop_pik", "mode": "teleop"})
    assert err.value.field == "POST /v1/episodes answered 422" and "did you mean" in err.value.problem
    with pytest.raises(ValidationError, match="bogus"):
        gateway.create_episode({"task": "idle", "bogus": 1})
    with pytest.raises(NotFoundError, match="^GET /v1/episodes/nope answered 404: "):
        gateway.get_episode("nope")
    with pytest.raises(NotFoundError):
        gateway.stop_episode("nope")
    assert "\n" not in str(err.value)


def test_unreachable_gateway_is_unavailable() -> None:
    with RobotGatewayClient(f"http://127.0.0.1:{free_port()}", f"127.0.0.1:{free_port()}", timeout=2) as client:
        with pytest.raises(UnavailableError, match="unreachable"):
            client.get_episode("x")
        assert not client.ready()
        with pytest.raises(UnavailableError):
            client.wait_grpc_ready(timeout=0.5)


def test_teleop_stream_drives_the_robot(gateway: RobotGatewayClient) -> None:
    eid = gateway.create_episode({"task": "tabletop_pick", "mode": "teleop", "max_steps": 100_000})["id"]
    arm = np.full(2 * emb.ARM_DOF, 0.2, np.float32)
    seen = []
    with gateway.teleop() as stream:
        for seq in range(1, 200):
            stream.send(TeleopCommand(seq=seq, targets=TeleopTargets(arm=arm), pedals=Pedals(right=True)))
            fb = stream.recv(timeout=5)
            seen.append(fb)
            if seq > 20 and np.allclose(fb.state[emb.ARM], arm, atol=1e-5):
                break
    gateway.stop_episode(eid)
    last = seen[-1]
    assert np.allclose(last.state[emb.ARM], arm, atol=1e-5)  # the delta-limited ramp reached the target
    assert last.acked_seq > 0 and len(last.contacts()) == 10 and not last.estop
    assert last.hand_sources == ("hold", "hold")  # pedal pressed but no copilot server: the hand holds
    stereo = [fb for fb in seen if fb.images]  # the stereo head frames, sent when new
    assert stereo and all(sorted(fb.images) == ["head_left", "head_right"] for fb in stereo)
    assert stereo[0].images["head_left"].shape == (224, 224, 3)
    assert len(stereo) / (seen[-1].timestamp - seen[0].timestamp) >= 15.0
    assert last.episode_id == eid and last.sim_state == b""  # the null robot is no sim


def test_limits_and_one_operator_stream_per_robot(gateway: RobotGatewayClient) -> None:
    limits = gateway.limits()
    assert limits["joints"] == list(emb.JOINT_NAMES) and len(limits["lower"]) == len(limits["upper"]) == 63
    assert gateway.robot_state()["backend"] == "null"
    eid = gateway.create_episode({"task": "idle", "mode": "teleop", "max_steps": 100_000})["id"]
    with gateway.teleop(timeout=30) as first:
        first.send(TeleopCommand(seq=1))
        first.recv(timeout=5)  # the stream is open on the gateway
        with gateway.teleop(timeout=10) as second:
            err = second.wait(timeout=10)
        assert isinstance(err, ConflictError) and str(err) == (
            "teleop refused: robot robot0 already has an operator stream"
        )
        first.send(TeleopCommand(seq=2))
        wait_until(lambda: first.recv(timeout=1).acked_seq == 2, timeout=5)  # the first goes on
    gateway.stop_episode(eid)


def test_refused_teleop_command_ends_the_stream_with_a_validation_error(gateway: RobotGatewayClient) -> None:
    with gateway.teleop(timeout=10) as stream:
        stream.send(TeleopCommand(seq=1, targets=TeleopTargets(hand=np.full(2 * emb.HAND_DOF, np.nan))))
        err = stream.wait(timeout=10)
    assert isinstance(err, ValidationError) and "hand: contains NaN" in str(err) and "\n" not in str(err)
    with pytest.raises(ValidationError):  # after any feedback that came before the refusal
        for _ in range(10):
            stream.recv(timeout=1)
    with pytest.raises(ValidationError):
        stream.send(TeleopCommand(seq=2))


def test_a_gateway_with_a_token_refuses_rest_and_teleop_without_it(tmp_path, redis_url, monkeypatch) -> None:
    port, grpc_port = free_port(), free_port()
    proc = procs.null_gateway(port, grpc_port, redis_url, tmp_path, token="s3cret").start()
    try:
        procs.wait_http_ready(f"http://127.0.0.1:{port}/readyz", proc)  # the probes stay open
        with RobotGatewayClient(f"http://127.0.0.1:{port}", f"127.0.0.1:{grpc_port}", token="") as anonymous:
            with pytest.raises(DexmodeError, match="answered 401"):
                anonymous.list_episodes()
            with (
                pytest.raises(Exception, match="UNAUTHENTICATED|nauthenticated"),
                anonymous.teleop(timeout=5) as stream,
            ):
                stream.recv(timeout=5)
        monkeypatch.setenv("DEXMODE_ROBOT_TOKEN", "s3cret")  # the client reads the gateway's variable
        with RobotGatewayClient(f"http://127.0.0.1:{port}", f"127.0.0.1:{grpc_port}") as client:
            assert client.list_episodes() == []
            eid = client.create_episode({"task": "idle", "mode": "teleop", "max_steps": 100_000})["id"]
            with client.teleop(timeout=5) as stream:
                stream.send(TeleopCommand(seq=1, targets=TeleopTargets(), pedals=Pedals()))
                assert stream.recv(timeout=5).acked_seq >= 0
            client.stop_episode(eid)
    finally:
        proc.stop()

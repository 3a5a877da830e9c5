"""The gRPC server on loopback: Infer, seeds, batching, deadlines, bad inputs, health, shutdown, auth."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc

from services.common import embodiment as emb
from services.common.clients.vla import VlaClient, make_request
from services.common.codec import encode_image, encode_jpeg, encode_tensor
from services.common.proto_gen.dexmode.v1 import tensor_pb2, vla_pb2
from services.common.vla_values import synthetic_observation
from services.vla_server.engine import VlaEngine
from services.vla_server.server import ServerThread, VlaServer, VlaServerConfig
from tests.vla_server.conftest import health_status, make_engine, make_server


def test_infer_returns_50x64_float32(client: VlaClient, server: ServerThread) -> None:
    chunk = client.infer(synthetic_observation(1), seed=1)
    assert chunk.actions.shape == (50, 64) and chunk.actions.dtype == np.float32
    assert chunk.server_ms > 0 and chunk.checkpoint_id == "tiny-init-seed0"
    assert chunk.step == 1


def test_jpeg_frames_are_accepted(server: ServerThread) -> None:
    with VlaClient(f"127.0.0.1:{server.port}", image_encoding="jpeg", token="") as c:
        assert c.infer(synthetic_observation(2), seed=2).actions.shape == (50, 64)


def test_same_seed_identical_in_process_and_over_grpc(
    client: VlaClient, engine: VlaEngine, server: ServerThread
) -> None:
    obs = synthetic_observation(5)
    remote = client.infer(obs, seed=42).actions
    assert np.array_equal(remote, engine.infer_blocking(obs, seed=42).actions)
    assert np.array_equal(remote, server.call(engine.infer(obs, seed=42)).actions)
    assert not np.array_equal(remote, client.infer(obs, seed=43).actions)


def test_concurrent_requests_share_model_calls(client: VlaClient, engine: VlaEngine) -> None:
    n = 8
    obs = [synthetic_observation(10 + i, prompt=f"grasp {i}") for i in range(n)]
    alone = [engine.infer_blocking(o, seed=i).actions for i, o in enumerate(obs)]
    before = engine.model_calls
    barrier = threading.Barrier(n)

    def call(i: int) -> vla_pb2.InferResponse:
        req = make_request(obs[i], seed=i, num_steps=0, image_encoding="raw", robot_id=f"robot{i}")
        barrier.wait()
        return client.infer_proto(req)

    with ThreadPoolExecutor(n) as pool:
        responses = list(pool.map(call, range(n)))
    assert engine.model_calls - before < n
    assert max(r.timing.batch_size for r in responses) > 1
    for resp, ref in zip(responses, alone, strict=True):
        got = np.frombuffer(resp.actions.data, np.float32).reshape(50, 64)
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5)


def test_metadata_and_reflection(client: VlaClient, server: ServerThread) -> None:
    md = client.metadata()
    assert md.horizon == 50 and len(md.action_names) == 64 and md.cameras == emb.VLA_CAMERAS
    with grpc.insecure_channel(f"127.0.0.1:{server.port}") as ch:
        stub = reflection_pb2_grpc.ServerReflectionStub(ch)
        req = reflection_pb2.ServerReflectionRequest(list_services="")
        names = {s.name for r in stub.ServerReflectionInfo(iter([req])) for s in r.list_services_response.service}
    assert {"dexmode.v1.VlaService", "grpc.health.v1.Health"} <= names


# --- bad inputs: INVALID_ARGUMENT naming the field, health stays SERVING ------------------------


def _good() -> vla_pb2.InferRequest:
    return make_request(synthetic_observation(0), seed=0, num_steps=0, image_encoding="raw", robot_id="")


def _edit(fn: Callable[[vla_pb2.InferRequest], None]) -> vla_pb2.InferRequest:
    req = _good()
    fn(req)
    return req


def _state(values: np.ndarray) -> Callable[[vla_pb2.InferRequest], None]:
    return lambda r: r.observation.state.CopyFrom(encode_tensor(values.astype(np.float32)))


def _image(cam: str, img: tensor_pb2.Image) -> Callable[[vla_pb2.InferRequest], None]:
    return lambda r: r.observation.images[cam].CopyFrom(img)


def _nan_state() -> np.ndarray:
    s = np.zeros(emb.STATE_DIM, np.float32)
    s[3] = np.nan
    return s


def _inf_tactile(r: vla_pb2.InferRequest) -> None:
    t = np.zeros(emb.TACTILE_DIM, np.float32)
    t[-1] = np.inf
    r.observation.tactile.CopyFrom(encode_tensor(t))


_RGB = np.zeros((224, 224, 3), np.uint8)
BAD_INPUTS: dict[str, tuple[Callable[[vla_pb2.InferRequest], None], str]] = {
    "missing camera": (lambda r: r.observation.images.pop("wrist_left"), "observation.images[wrist_left]"),
    "unknown camera": (_image("chest", encode_image(_RGB)), "images[chest]"),
    "wrong image size": (_image("head_left", encode_image(np.zeros((120, 160, 3), np.uint8))), "images[head_left]"),
    "raw bytes mismatch": (
        _image("wrist_right", tensor_pb2.Image(height=224, width=224, encoding=tensor_pb2.Image.RGB8, data=b"\0" * 99)),
        "observation.images[wrist_right].data",
    ),
    "unspecified encoding": (
        _image("head_left", tensor_pb2.Image(height=224, width=224, data=_RGB.tobytes())),
        "observation.images[head_left].encoding",
    ),
    "corrupt jpeg": (
        _image(
            "head_left", tensor_pb2.Image(height=224, width=224, encoding=tensor_pb2.Image.JPEG, data=b"\xff\xd8junk")
        ),
        "observation.images[head_left].data",
    ),
    "jpeg size disagrees with header": (
        _image(
            "head_left",
            tensor_pb2.Image(height=224, width=224, encoding=tensor_pb2.Image.JPEG, data=encode_jpeg(_RGB[:100])),
        ),
        "observation.images[head_left].data",
    ),
    "state dims": (_state(np.zeros(emb.STATE_DIM - 1)), "observation.state.shape"),
    "force dims": (
        lambda r: r.observation.force.CopyFrom(encode_tensor(np.zeros(13, np.float32))),
        "observation.force",
    ),
    "tactile dims": (
        lambda r: r.observation.tactile.CopyFrom(encode_tensor(np.zeros((2, 30), np.float32))),
        "observation.tactile",
    ),
    "state dtype": (
        lambda r: r.observation.state.CopyFrom(tensor_pb2.Tensor(shape=[63], dtype="complex64", data=b"")),
        "observation.state.dtype",
    ),
    "NaN state": (_state(_nan_state()), "observation.state: contains NaN"),
    "Inf tactile": (_inf_tactile, "observation.tactile: contains NaN"),
    "missing state": (lambda r: r.observation.ClearField("state"), "observation.state"),
    "empty prompt": (lambda r: setattr(r.observation, "prompt", ""), "observation.prompt"),
    "blank prompt": (lambda r: setattr(r.observation, "prompt", " \n\t "), "observation.prompt"),
    "over-long prompt": (lambda r: setattr(r.observation, "prompt", "pick " * 200), "observation.prompt"),
    "negative num_steps": (lambda r: setattr(r, "num_steps", -3), "num_steps"),
    "huge num_steps": (lambda r: setattr(r, "num_steps", 10_000), "num_steps"),
    "no observation": (lambda r: r.ClearField("observation"), "observation"),
    "oversized message": (_image("head_right", encode_image(np.zeros((1024, 1024, 3), np.uint8))), "request"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS), ids=list(BAD_INPUTS))
def test_bad_input_is_invalid_argument_and_server_stays_serving(
    case: str, client: VlaClient, server: ServerThread
) -> None:
    edit, field = BAD_INPUTS[case]
    with pytest.raises(grpc.RpcError) as info:
        client.infer_proto(_edit(edit))
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT, info.value.details()
    assert field in info.value.details()
    assert health_status(server.port) == "SERVING"
    assert client.infer_proto(_good()).actions.shape == [50, 64]


# --- deadlines ------------------------------------------------------------------------------


def test_expired_deadline_is_dropped_and_server_keeps_serving() -> None:
    engine = make_engine(max_batch=8, max_queue_delay_ms=300.0)
    srv = make_server(engine)
    try:
        with VlaClient(f"127.0.0.1:{srv.port}", token="") as c:
            before = engine.model_calls
            with pytest.raises(grpc.RpcError) as info:
                c.infer(synthetic_observation(0), seed=0, timeout=0.05)
            assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
            time.sleep(0.4)  # the batch window closes; the expired request must not reach the model
            assert engine.model_calls == before
            assert c.infer(synthetic_observation(0), seed=0, timeout=5).actions.shape == (50, 64)
            assert engine.model_calls == before + 1
            assert health_status(srv.port) == "SERVING"
    finally:
        srv.stop()


# --- health and lifecycle -------------------------------------------------------------------


def test_health_not_serving_until_warm_then_not_serving_on_shutdown() -> None:
    gate = threading.Event()
    engine = make_engine()

    def slow_loader() -> VlaEngine:
        gate.wait(10)
        return engine

    cfg = VlaServerConfig(host="127.0.0.1", port=0, grace_s=2.0)
    srv = ServerThread(VlaServer(cfg, loader=slow_loader)).start(wait=False)
    try:
        t_end = time.monotonic() + 10
        while srv.port == 0 and time.monotonic() < t_end:
            time.sleep(0.01)
        assert health_status(srv.port) == "NOT_SERVING"
        assert health_status(srv.port, "") == "NOT_SERVING"
        with VlaClient(f"127.0.0.1:{srv.port}", timeout=0.5, token="") as c:
            with pytest.raises(grpc.RpcError) as info:
                c.infer(synthetic_observation(0))
            assert info.value.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
            gate.set()
            while health_status(srv.port) != "SERVING" and time.monotonic() < t_end:
                time.sleep(0.01)
            assert health_status(srv.port) == "SERVING"
            assert c.infer(synthetic_observation(0), timeout=5).actions.shape == (50, 64)

        with grpc.insecure_channel(f"127.0.0.1:{srv.port}") as ch:
            watch = health_pb2_grpc.HealthStub(ch).Watch(health_pb2.HealthCheckRequest(service="dexmode.v1.VlaService"))
            seen = [next(watch).status]
            stopping = srv.submit(srv.server.stop(2.0))
            seen.append(next(watch).status)
            stopping.result(10)
        assert seen == [health_pb2.HealthCheckResponse.SERVING, health_pb2.HealthCheckResponse.NOT_SERVING]
    finally:
        gate.set()
        srv.stop()


def test_graceful_shutdown_completes_in_flight_requests() -> None:
    engine = make_engine(max_batch=8, max_queue_delay_ms=300.0)
    srv = make_server(engine)
    target = f"127.0.0.1:{srv.port}"
    with VlaClient(target, timeout=10, token="") as c, ThreadPoolExecutor(3) as pool:
        futures = [pool.submit(c.infer, synthetic_observation(i), seed=i) for i in range(3)]
        time.sleep(0.1)  # all three are queued, waiting for the batch window
        assert engine.model_calls == 0
        srv.call(srv.server.stop(5.0))
        chunks = [f.result(10) for f in futures]
    assert [ch.actions.shape for ch in chunks] == [(50, 64)] * 3
    assert engine.model_calls == 1
    with VlaClient(target, timeout=1, token="", retry=None) as c, pytest.raises(grpc.RpcError) as info:
        c.infer(synthetic_observation(0))
    assert info.value.code() in (grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.DEADLINE_EXCEEDED)
    srv.stop()


# --- auth -----------------------------------------------------------------------------------


def test_token_auth() -> None:
    srv = make_server(make_engine(), token="s3cret")
    try:
        target = f"127.0.0.1:{srv.port}"
        for token in ("", "wrong"):
            with VlaClient(target, token=token) as c, pytest.raises(grpc.RpcError) as info:
                c.infer(synthetic_observation(0))
            assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
        with VlaClient(target, token="s3cret") as c:
            assert c.infer(synthetic_observation(0), seed=1).actions.shape == (50, 64)
            assert c.metadata().horizon == 50
        assert health_status(srv.port) == "SERVING"  # probes need no secret
    finally:
        srv.stop()


def test_token_from_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    srv = make_server(make_engine(), token="from-env")
    try:
        monkeypatch.setenv("DEXMODE_VLA_TOKEN", "from-env")
        with VlaClient(f"127.0.0.1:{srv.port}") as c:
            assert c.infer(synthetic_observation(0)).actions.shape == (50, 64)
    finally:
        srv.stop()


def test_metrics_port_serves_prometheus() -> None:
    import urllib.request

    srv = make_server(make_engine(), metrics_port=0)
    try:
        with VlaClient(f"127.0.0.1:{srv.port}", token="") as c:
            c.infer(synthetic_observation(0))
            with pytest.raises(grpc.RpcError):
                c.infer_proto(_edit(lambda r: setattr(r.observation, "prompt", "")))
        assert srv.server.grpc is not None and srv.server.grpc.metrics_port
        text = urllib.request.urlopen(f"http://127.0.0.1:{srv.server.grpc.metrics_port}/metrics", timeout=5).read()
        body = text.decode()
        for name in ("dexmode_grpc_requests_total", "dexmode_grpc_latency_seconds", "dexmode_vla_batch_size"):
            assert name in body
        assert 'code="INVALID_ARGUMENT"' in body and "dexmode_vla_queue_depth" in body
    finally:
        srv.stop()

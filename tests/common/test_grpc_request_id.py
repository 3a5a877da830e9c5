"""A request id follows a chunk: the gateway binds one per request (per copilot stream), the clients send it as
``x-request-id``, the real servers log it in their JSON records and echo it in the trailing metadata."""

from __future__ import annotations

import asyncio
import dataclasses
import io
import json
import logging
import re
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import grpc
import pytest

from services.common.clients.vla import make_request
from services.common.grpc_server import GrpcServer, JsonFormatter
from services.common.net import REQUEST_ID_KEY, request_id_scope
from services.common.proto_gen.dexmode.v1 import vla_pb2, vla_pb2_grpc
from services.common.vla_values import synthetic_observation
from services.copilot_server.server import ServeOptions, build
from services.robot_gateway.chunks import ChunkBuffer
from services.robot_gateway.clients import copilot_opener, vla_infer_factory
from services.robot_gateway.config import EpisodeSpec, GatewayConfig
from services.robot_gateway.copilot_link import CopilotLink
from services.robot_gateway.scheduler import ChunkScheduler
from services.vla_server.server import ServerThread
from tests.copilot_server.conftest import write_checkpoint
from tests.copilot_server.test_engine import hand_obs
from tests.vla_server.conftest import make_engine, make_server

INTERCEPTORS = "services.common.grpc_server.interceptors"
SCHEDULER = "services.robot_gateway.scheduler"


@contextmanager
def json_logs(*debug_loggers: str) -> Iterator[Callable[[], list[dict[str, Any]]]]:
    """Every record of this process as the services' JSON lines; ``debug_loggers`` log at DEBUG meanwhile."""
    buf = io.StringIO()
    handler = logging.StreamHandler(buf)
    handler.setFormatter(JsonFormatter("test"))
    root = logging.getLogger()
    root.addHandler(handler)
    levels = {name: logging.getLogger(name).level for name in debug_loggers}
    for name in debug_loggers:
        logging.getLogger(name).setLevel(logging.DEBUG)
    try:
        yield lambda: [json.loads(line) for line in buf.getvalue().splitlines()]
    finally:
        root.removeHandler(handler)
        for name, level in levels.items():
            logging.getLogger(name).setLevel(level)


def wait_for(predicate: Callable[[], Any], timeout: float = 10.0) -> Any:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        if value := predicate():
            return value
        time.sleep(0.02)
    raise TimeoutError("condition not met in time")


@pytest.fixture(scope="module")
def vla() -> Iterator[ServerThread]:
    srv = make_server(make_engine())
    yield srv
    srv.stop()


def test_a_vla_call_logs_the_request_id_it_carries_and_echoes_it(vla: ServerThread) -> None:
    with json_logs(INTERCEPTORS) as records, grpc.insecure_channel(f"127.0.0.1:{vla.port}") as channel:
        stub = vla_pb2_grpc.VlaServiceStub(channel)
        request = make_request(synthetic_observation(0), seed=1, num_steps=0, image_encoding="raw", robot_id="r")
        reply, call = stub.Infer.with_call(request, metadata=((REQUEST_ID_KEY, "chunk-42"),), timeout=10)
        assert reply.actions.shape == [50, 64]
        assert dict(call.trailing_metadata())[REQUEST_ID_KEY] == "chunk-42"
        with pytest.raises(grpc.RpcError) as info:  # an error answer carries it too
            stub.Infer(vla_pb2.InferRequest(), metadata=((REQUEST_ID_KEY, "chunk-43"),), timeout=10)
        assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT  # type: ignore[attr-defined]
        assert dict(info.value.trailing_metadata())[REQUEST_ID_KEY] == "chunk-43"  # type: ignore[attr-defined]
        _, call = stub.GetMetadata.with_call(vla_pb2.GetMetadataRequest(), timeout=10)
        fresh = dict(call.trailing_metadata())[REQUEST_ID_KEY]
    logged = {(r.get("request_id"), r["msg"]) for r in records()}
    assert ("chunk-42", "/dexmode.v1.VlaService/Infer -> OK") in logged
    assert ("chunk-43", "/dexmode.v1.VlaService/Infer -> INVALID_ARGUMENT") in logged
    assert any(m.startswith("/dexmode.v1.VlaService/Infer -> INVALID_ARGUMENT: observation") for r, m in logged if r)
    assert re.fullmatch("[0-9a-f]{16}", fresh) and (fresh, "/dexmode.v1.VlaService/GetMetadata -> OK") in logged


def test_the_gateway_request_id_follows_a_chunk_into_the_vla_server_log(vla: ServerThread) -> None:
    """The scheduler's chunk event, its own log line and the server's record name the same id."""
    cfg = GatewayConfig(vla_target=f"127.0.0.1:{vla.port}", vla_deadline_s=10.0)
    make, close = vla_infer_factory(cfg)
    spec = EpisodeSpec("idle", instruction="pick up the cube", seed=3)
    scheduler = ChunkScheduler(make(spec), threshold=10, dt=0.02, episode_id="ep-7")
    buffer = ChunkBuffer()
    with json_logs(INTERCEPTORS, SCHEDULER) as records:
        scheduler.start()
        try:
            scheduler.submit(dataclasses.replace(synthetic_observation(0), step=12), 12)
            kind, chunk = wait_for(lambda: scheduler.poll(13, buffer))[0]
        finally:
            scheduler.stop()
            close()
    assert kind == "chunk"
    rid = chunk["request_id"]
    assert re.fullmatch("[0-9a-f]{16}", rid)
    by_id = [r for r in records() if r.get("request_id") == rid]
    gateway = next(r for r in by_id if r["logger"] == SCHEDULER)
    assert gateway["episode_id"] == "ep-7" and gateway["step"] == 12
    assert any(r["logger"] == INTERCEPTORS and r["method"] == "/dexmode.v1.VlaService/Infer" for r in by_id)


def test_a_failed_request_names_its_id_in_the_vla_error_event() -> None:
    def infer(obs: Any, **rtc: Any) -> Any:
        raise ConnectionError("down")

    scheduler = ChunkScheduler(infer, threshold=10, dt=0.02)
    scheduler.start()
    try:
        scheduler.submit(synthetic_observation(0), 0)
        events = wait_for(lambda: scheduler.poll(1, ChunkBuffer()))
    finally:
        scheduler.stop()
    assert events[0][0] == "vla_error" and re.fullmatch("[0-9a-f]{16}", events[0][1]["request_id"])


def test_a_copilot_stream_carries_one_request_id_into_the_server_log(tmp_path: Path) -> None:
    write_checkpoint(tmp_path, "rotate", ("z+", "z-"))
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    opts = ServeOptions(host="127.0.0.1", port=0, checkpoints=tmp_path, grace_s=0.5)
    server: GrpcServer = asyncio.run_coroutine_threadsafe(build(opts), loop).result(30)
    opener, _hz, close = copilot_opener(GatewayConfig(copilot_target=f"127.0.0.1:{server.port}"))
    link = CopilotLink("right", opener("right", "rotate", "z+"), "rotate", "z+")
    try:
        with json_logs(INTERCEPTORS) as records:
            link.start()
            for k in range(200):
                link.push(hand_obs(k))
                if link.commands >= 3:
                    break
                time.sleep(0.01)
            link.close()
            wait_for(lambda: any(r.get("method") == "/dexmode.v1.CopilotService/Control" for r in records()))
    finally:
        close()
        asyncio.run_coroutine_threadsafe(server.shutdown(0.2), loop).result(10)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)
    up = next(fields for kind, fields in link.events if kind == "copilot_up")
    served = [r for r in records() if r.get("method") == "/dexmode.v1.CopilotService/Control"]
    assert re.fullmatch("[0-9a-f]{16}", up["request_id"]) and served[0]["request_id"] == up["request_id"]


def test_a_bound_request_id_is_what_the_clients_send(vla: ServerThread) -> None:
    from services.common.clients.vla import VlaClient

    captured: list[str] = []

    class Recorder(grpc.UnaryUnaryClientInterceptor):
        def intercept_unary_unary(self, continuation, details, request):  # type: ignore[no-untyped-def]
            captured.append(dict(details.metadata or ())[REQUEST_ID_KEY])
            return continuation(details, request)

    with VlaClient(f"127.0.0.1:{vla.port}", timeout=10, token="") as client:
        client._stub = vla_pb2_grpc.VlaServiceStub(grpc.intercept_channel(client._channel, Recorder()))
        with request_id_scope("bound-1"):
            client.metadata()
        client.metadata()
    assert captured[0] == "bound-1" and re.fullmatch("[0-9a-f]{16}", captured[1])

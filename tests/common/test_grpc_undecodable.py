"""Bytes that do not parse as the request message: INVALID_ARGUMENT on every DexMoDE method, one WARNING per period."""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import AsyncIterator, Iterator
from typing import Any

import grpc
import pytest
from google.protobuf import message_factory
from google.protobuf.descriptor import MethodDescriptor

from services.common.clients.vla import VlaClient
from services.common.grpc_server import GrpcServer, ServerOptions
from services.common.grpc_server.undecodable import UndecodableLog, UndecodableRequest
from services.common.net import REQUEST_ID_KEY
from services.common.proto_gen.dexmode.v1 import copilot_pb2, robot_pb2, teleop_pb2, vla_pb2
from services.common.vla_values import synthetic_observation
from services.vla_server.server import ServerThread
from tests.vla_server.conftest import make_engine, make_server

GARBAGE = b"\xff\xff\xff\xff"  # a field tag whose varint never ends: no protobuf message parses it
SERVICES = [
    service
    for module in (vla_pb2, copilot_pb2, robot_pb2, teleop_pb2)
    for service in module.DESCRIPTOR.services_by_name.values()
]
METHODS = [method for service in SERVICES for method in service.methods]
LOGGER = "services.common.grpc_server.undecodable"


def _handler(method: MethodDescriptor) -> grpc.RpcMethodHandler:
    """A handler with the method's real (de)serializers; stream handlers read every request, as servicers do."""
    request = message_factory.GetMessageClass(method.input_type)
    response = message_factory.GetMessageClass(method.output_type)
    kw: dict[str, Any] = {"request_deserializer": request.FromString, "response_serializer": response.SerializeToString}

    async def unary(msg: Any, context: grpc.aio.ServicerContext) -> Any:
        return response()

    async def stream(msgs: AsyncIterator[Any], context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
        async for _ in msgs:
            yield response()

    if method.client_streaming:
        return grpc.stream_stream_rpc_method_handler(stream, **kw)
    return grpc.unary_unary_rpc_method_handler(unary, **kw)


async def _every_service(token: str | None = None) -> GrpcServer:
    server = GrpcServer(ServerOptions(host="127.0.0.1", port=0, token=token, grace_s=0.2))
    server.server.add_generic_rpc_handlers(
        [grpc.method_handlers_generic_handler(s.full_name, {m.name: _handler(m) for m in s.methods}) for s in SERVICES]
    )
    await server.start([s.full_name for s in SERVICES])
    return server


async def _send_garbage(channel: grpc.aio.Channel, method: MethodDescriptor, metadata: Any = ()) -> grpc.aio.Call:
    """One undecodable message to ``method``; returns the finished call (raw bytes: no serializer)."""
    path = f"/{method.containing_service.full_name}/{method.name}"
    if method.client_streaming:
        call = channel.stream_stream(path)(metadata=metadata)
        await call.write(GARBAGE)
        with pytest.raises(grpc.aio.AioRpcError):
            await call.read()
    else:
        call = channel.unary_unary(path)(GARBAGE, metadata=metadata)
        with pytest.raises(grpc.aio.AioRpcError):
            await call
    return call


def test_every_dexmode_method_answers_undecodable_bytes_invalid_argument(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.INFO)

    async def main() -> dict[str, tuple[str, str, str]]:
        server = await _every_service()
        seen: dict[str, tuple[str, str, str]] = {}
        try:
            async with grpc.aio.insecure_channel(f"127.0.0.1:{server.port}") as channel:
                for method in METHODS:
                    call = await _send_garbage(channel, method, ((REQUEST_ID_KEY, f"rid-{method.name}"),))
                    echoed = dict(await call.trailing_metadata()).get(REQUEST_ID_KEY, "")
                    seen[method.full_name] = ((await call.code()).name, await call.details(), echoed)
                health = channel.unary_unary("/grpc.health.v1.Health/Check")
                with pytest.raises(grpc.aio.AioRpcError) as info:
                    await health(GARBAGE)
                seen["health"] = (info.value.code().name, info.value.details() or "", "")
        finally:
            await server.shutdown(0)
        return seen

    seen = asyncio.run(main())
    assert len(seen) == len(METHODS) + 1 == 8  # 7 DexMoDE methods and health
    for name, (code, details, echoed) in seen.items():
        assert code == "INVALID_ARGUMENT", (name, code, details)
        assert "do not parse" in details, details
        assert name == "health" or echoed == f"rid-{name.rsplit('.', 1)[1]}"
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR or r.exc_info]


def test_without_the_token_undecodable_bytes_are_still_unauthenticated() -> None:
    async def main() -> list[str]:
        server = await _every_service(token="t0k")
        try:
            async with grpc.aio.insecure_channel(f"127.0.0.1:{server.port}") as channel:
                infer = next(m for m in METHODS if m.name == "Infer")
                anonymous = await _send_garbage(channel, infer)
                signed = await _send_garbage(channel, infer, (("authorization", "Bearer t0k"),))
                return [(await anonymous.code()).name, (await signed.code()).name]
        finally:
            await server.shutdown(0)

    assert asyncio.run(main()) == ["UNAUTHENTICATED", "INVALID_ARGUMENT"]


@pytest.fixture(scope="module")
def vla() -> Iterator[ServerThread]:
    srv = make_server(make_engine())
    yield srv
    srv.stop()


def test_a_flood_of_undecodable_requests_logs_one_warning_and_no_traceback(
    vla: ServerThread, caplog: pytest.LogCaptureFixture
) -> None:
    """100 garbage Infers to a real VLA server: 100 × INVALID_ARGUMENT, at most 2 log lines, and it still serves."""
    caplog.set_level(logging.INFO)
    with grpc.insecure_channel(f"127.0.0.1:{vla.port}") as channel:
        infer = channel.unary_unary("/dexmode.v1.VlaService/Infer", request_serializer=None)
        codes = set()
        for _ in range(100):
            with pytest.raises(grpc.RpcError) as info:
                infer(GARBAGE, timeout=5)
            codes.add(info.value.code())  # type: ignore[attr-defined]
    assert codes == {grpc.StatusCode.INVALID_ARGUMENT}
    lines = [r for r in caplog.records if r.name == LOGGER]
    assert 1 <= len(lines) <= 2 and all(r.levelno == logging.WARNING for r in lines)
    assert lines[0].count == 1 and "/dexmode.v1.VlaService/Infer" in lines[0].getMessage()  # type: ignore[attr-defined]
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR or r.exc_info]
    assert "Traceback" not in caplog.text
    with VlaClient(f"127.0.0.1:{vla.port}", timeout=10, token="") as client:
        assert client.infer(synthetic_observation(0), seed=1).actions.shape == (50, 64)


def test_the_warning_repeats_once_per_period_with_the_count(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, LOGGER)
    counter = UndecodableLog(period_s=0.2)
    for _ in range(5):
        counter.record("/m", UndecodableRequest("DecodeError: x"))
    time.sleep(0.25)
    counter.record("/m", UndecodableRequest("DecodeError: x"))
    assert [r.count for r in caplog.records] == [1, 5]  # type: ignore[attr-defined]
    assert counter.total == 6

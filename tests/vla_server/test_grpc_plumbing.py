"""services.common.grpc_server on a real loopback server: error mapping, auth, health, JSON logs."""

from __future__ import annotations

import asyncio
import io
import json
import logging
from collections.abc import AsyncIterator

import grpc
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

from services.common.errors import ConflictError, DecodeError, NotFoundError, UnavailableError, ValidationError
from services.common.grpc_server import GrpcServer, JsonFormatter, ServerOptions, TokenAuthInterceptor, status_for

ERRORS: dict[str, tuple[BaseException, grpc.StatusCode]] = {
    "decode": (DecodeError("observation.state.data", "bad bytes"), grpc.StatusCode.INVALID_ARGUMENT),
    "validation": (ValidationError("observation.prompt", "empty prompt"), grpc.StatusCode.INVALID_ARGUMENT),
    "notfound": (NotFoundError("no skill 'spin'"), grpc.StatusCode.NOT_FOUND),
    "unavailable": (UnavailableError("loading"), grpc.StatusCode.UNAVAILABLE),
    "conflict": (ConflictError("episode active"), grpc.StatusCode.FAILED_PRECONDITION),
    "timeout": (TimeoutError("deadline passed in queue"), grpc.StatusCode.DEADLINE_EXCEEDED),
    "bug": (RuntimeError("secret internals"), grpc.StatusCode.INTERNAL),
}


def test_status_for_maps_every_domain_error() -> None:
    for exc, code in ERRORS.values():
        assert status_for(exc)[0] == code
    assert "secret" not in status_for(RuntimeError("secret internals"))[1]  # internals stay in the log


def _generic_handler() -> grpc.GenericRpcHandler:
    async def unary(request: bytes, context: grpc.aio.ServicerContext) -> bytes:
        name = request.decode()
        if name == "ok":
            return b"fine"
        raise ERRORS[name][0]

    async def stream(request: bytes, context: grpc.aio.ServicerContext) -> AsyncIterator[bytes]:
        yield b"one"
        raise ERRORS[request.decode()][0]

    ident = dict(request_deserializer=None, response_serializer=None)
    return grpc.method_handlers_generic_handler(
        "test.Plumbing",
        {
            "Unary": grpc.unary_unary_rpc_method_handler(unary, **ident),  # type: ignore[arg-type]
            "Stream": grpc.unary_stream_rpc_method_handler(stream, **ident),  # type: ignore[arg-type]
        },
    )


async def _serve(token: str | None = None) -> GrpcServer:
    server = GrpcServer(ServerOptions(host="127.0.0.1", port=0, token=token, grace_s=1.0))
    server.server.add_generic_rpc_handlers((_generic_handler(),))
    await server.start(["test.Plumbing"])
    return server


def test_errors_map_to_codes_over_the_wire(caplog: pytest.LogCaptureFixture) -> None:
    async def main() -> None:
        server = await _serve()
        async with grpc.aio.insecure_channel(f"127.0.0.1:{server.port}") as ch:
            unary = ch.unary_unary("/test.Plumbing/Unary")
            stream = ch.unary_stream("/test.Plumbing/Stream")
            assert await unary(b"ok") == b"fine"
            for name, (exc, code) in ERRORS.items():
                with pytest.raises(grpc.aio.AioRpcError) as info:
                    await unary(name.encode())
                assert info.value.code() == code
                if code == grpc.StatusCode.INVALID_ARGUMENT:
                    assert isinstance(exc, DecodeError | ValidationError) and exc.field in (info.value.details() or "")
                call = stream(name.encode())
                assert await call.read() == b"one"
                with pytest.raises(grpc.aio.AioRpcError) as info:
                    await call.read()
                assert info.value.code() == code
        assert server.errors.in_flight == 0
        await server.shutdown()

    with caplog.at_level(logging.ERROR, logger="services.common.grpc_server"):
        asyncio.run(main())
    assert any("RuntimeError: secret internals" in r.getMessage() for r in caplog.records)  # traceback logged


def test_auth_interceptor_exempts_health_and_checks_the_token() -> None:
    with pytest.raises(ValueError):
        TokenAuthInterceptor("")

    async def main() -> None:
        server = await _serve(token="t0k")
        await server.set_serving()
        target = f"127.0.0.1:{server.port}"
        async with grpc.aio.insecure_channel(target) as ch:
            resp = await health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service="test.Plumbing"))
            assert resp.status == health_pb2.HealthCheckResponse.SERVING
            unary = ch.unary_unary("/test.Plumbing/Unary")
            stream = ch.unary_stream("/test.Plumbing/Stream")
            for md in ((), (("authorization", "Bearer nope"),), (("authorization", "t0k"),)):
                with pytest.raises(grpc.aio.AioRpcError) as info:
                    await unary(b"ok", metadata=md)
                assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
                with pytest.raises(grpc.aio.AioRpcError) as info:
                    await stream(b"bug", metadata=md).read()
                assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
            assert await unary(b"ok", metadata=(("authorization", "Bearer t0k"),)) == b"fine"
        await server.shutdown()

    asyncio.run(main())


def test_json_formatter_writes_one_object_per_line() -> None:
    buf = io.StringIO()
    handler = logging.StreamHandler(buf)
    handler.setFormatter(JsonFormatter("vla_server"))
    logger = logging.getLogger("test.jsonlog")
    logger.addHandler(handler)
    logger.propagate = False
    logger.warning("queue full", extra={"depth": 256})
    rec = json.loads(buf.getvalue())
    assert rec["msg"] == "queue full" and rec["depth"] == 256 and rec["service"] == "vla_server"
    assert rec["level"] == "warning" and rec["logger"] == "test.jsonlog"

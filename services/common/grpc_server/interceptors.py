"""The interceptors every DexMoDE gRPC server runs: domain errors to status codes, metrics, bearer-token auth.

Servicers raise :mod:`services.common.errors`; :class:`ErrorMappingInterceptor` turns them into
``context.abort`` with a status code (:func:`status_for`), counts requests, latency and calls in
flight, answers requests whose bytes do not parse with INVALID_ARGUMENT (:mod:`.undecodable`), and binds
the call's ``x-request-id`` (received, else fresh) for its logs and echoes it in the trailing metadata.
:class:`TokenAuthInterceptor` refuses calls without the configured bearer token; health probes are exempt.
"""

from __future__ import annotations

import asyncio
import hmac
import inspect
import logging
import time
import traceback
from collections.abc import AsyncIterator, Awaitable, Callable, Sequence
from typing import Any

import grpc
from grpc_reflection.v1alpha import reflection
from prometheus_client import Counter, Gauge, Histogram

from services.common.errors import (
    ConflictError,
    DecodeError,
    NotFoundError,
    UnavailableError,
    ValidationError,
)
from services.common.grpc_server.undecodable import (
    UndecodableLog,
    UndecodableRequest,
    checked,
    checked_stream,
    guard,
)
from services.common.net import REQUEST_ID_KEY, request_id_from, request_id_scope

log = logging.getLogger(__name__)

HEALTH_SERVICE = "grpc.health.v1.Health"
REFLECTION_SERVICE = reflection.SERVICE_NAME
EXEMPT_FROM_AUTH = (f"/{HEALTH_SERVICE}/",)
"""Method prefixes that never need a token: probes must work without secrets."""
_NOT_DRAINED = (f"/{HEALTH_SERVICE}/", f"/{REFLECTION_SERVICE}/")

# --- metrics (one set per process, labelled by method) ---------------------------------------

RPC_REQUESTS = Counter("dexmode_grpc_requests", "gRPC requests handled, by method and status code", ["method", "code"])
RPC_LATENCY = Histogram(
    "dexmode_grpc_latency_seconds",
    "gRPC handler latency, by method",
    ["method"],
    buckets=(0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0),
)
RPC_IN_FLIGHT = Gauge("dexmode_grpc_in_flight", "gRPC requests in flight")
RPC_ERRORS = Counter("dexmode_grpc_errors", "gRPC requests that did not end OK, by method and code", ["method", "code"])

# --- error mapping --------------------------------------------------------------------------

_CODES: tuple[tuple[type[BaseException], grpc.StatusCode], ...] = (
    (DecodeError, grpc.StatusCode.INVALID_ARGUMENT),
    (ValidationError, grpc.StatusCode.INVALID_ARGUMENT),
    (NotFoundError, grpc.StatusCode.NOT_FOUND),
    (UnavailableError, grpc.StatusCode.UNAVAILABLE),
    (ConflictError, grpc.StatusCode.FAILED_PRECONDITION),
    (TimeoutError, grpc.StatusCode.DEADLINE_EXCEEDED),
)


def status_for(exc: BaseException) -> tuple[grpc.StatusCode, str]:
    """The status code and details a domain error maps to; anything unknown is INTERNAL."""
    for kind, code in _CODES:
        if isinstance(exc, kind):
            return code, str(exc) or type(exc).__name__
    return grpc.StatusCode.INTERNAL, f"internal error: {type(exc).__name__}"


Behavior = Callable[..., Any]


def _wrap_handler(
    handler: grpc.RpcMethodHandler,
    wrap_unary: Callable[[Behavior], Behavior],
    wrap_stream: Callable[[Behavior], Behavior],
    request_deserializer: Callable[[bytes], Any] | None = None,
) -> grpc.RpcMethodHandler:
    """Rebuild ``handler`` with its behavior wrapped; unary responses use ``wrap_unary``, streams ``wrap_stream``.

    ``request_deserializer`` replaces the handler's own when given.
    """
    kw = {
        "request_deserializer": request_deserializer or handler.request_deserializer,
        "response_serializer": handler.response_serializer,
    }
    if handler.unary_unary:
        return grpc.unary_unary_rpc_method_handler(wrap_unary(handler.unary_unary), **kw)
    if handler.stream_unary:
        return grpc.stream_unary_rpc_method_handler(wrap_unary(handler.stream_unary), **kw)
    if handler.unary_stream:
        return grpc.unary_stream_rpc_method_handler(wrap_stream(handler.unary_stream), **kw)
    return grpc.stream_stream_rpc_method_handler(wrap_stream(handler.stream_stream), **kw)


class ErrorMappingInterceptor(grpc.aio.ServerInterceptor):
    """Maps domain errors to status codes in one place, and records metrics and in-flight count.

    Servicers raise :mod:`services.common.errors`; this turns them into ``context.abort`` with the
    error's message (which names the field). Unknown exceptions become INTERNAL, traceback logged.
    A request whose bytes do not parse is INVALID_ARGUMENT, counted in :attr:`undecodable`.

    Args:
        undecodable_log_period_s: at most one WARNING about undecodable requests per this many seconds.
    """

    def __init__(self, undecodable_log_period_s: float = 10.0) -> None:
        self.in_flight = 0
        self.undecodable = UndecodableLog(undecodable_log_period_s)
        self._idle = asyncio.Event()
        self._idle.set()

    async def wait_idle(self, timeout: float) -> bool:
        """Wait until no request is in flight (or ``timeout`` s); True when idle."""
        try:
            await asyncio.wait_for(self._idle.wait(), timeout)
        except TimeoutError:
            return False
        return True

    def _enter(self) -> float:
        self.in_flight += 1
        self._idle.clear()
        RPC_IN_FLIGHT.inc()
        return time.perf_counter()

    def _exit(self, method: str, code: grpc.StatusCode, t0: float) -> None:
        self.in_flight -= 1
        if self.in_flight == 0:
            self._idle.set()
        RPC_IN_FLIGHT.dec()
        seconds = time.perf_counter() - t0
        log.debug("%s -> %s", method, code.name, extra={"method": method, "code": code.name, "ms": 1e3 * seconds})
        RPC_LATENCY.labels(method).observe(seconds)
        RPC_REQUESTS.labels(method, code.name).inc()
        if code != grpc.StatusCode.OK:
            RPC_ERRORS.labels(method, code.name).inc()

    def _log(self, method: str, exc: BaseException) -> grpc.StatusCode:
        code, details = status_for(exc)
        if isinstance(exc, UndecodableRequest):
            self.undecodable.record(method, exc)  # a flood of garbage must not flood the log
        elif code == grpc.StatusCode.INTERNAL:
            log.error("unhandled error in %s\n%s", method, "".join(traceback.format_exception(exc)))
        else:
            log.info("%s -> %s: %s", method, code.name, details)
        return code

    @staticmethod
    def _code_of(context: grpc.aio.ServicerContext) -> grpc.StatusCode:
        code = context.code()
        return code if isinstance(code, grpc.StatusCode) else grpc.StatusCode.OK

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(handler_call_details)
        method = handler_call_details.method
        if handler is None:
            return handler
        if method.startswith(_NOT_DRAINED):
            return self._guarded(handler, method)  # health Watch and reflection streams live as long as the client
        request_id = request_id_from(handler_call_details.invocation_metadata)
        check = checked_stream if handler.request_streaming else checked

        def wrap_unary(behavior: Behavior) -> Behavior:
            async def wrapped(request: Any, context: grpc.aio.ServicerContext) -> Any:
                t0, code = self._enter(), grpc.StatusCode.OK
                with request_id_scope(request_id) as rid:
                    context.set_trailing_metadata(((REQUEST_ID_KEY, rid),))
                    try:
                        response = await behavior(check(request), context)
                        code = self._code_of(context)
                        return response
                    except grpc.aio.AbortError:
                        code = self._code_of(context)
                        raise
                    except asyncio.CancelledError:
                        code = grpc.StatusCode.CANCELLED
                        raise
                    except Exception as exc:
                        code = self._log(method, exc)
                        await context.abort(code, status_for(exc)[1])
                    finally:
                        self._exit(method, code, t0)

            return wrapped

        def wrap_stream(behavior: Behavior) -> Behavior:
            async def wrapped(request: Any, context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
                t0, code = self._enter(), grpc.StatusCode.OK
                with request_id_scope(request_id) as rid:
                    context.set_trailing_metadata(((REQUEST_ID_KEY, rid),))
                    try:
                        result = behavior(check(request), context)
                        if inspect.isasyncgen(result):
                            async for item in result:
                                yield item
                        else:
                            await result  # a behavior that writes with context.write
                        code = self._code_of(context)
                    except grpc.aio.AbortError:
                        code = self._code_of(context)
                        raise
                    except (asyncio.CancelledError, GeneratorExit):
                        code = grpc.StatusCode.CANCELLED
                        raise
                    except Exception as exc:
                        code = self._log(method, exc)
                        await context.abort(code, status_for(exc)[1])
                    finally:
                        self._exit(method, code, t0)

            return wrapped

        return _wrap_handler(handler, wrap_unary, wrap_stream, guard(handler.request_deserializer))

    def _guarded(self, handler: grpc.RpcMethodHandler, method: str) -> grpc.RpcMethodHandler:
        """``handler`` with undecodable requests answered INVALID_ARGUMENT, and nothing else changed."""
        check = checked_stream if handler.request_streaming else checked

        async def refuse(context: grpc.aio.ServicerContext, exc: UndecodableRequest) -> None:
            self.undecodable.record(method, exc)
            await context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))

        def wrap_unary(behavior: Behavior) -> Behavior:
            async def wrapped(request: Any, context: grpc.aio.ServicerContext) -> Any:
                try:
                    return await behavior(check(request), context)
                except UndecodableRequest as exc:
                    await refuse(context, exc)

            return wrapped

        def wrap_stream(behavior: Behavior) -> Behavior:
            async def wrapped(request: Any, context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
                try:
                    async for item in _responses(behavior(check(request), context)):
                        yield item
                except UndecodableRequest as exc:
                    await refuse(context, exc)

            return wrapped

        return _wrap_handler(handler, wrap_unary, wrap_stream, guard(handler.request_deserializer))


async def _responses(result: Any) -> AsyncIterator[Any]:
    """The items of a streaming behavior: an async generator's, or none when it writes with ``context.write``."""
    if inspect.isasyncgen(result):
        async for item in result:
            yield item
    else:
        await result


class TokenAuthInterceptor(grpc.aio.ServerInterceptor):
    """Rejects calls without ``authorization: Bearer <token>`` metadata (UNAUTHENTICATED); health is exempt."""

    def __init__(self, token: str, exempt: Sequence[str] = EXEMPT_FROM_AUTH) -> None:
        if not token:
            raise ValueError("token must be a non-empty string")
        self._expected = f"Bearer {token}".encode()
        self._exempt = tuple(exempt)

    def _authorized(self, details: grpc.HandlerCallDetails) -> bool:
        for key, value in details.invocation_metadata or ():
            if key == "authorization":
                got = value.encode() if isinstance(value, str) else bytes(value)
                return hmac.compare_digest(got, self._expected)
        return False

    async def intercept_service(
        self,
        continuation: Callable[[grpc.HandlerCallDetails], Awaitable[grpc.RpcMethodHandler]],
        handler_call_details: grpc.HandlerCallDetails,
    ) -> grpc.RpcMethodHandler:
        handler = await continuation(handler_call_details)
        if handler is None or handler_call_details.method.startswith(self._exempt):
            return handler
        if self._authorized(handler_call_details):
            return handler

        async def deny(request: Any, context: grpc.aio.ServicerContext) -> Any:
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or invalid 'authorization: Bearer' token")

        async def deny_stream(request: Any, context: grpc.aio.ServicerContext) -> AsyncIterator[Any]:
            await context.abort(grpc.StatusCode.UNAUTHENTICATED, "missing or invalid 'authorization: Bearer' token")
            yield None  # pragma: no cover - unreachable, makes this an async generator

        return _wrap_handler(handler, lambda _: deny, lambda _: deny_stream)

"""Server plumbing shared by every DexMoDE gRPC server (DESIGN §1 rules, STYLE §8).

One place for: the ``grpc.aio`` server with ``grpc.health.v1`` and reflection, the mapping
of domain errors to status codes (one interceptor), optional bearer-token auth, request
metrics, message-size limits, SIGTERM/SIGINT → NOT_SERVING → drain → ``stop(grace)``,
the Prometheus HTTP port and structured JSON logs.

    server = GrpcServer(ServerOptions(port=50051, token=os.environ.get("DEXMODE_VLA_TOKEN")))
    vla_pb2_grpc.add_VlaServiceServicer_to_server(servicer, server.server)
    await server.start(["dexmode.v1.VlaService"])
    await server.set_serving()            # only once the model is warm
    server.install_signal_handlers()
    await server.wait_for_termination()
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import inspect
import json
import logging
import signal
import sys
import time
import traceback
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1._async import HealthServicer
from grpc_reflection.v1alpha import reflection
from prometheus_client import Counter, Gauge, Histogram

from services.common.errors import (
    ConflictError,
    DecodeError,
    NotFoundError,
    UnavailableError,
    ValidationError,
)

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
) -> grpc.RpcMethodHandler:
    """Rebuild ``handler`` with its behavior wrapped; unary responses use ``wrap_unary``, streams ``wrap_stream``."""
    kw = {"request_deserializer": handler.request_deserializer, "response_serializer": handler.response_serializer}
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
    """

    def __init__(self) -> None:
        self.in_flight = 0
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
        RPC_LATENCY.labels(method).observe(time.perf_counter() - t0)
        RPC_REQUESTS.labels(method, code.name).inc()
        if code != grpc.StatusCode.OK:
            RPC_ERRORS.labels(method, code.name).inc()

    @staticmethod
    def _log(method: str, exc: BaseException) -> grpc.StatusCode:
        code, details = status_for(exc)
        if code == grpc.StatusCode.INTERNAL:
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
        if handler is None or method.startswith(_NOT_DRAINED):
            return handler  # health Watch and reflection streams live as long as the client; never drain them

        def wrap_unary(behavior: Behavior) -> Behavior:
            async def wrapped(request: Any, context: grpc.aio.ServicerContext) -> Any:
                t0, code = self._enter(), grpc.StatusCode.OK
                try:
                    response = await behavior(request, context)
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
                try:
                    result = behavior(request, context)
                    if inspect.isasyncgen(result):
                        async for item in result:
                            yield item
                    else:
                        await result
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

        return _wrap_handler(handler, wrap_unary, wrap_stream)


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


# --- the server -----------------------------------------------------------------------------


@dataclass(frozen=True)
class ServerOptions:
    """How a DexMoDE gRPC server listens and stops.

    Attributes:
        host: bind address.
        port: gRPC port; 0 picks a free one (see :attr:`GrpcServer.port`).
        token: when set, every non-health call needs ``authorization: Bearer <token>``.
        max_message_bytes: transport limit for received and sent messages.
        grace_s: how long ``stop`` lets in-flight calls finish.
        drain_s: pause after turning NOT_SERVING so load balancers stop routing before new calls are refused.
        metrics_port: Prometheus HTTP port; None disables, 0 picks a free one.
    """

    host: str = "0.0.0.0"
    port: int = 0
    token: str | None = None
    max_message_bytes: int = 64 << 20
    grace_s: float = 10.0
    drain_s: float = 0.0
    metrics_port: int | None = None


class GrpcServer:
    """A ``grpc.aio`` server with health, reflection, the error interceptor and a clean shutdown.

    Health reports NOT_SERVING from start until :meth:`set_serving`; :meth:`shutdown` turns it
    NOT_SERVING again, waits for in-flight calls, then stops with the grace period.
    """

    def __init__(self, options: ServerOptions, extra_interceptors: Iterable[grpc.aio.ServerInterceptor] = ()) -> None:
        self.options = options
        self.errors = ErrorMappingInterceptor()
        interceptors: list[grpc.aio.ServerInterceptor] = []
        if options.token:
            interceptors.append(TokenAuthInterceptor(options.token))
        interceptors.append(self.errors)
        interceptors.extend(extra_interceptors)
        self.server = grpc.aio.server(
            interceptors=interceptors,
            options=[
                ("grpc.max_receive_message_length", options.max_message_bytes),
                ("grpc.max_send_message_length", options.max_message_bytes),
                ("grpc.so_reuseport", 0),
            ],
        )
        self.health = HealthServicer()
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.server)
        self.port = 0
        self.metrics_port: int | None = None
        self._services: list[str] = [""]
        self._stopping: asyncio.Task[None] | None = None
        self._metrics_httpd: Any = None

    async def start(self, service_names: Sequence[str]) -> int:
        """Register reflection, bind, start NOT_SERVING; returns the bound port."""
        self._services = ["", *service_names]
        for name in self._services:
            await self.health.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
        reflection.enable_server_reflection([*service_names, HEALTH_SERVICE, REFLECTION_SERVICE], self.server)
        self.port = self.server.add_insecure_port(f"{self.options.host}:{self.options.port}")
        if self.port == 0:
            raise OSError(f"could not bind {self.options.host}:{self.options.port}")
        await self.server.start()
        if self.options.metrics_port is not None:
            self.metrics_port = self.start_metrics()
        log.info("grpc server listening", extra={"port": self.port, "services": list(service_names)})
        return self.port

    def start_metrics(self) -> int:
        """Serve Prometheus metrics over HTTP; returns the bound port."""
        from prometheus_client import start_http_server

        port = self.options.metrics_port or 0
        httpd, _thread = start_http_server(port, addr=self.options.host)
        self._metrics_httpd = httpd
        return int(httpd.server_port)

    async def set_serving(self, serving: bool = True) -> None:
        status = health_pb2.HealthCheckResponse.SERVING if serving else health_pb2.HealthCheckResponse.NOT_SERVING
        for name in self._services:
            await self.health.set(name, status)

    def install_signal_handlers(
        self,
        shutdown: Callable[[], Awaitable[None]] | None = None,
        signals: Sequence[int] = (signal.SIGTERM, signal.SIGINT),
    ) -> None:
        """On SIGTERM/SIGINT run ``shutdown`` (default :meth:`shutdown`) once; later signals are ignored."""
        loop = asyncio.get_running_loop()
        for sig in signals:
            with contextlib.suppress(NotImplementedError, RuntimeError):  # not the main thread / not POSIX
                loop.add_signal_handler(sig, self._on_signal, sig, shutdown or self.shutdown)

    def _on_signal(self, sig: int, shutdown: Callable[[], Awaitable[None]]) -> None:
        log.info("signal received, shutting down", extra={"signal": signal.Signals(sig).name})
        if self._stopping is None:
            self._stopping = asyncio.ensure_future(shutdown())

    async def shutdown(self, grace_s: float | None = None) -> None:
        """NOT_SERVING → wait ``drain_s`` → wait for in-flight calls → ``stop(grace)``."""
        grace = self.options.grace_s if grace_s is None else grace_s
        await self.health.enter_graceful_shutdown()
        t0 = time.monotonic()
        if self.options.drain_s > 0:
            await asyncio.sleep(self.options.drain_s)
        drained = await self.errors.wait_idle(max(0.0, grace - (time.monotonic() - t0)))
        log.info("draining done", extra={"drained": drained, "in_flight": self.errors.in_flight})
        await self.server.stop(max(0.0, grace - (time.monotonic() - t0)))
        if self._metrics_httpd is not None:
            self._metrics_httpd.shutdown()
            self._metrics_httpd.server_close()
            self._metrics_httpd = None

    async def wait_for_termination(self) -> None:
        await self.server.wait_for_termination()
        if self._stopping is not None:
            await self._stopping


# --- structured logs ------------------------------------------------------------------------

_STD_ATTRS = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime"}


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts, level, logger, msg, service, and any ``extra={...}`` fields."""

    def __init__(self, service: str = "") -> None:
        super().__init__()
        self.service = service

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": round(record.created, 6),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        if self.service:
            out["service"] = self.service
        for key, value in vars(record).items():
            if key not in _STD_ATTRS and not key.startswith("_"):
                out[key] = value
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def configure_json_logging(service: str, level: str | int = "INFO", stream: Any = None) -> None:
    """Route the root logger to one JSON line per record on ``stream`` (stderr by default)."""
    handler = logging.StreamHandler(stream or sys.stderr)
    handler.setFormatter(JsonFormatter(service))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level if isinstance(level, int) else level.upper())

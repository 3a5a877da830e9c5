"""``GrpcServer``: a ``grpc.aio`` server with health, reflection, the interceptors and a graceful stop.

Health reports NOT_SERVING from start until ``set_serving``; SIGTERM/SIGINT (or ``shutdown``) turns
it NOT_SERVING again, waits ``drain_s``, waits for calls in flight, then stops with the grace period.
Prometheus metrics are served over HTTP when ``ServerOptions.metrics_port`` is set.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
import time
from collections.abc import Awaitable, Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_health.v1._async import HealthServicer
from grpc_reflection.v1alpha import reflection

from services.common.grpc_server.interceptors import (
    HEALTH_SERVICE,
    REFLECTION_SERVICE,
    ErrorMappingInterceptor,
    TokenAuthInterceptor,
)
from services.common.tls import add_port, load_tls

log = logging.getLogger(__name__)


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
        max_connection_age_s: after this long (±10 % jitter) the server asks a client to reconnect (HTTP/2
            GOAWAY), so clients balancing over ``dns:///`` re-resolve and replicas added later get traffic;
            None never asks.
        max_connection_age_grace_s: how long calls still open on an aged connection may go on before it is
            closed under them; None lets them finish, however long (streams such as ``Control`` or ``Teleop``
            are never cut: only new calls move).
        undecodable_log_period_s: requests whose bytes do not parse are answered INVALID_ARGUMENT and
            logged as one WARNING per this many seconds, with their count.
    """

    host: str = "0.0.0.0"
    port: int = 0
    token: str | None = None
    max_message_bytes: int = 64 << 20
    grace_s: float = 10.0
    drain_s: float = 0.0
    metrics_port: int | None = None
    max_connection_age_s: float | None = 30.0
    max_connection_age_grace_s: float | None = None
    undecodable_log_period_s: float = 10.0

    def channel_args(self) -> list[tuple[str, int]]:
        """The ``grpc.aio.server`` options these settings stand for."""
        args = [
            ("grpc.max_receive_message_length", self.max_message_bytes),
            ("grpc.max_send_message_length", self.max_message_bytes),
            ("grpc.so_reuseport", 0),
        ]
        if self.max_connection_age_s is not None:
            args.append(("grpc.max_connection_age_ms", max(1, round(1e3 * self.max_connection_age_s))))
            if self.max_connection_age_grace_s is not None:
                args.append(("grpc.max_connection_age_grace_ms", max(0, round(1e3 * self.max_connection_age_grace_s))))
        return args


class GrpcServer:
    """A ``grpc.aio`` server with health, reflection, the error interceptor and a clean shutdown.

    Health reports NOT_SERVING from start until :meth:`set_serving`; :meth:`shutdown` turns it
    NOT_SERVING again, waits for in-flight calls, then stops with the grace period.
    """

    def __init__(self, options: ServerOptions, extra_interceptors: Iterable[grpc.aio.ServerInterceptor] = ()) -> None:
        self.options = options
        self.errors = ErrorMappingInterceptor(options.undecodable_log_period_s)
        interceptors: list[grpc.aio.ServerInterceptor] = []
        if options.token:
            interceptors.append(TokenAuthInterceptor(options.token))
        interceptors.append(self.errors)
        interceptors.extend(extra_interceptors)
        self.server = grpc.aio.server(interceptors=interceptors, options=options.channel_args())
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
        self.port = add_port(self.server, f"{self.options.host}:{self.options.port}", load_tls())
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

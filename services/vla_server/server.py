"""The VLA server process: gRPC (+ health, reflection, metrics) and the optional openpi websocket over one engine.

Start-up order makes health honest: the gRPC port opens NOT_SERVING, the model loads and warms up,
then health turns SERVING. Shutdown (SIGTERM/SIGINT or :meth:`VlaServer.stop`): NOT_SERVING → drain
in-flight calls → ``stop(grace)`` → close the websocket → stop the engine.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import logging
import threading
from collections.abc import Callable, Coroutine
from typing import Annotated, Any, TypeVar

import pydantic
from pydantic_settings import SettingsConfigDict

from services.common.grpc_server import GrpcServer, ServerOptions
from services.common.proto_gen.dexmode.v1 import vla_pb2_grpc
from services.common.settings import EmptyIsNone, Settings
from services.vla_server.engine import EngineConfig, VlaEngine
from services.vla_server.openpi import OpenpiServer, get_keymap
from services.vla_server.servicer import DEFAULT_MAX_REQUEST_BYTES, VlaServicer

log = logging.getLogger(__name__)

SERVICE_NAME = "dexmode.v1.VlaService"
T = TypeVar("T")


class VlaServerConfig(Settings):
    """Everything ``dexmode serve vla`` takes: flags (keywords), ``DEXMODE_VLA_<FIELD>``, ``.env``, defaults.

    Engine fields nest with ``__`` (``DEXMODE_VLA_ENGINE__MAX_BATCH=16``); an ``engine`` given as a keyword
    replaces them all, a dict of some of its fields merges over the environment's.

    Attributes:
        preset: model preset when no checkpoint is given (seeded random weights).
        checkpoint: checkpoint directory (safetensors + JSON config); "" or None = none.
        device: ``cpu`` or ``cuda[:n]``; one engine per device.
        dtype: ``auto`` (bf16 on CUDA, fp32 on CPU), ``float32``, ``bfloat16``, ``float16``.
        host: bind address.
        port: gRPC port (0 = free port).
        metrics_port: Prometheus HTTP port, None = off.
        openpi_port: openpi websocket port, None = off.
        openpi_keymap: a name in ``openpi.KEYMAPS`` or a JSON file.
        engine: how the engine batches and what it accepts.
        token: auth token for gRPC (``Bearer``) and openpi (``Api-Key``); None (or "") = no auth.
        grace_s: seconds in-flight calls get on shutdown.
        drain_s: pause after turning NOT_SERVING so load balancers stop routing before new calls are refused.
        max_request_bytes: larger Infer requests are INVALID_ARGUMENT.
        max_connection_age_s: clients are asked to reconnect after this long, so ``dns:///`` clients re-resolve
            and replicas added later get traffic; None (or "") = never (see ``ServerOptions``).
        max_connection_age_grace_s: how long calls still open on an aged connection may go on; None = until done.
    """

    model_config = SettingsConfigDict(env_prefix="DEXMODE_VLA_", env_nested_delimiter="__")

    preset: str = "tiny"
    checkpoint: str | None = None
    device: str = "cpu"
    dtype: str = "auto"
    host: str = "0.0.0.0"
    port: int = 50051
    metrics_port: int | None = None
    openpi_port: int | None = None
    openpi_keymap: str = "aloha"
    engine: EngineConfig = pydantic.Field(default_factory=EngineConfig)
    token: Annotated[str | None, EmptyIsNone] = None
    grace_s: float = 10.0
    drain_s: float = 0.0
    max_request_bytes: int = DEFAULT_MAX_REQUEST_BYTES
    max_connection_age_s: Annotated[float | None, EmptyIsNone] = ServerOptions.max_connection_age_s
    max_connection_age_grace_s: Annotated[float | None, EmptyIsNone] = ServerOptions.max_connection_age_grace_s


class VlaServer:
    """Owns the gRPC server, the engine and the openpi endpoint, and their lifecycle.

    Args:
        config: what to serve and where.
        engine: an engine already built (tests, benchmarks); None loads one from ``config`` after
            the port is open, so probes see NOT_SERVING while the model loads.
        loader: how to build the engine when none is given (default: :meth:`VlaEngine.load` from ``config``).
    """

    def __init__(
        self, config: VlaServerConfig, engine: VlaEngine | None = None, loader: Callable[[], VlaEngine] | None = None
    ) -> None:
        self.config = config
        self.engine = engine
        self._loader = loader or self._load
        self.grpc: GrpcServer | None = None  # built in start(): grpc.aio binds to the running loop
        self.servicer = VlaServicer(_NotLoaded(), max_request_bytes=config.max_request_bytes)  # type: ignore[arg-type]
        self.openpi: OpenpiServer | None = None
        self.port = 0
        self._stopped = asyncio.Event()
        self._stop_task: asyncio.Task[None] | None = None

    async def start(self) -> int:
        """Open the port (NOT_SERVING), load and warm the model, then turn SERVING; returns the gRPC port."""
        c = self.config
        self.grpc = GrpcServer(
            ServerOptions(
                host=c.host,
                port=c.port,
                token=c.token,
                max_message_bytes=max(64 << 20, 2 * c.max_request_bytes),
                grace_s=c.grace_s,
                drain_s=c.drain_s,
                metrics_port=c.metrics_port,
                max_connection_age_s=c.max_connection_age_s,
                max_connection_age_grace_s=c.max_connection_age_grace_s,
            )
        )
        vla_pb2_grpc.add_VlaServiceServicer_to_server(self.servicer, self.grpc.server)
        self.port = await self.grpc.start([SERVICE_NAME])
        try:
            if self.engine is None:
                self.engine = await asyncio.get_running_loop().run_in_executor(None, self._loader)
            await self.engine.start()
            self.servicer.engine = self.engine
            if self.config.openpi_port is not None:
                self.openpi = OpenpiServer(
                    self.engine,
                    host=self.config.host,
                    port=self.config.openpi_port,
                    keymap=get_keymap(self.config.openpi_keymap),
                    token=self.config.token,
                )
                await self.openpi.start()
        except BaseException:
            await self.stop(0)  # a model that fails to load must not leave the port open
            raise
        await self.grpc.set_serving()
        log.info(
            "vla server SERVING",
            extra={
                "port": self.port,
                "openpi_port": self.openpi.port if self.openpi else None,
                "metrics_port": self.grpc.metrics_port,
                "checkpoint_id": self.engine.checkpoint_id,
                "device": str(self.engine.device),
                "max_batch": self.engine.config.max_batch,
            },
        )
        return self.port

    def _load(self) -> VlaEngine:
        c = self.config
        return VlaEngine.load(c.preset, c.checkpoint or None, device=c.device, dtype=c.dtype, config=c.engine)

    async def stop(self, grace_s: float | None = None) -> None:
        """NOT_SERVING → drain → stop gRPC → close the websocket → stop the engine (idempotent)."""
        if self._stop_task is None:
            self._stop_task = asyncio.ensure_future(self._stop(grace_s))
        await asyncio.shield(self._stop_task)

    async def _stop(self, grace_s: float | None) -> None:
        if self.engine is not None:
            self.engine.ready = False  # /healthz answers 503 from now on
        if self.grpc is not None:
            await self.grpc.shutdown(grace_s)
        self.servicer.close()
        if self.openpi is not None:
            await self.openpi.stop()
        if self.engine is not None:
            await self.engine.stop()
        self._stopped.set()
        log.info("vla server stopped")

    async def serve_forever(self) -> None:
        """Start, stop on SIGTERM/SIGINT, return when fully stopped."""
        await self.start()
        assert self.grpc is not None
        self.grpc.install_signal_handlers(self.stop)
        await self._stopped.wait()


class _NotLoaded:
    """Stands in for the engine until the model is warm; every call is UNAVAILABLE."""

    ready = False

    def __getattr__(self, name: str) -> Any:
        from services.common.errors import UnavailableError

        raise UnavailableError("the model is still loading; wait for health SERVING")


class ServerThread:
    """Runs a :class:`VlaServer` on its own event loop in a background thread (tests, benchmarks, notebooks).

    with ServerThread(VlaServer(VlaServerConfig(port=0), engine)) as srv:
        VlaClient(f"127.0.0.1:{srv.port}").infer(obs)
    """

    def __init__(self, server: VlaServer) -> None:
        self.server = server
        self.loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self.loop.run_forever, name="vla-server-loop", daemon=True)
        self._started: concurrent.futures.Future[int] | None = None

    @property
    def port(self) -> int:
        return self.server.port

    def call(self, coro: Coroutine[Any, Any, T], timeout: float | None = 60.0) -> T:
        """Run ``coro`` on the server's loop and wait for its result."""
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def submit(self, coro: Coroutine[Any, Any, T]) -> concurrent.futures.Future[T]:
        return asyncio.run_coroutine_threadsafe(coro, self.loop)

    def start(self, timeout: float = 120.0, wait: bool = True) -> ServerThread:
        """Start the loop and the server; ``wait=False`` returns at once (watch ``port`` and health)."""
        self._thread.start()
        self._started = self.submit(self.server.start())
        if wait:
            self._started.result(timeout)
        return self

    def stop(self, grace_s: float | None = 5.0) -> None:
        if self.loop.is_running():
            self.call(self.server.stop(grace_s))
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(10)

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

"""Wire one gateway process: backend + core + REST (uvicorn) + Teleop gRPC, with a clean shutdown."""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from services.robot_gateway.backends import BackendOptions, make_backend
from services.robot_gateway.config import EpisodeSpec, GatewayConfig
from services.robot_gateway.core import GatewayCore

log = logging.getLogger(__name__)
SWITCH_INTERVAL_S = 0.001


@dataclass
class Gateway:
    """A built gateway: the core plus the resources that need closing."""

    core: GatewayCore
    closers: list[Callable[[], None]] = field(default_factory=list)

    def close(self) -> None:
        self.core.shutdown()
        for close in reversed(self.closers):
            try:
                close()
            except Exception as exc:  # shutting down: report and keep closing the rest
                log.warning("close: %s", exc)


def build_gateway(
    cfg: GatewayConfig,
    options: BackendOptions | None = None,
    *,
    vla: bool = True,
    copilot: bool = True,
    log_to_redis: bool = True,
) -> Gateway:
    """Build the backend (with ``options``, default its env and defaults), the server clients and the episode-log
    sink from ``cfg``; connect the backend."""
    from services.robot_gateway.clients import copilot_opener, vla_infer_factory

    backend = make_backend(cfg.backend, options, control_hz=cfg.control_hz)
    closers: list[Callable[[], None]] = []
    make_infer = open_copilot = copilot_hz = None
    if vla and cfg.vla_target:
        make_infer, close = vla_infer_factory(cfg)
        closers.append(close)
    if copilot and cfg.copilot_target:
        open_copilot, copilot_hz, close = copilot_opener(cfg)
        closers.append(close)
    sink_factory = None
    if log_to_redis:
        from services.common.redis_conn import ensure_redis
        from services.robot_gateway.eplog import RedisSink

        url = cfg.redis_url or ensure_redis()

        def sink_factory(eid: str, spec: EpisodeSpec) -> RedisSink:
            return RedisSink(url, eid, spec, robot_id=cfg.robot_id)

    core = GatewayCore(cfg, backend, sink_factory, make_infer, open_copilot, copilot_hz)
    core.start()
    return Gateway(core, closers)


def serve(
    cfg: GatewayConfig,
    host: str,
    port: int,
    grpc_port: int,
    grace_s: float = 5.0,
    options: BackendOptions | None = None,
) -> None:
    """Serve REST on ``port`` and Teleop gRPC on ``grpc_port`` until SIGINT/SIGTERM, then stop cleanly."""
    import uvicorn

    from services.robot_gateway.api import create_app
    from services.robot_gateway.grpc_teleop import start_grpc

    # a busy background thread (log drain, HTTP) must not hold the GIL for 5 ms while a tick waits
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    # uvicorn restores the previous handlers and re-raises the signal it caught: make that a clean exit
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, _exit_cleanly)
    gw = teleop = None
    try:
        gw = build_gateway(cfg, options)
        teleop = start_grpc(gw.core, grpc_port, host, token=cfg.token, grace_s=grace_s)
        log.info("robot gateway %s: REST :%d, gRPC :%d, backend %s", cfg.robot_id, port, teleop.port, cfg.backend)
        json_logs = os.environ.get("DEXMODE_LOG_FORMAT", "") == "json"
        log_config = None if json_logs else uvicorn.config.LOGGING_CONFIG  # None: uvicorn's lines as our JSON too
        uvicorn.run(create_app(gw.core, cfg.token), host=host, port=port, log_level="warning", access_log=False,
                    log_config=log_config)  # fmt: skip
    except SystemExit:
        pass
    finally:  # NOT_SERVING, stop the episode (its last tick logged), disconnect, then stop gRPC with grace
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        watchdog = threading.Timer(grace_s + 15.0, _force_exit)  # a stuck shutdown must not outlive its owner
        watchdog.daemon = True
        watchdog.start()
        if teleop is not None:
            teleop.set_serving(False)
        if gw is not None:
            gw.close()
        if teleop is not None:
            teleop.stop(grace_s)
        log.info("robot gateway stopped at %s", time.strftime("%H:%M:%S"))


def _exit_cleanly(signum: int, frame: object) -> None:
    raise SystemExit(0)


def _force_exit() -> None:
    log.error("shutdown took too long; exiting now")
    os._exit(2)

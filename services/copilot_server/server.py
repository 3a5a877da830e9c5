"""The copilot server process: load the shipped skills, serve ``CopilotService`` with the shared plumbing.

    asyncio.run(serve(ServeOptions(port=50061)))

Health turns SERVING only after every skill has been loaded and stepped once (warm); SIGTERM turns it
NOT_SERVING, lets open calls finish, then stops with the grace period (``services/common/grpc_server/``).
"""

from __future__ import annotations

import asyncio
import logging
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import pydantic
from pydantic_settings import NoDecode, SettingsConfigDict

from services.common.grpc_server import GrpcServer, ServerOptions
from services.common.proto_gen.dexmode.v1 import copilot_pb2_grpc
from services.common.settings import EmptyIsNone, Settings
from services.common.types import HandObservation
from services.copilot_server.engine import CopilotEngine
from services.copilot_server.servicer import CopilotServicer

SERVICE_NAME = "dexmode.v1.CopilotService"
log = logging.getLogger(__name__)


class ServeOptions(Settings):
    """Copilot server settings: flags (keywords), ``DEXMODE_COPILOT_<FIELD>``, ``.env``, defaults.

    Attributes:
        host: bind address.
        port: gRPC port (0 = free port).
        token: bearer token the server requires; None (or "") = no auth.
        metrics_port: Prometheus HTTP port, None = off.
        grace_s: seconds open calls get on SIGTERM.
        checkpoints: checkpoint root; None = the shipped ones.
        skills: the skills to serve (``DEXMODE_COPILOT_SKILLS=rotate,hold``); None (or empty) = all of them.
        max_connection_age_s: clients are asked to reconnect after this long, so ``dns:///`` clients re-resolve
            and replicas added later get new streams; None (or "") = never (see ``ServerOptions``).
        max_connection_age_grace_s: how long streams still open on an aged connection may go on; None (the
            default) = until they end, so an engaged hand's ``Control`` stream is never cut.
    """

    model_config = SettingsConfigDict(env_prefix="DEXMODE_COPILOT_")

    host: str = "0.0.0.0"
    port: int = 50061
    token: Annotated[str | None, EmptyIsNone] = None
    metrics_port: int | None = None
    grace_s: float = 5.0
    checkpoints: Path | None = None
    skills: Annotated[tuple[str, ...] | None, NoDecode] = None
    max_connection_age_s: Annotated[float | None, EmptyIsNone] = ServerOptions.max_connection_age_s
    max_connection_age_grace_s: Annotated[float | None, EmptyIsNone] = ServerOptions.max_connection_age_grace_s

    @pydantic.field_validator("skills", mode="before")
    @classmethod
    def _comma_list(cls, value: Any) -> Any:
        if isinstance(value, str):  # a flag or DEXMODE_COPILOT_SKILLS=rotate,hold
            value = tuple(x.strip() for x in value.split(",") if x.strip())
        return value or None


def warm_up(engine: CopilotEngine) -> None:
    """One Act per skill so the first real call pays no lazy-initialisation cost."""
    for skill in engine.skills.values():
        zeros = np.zeros(skill.config.obs.hand_dof, dtype=np.float32)
        obs = HandObservation(
            side="right",
            joint_pos=zeros,
            prev_target=zeros,
            tactile=np.zeros(skill.config.obs.tactile_dim, dtype=np.float32),
            skill=skill.config.skill,
            axis=skill.config.axes[0],
        )
        engine.act(obs)


async def build(options: ServeOptions, engine: CopilotEngine | None = None) -> GrpcServer:
    """Create, start and mark SERVING a copilot server; returns it (``.port`` is the bound port)."""
    import torch

    torch.set_num_threads(1)  # an MLP step is ~0.1 ms; intra-op threads only add jitter
    engine = engine or CopilotEngine.from_checkpoints(options.checkpoints, list(options.skills or []) or None)
    warm_up(engine)
    server = GrpcServer(
        ServerOptions(
            host=options.host,
            port=options.port,
            token=options.token,
            grace_s=options.grace_s,
            metrics_port=options.metrics_port,
            max_connection_age_s=options.max_connection_age_s,
            max_connection_age_grace_s=options.max_connection_age_grace_s,
        )
    )
    copilot_pb2_grpc.add_CopilotServiceServicer_to_server(CopilotServicer(engine), server.server)
    await server.start([SERVICE_NAME])
    await server.set_serving()
    log.info("copilot server serving", extra={"port": server.port, "skills": sorted(engine.skills)})
    return server


async def serve(options: ServeOptions) -> None:
    """Run until SIGTERM/SIGINT."""
    server = await build(options)
    server.install_signal_handlers()
    await server.wait_for_termination()


@contextmanager
def serve_locally(checkpoints: Path | None = None, token: str | None = None) -> Iterator[str]:
    """A copilot server on a free loopback port, on its own event-loop thread, for in-process tools and tests (the
    on-robot evaluation, the peeling expert); yields its ``HOST:PORT`` and shuts it down afterwards."""
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True, name="copilot-server")
    thread.start()
    options = ServeOptions(host="127.0.0.1", port=0, checkpoints=checkpoints, token=token, grace_s=1.0)
    try:
        server = asyncio.run_coroutine_threadsafe(build(options), loop).result(60)
    except BaseException:
        loop.call_soon_threadsafe(loop.stop)
        raise
    try:
        yield f"127.0.0.1:{server.port}"
    finally:
        asyncio.run_coroutine_threadsafe(server.shutdown(0.5), loop).result(10)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)

"""The copilot server process: load the shipped skills, serve ``CopilotService`` with the shared plumbing.

    asyncio.run(serve(ServeOptions(port=50061)))

Health turns SERVING only after every skill has been loaded and stepped once (warm); SIGTERM turns it
NOT_SERVING, lets open calls finish, then stops with the grace period (``services/common/grpc_server/``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.common.grpc_server import GrpcServer, ServerOptions
from services.common.proto_gen.dexmode.v1 import copilot_pb2_grpc
from services.common.types import HandObservation
from services.copilot_server.engine import CopilotEngine
from services.copilot_server.servicer import CopilotServicer

SERVICE_NAME = "dexmode.v1.CopilotService"
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ServeOptions:
    """Copilot server settings; ``checkpoints`` None = the shipped ones, ``skills`` None = all of them."""

    host: str = "0.0.0.0"
    port: int = 50061
    token: str | None = None
    metrics_port: int | None = None
    grace_s: float = 5.0
    checkpoints: Path | None = None
    skills: tuple[str, ...] | None = None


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

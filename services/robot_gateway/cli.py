"""``dexmode serve robot``: the robot gateway (REST episodes, Teleop gRPC, the control loop).

Only typer and the standard library are imported at module level; the rest loads in the command.
Every option also reads an environment variable (see ``services/robot_gateway/README.md``).
"""

from __future__ import annotations

import logging
import os
from typing import Annotated

import typer

app = typer.Typer(help="Run the robot gateway (control loop, REST, Teleop gRPC).", no_args_is_help=False)


def _opt(help: str, env: str | None = None) -> typer.models.OptionInfo:
    """An option that also reads ``DEXMODE_ROBOT_<env>``."""
    return typer.Option(help=help, envvar=f"DEXMODE_ROBOT_{env}" if env else None)


@app.command("serve")
def serve(
    backend: Annotated[str | None, _opt("Backend: mujoco | hardware | null (default mujoco).", "BACKEND")] = None,
    scene: Annotated[str | None, _opt("Sim scene (mujoco, reference driver; default tabletop).", "SCENE")] = None,
    port: Annotated[int, _opt("REST port.", "PORT")] = 8080,
    grpc_port: Annotated[int, _opt("Teleop gRPC port.", "GRPC_PORT")] = 50071,
    host: Annotated[str, _opt("Bind address.", "HOST")] = "0.0.0.0",
    vla_target: Annotated[str | None, _opt("VLA gRPC target ('' = none).", "VLA_TARGET")] = None,
    copilot_target: Annotated[str | None, _opt("Copilot gRPC target ('' = none).", "COPILOT_TARGET")] = None,
    redis_url: Annotated[str, _opt("Episode log Redis (unset: $REDIS_URL, else the embedded store).")] = "",
    clock: Annotated[str | None, _opt("null/mujoco clock: realtime | lockstep (default realtime).", "CLOCK")] = None,
    control_hz: Annotated[float | None, _opt("Control rate (Hz; default 50).", "CONTROL_HZ")] = None,
    robot_id: Annotated[str | None, _opt("Robot name (metrics, logs).", "ROBOT_ID")] = None,
    driver_address: Annotated[
        str | None, _opt("hardware: driver socket unix:/path | tcp:host:port.", "DRIVER_ADDRESS")
    ] = None,
    driver_spawn: Annotated[
        str | None, _opt("hardware: spawn the reference driver (mujoco | null).", "DRIVER_SPAWN")
    ] = None,
    log_level: Annotated[str, _opt("Log level.", "LOG_LEVEL")] = "info",
) -> None:
    """Serve one robot: REST /v1 episodes on --port, Teleop gRPC on --grpc-port; SIGTERM stops cleanly.

    Settings not given as flags come from ``DEXMODE_ROBOT_*`` (a backend's own from ``DEXMODE_ROBOT_<BACKEND>_*``)
    and ``.env``.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering unless told otherwise
    if os.environ.get("DEXMODE_LOG_FORMAT") == "json":  # the same JSON lines as every DexMoDE service
        from services.common.grpc_server.json_logging import configure_json_logging

        configure_json_logging("robot_gateway", log_level)
    else:
        fmt = "%(asctime)s robot_gateway %(levelname)s %(name)s: %(message)s"
        logging.basicConfig(level=log_level.upper(), format=fmt)
    from services.common.errors import DexmodeError
    from services.robot_gateway.backends import backend_options
    from services.robot_gateway.config import GatewayConfig
    from services.robot_gateway.server import serve as run

    try:
        cfg = GatewayConfig.load(
            robot_id=robot_id, backend=backend, control_hz=control_hz, vla_target=vla_target,
            copilot_target=copilot_target, redis_url=redis_url or os.environ.get("REDIS_URL", ""),
        )  # fmt: skip
        opts = backend_options(cfg.backend, scene=scene, clock=clock, address=driver_address, spawn=driver_spawn)
        run(cfg, host, port, grpc_port, options=opts)
    except DexmodeError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(1) from None

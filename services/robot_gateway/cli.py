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
    backend: Annotated[str, _opt("Backend: mujoco | hardware | null.", "BACKEND")] = "mujoco",
    scene: Annotated[str, _opt("Sim scene (mujoco, reference driver).", "SCENE")] = "tabletop",
    port: Annotated[int, _opt("REST port.", "PORT")] = 8080,
    grpc_port: Annotated[int, _opt("Teleop gRPC port.", "GRPC_PORT")] = 50071,
    host: Annotated[str, _opt("Bind address.", "HOST")] = "0.0.0.0",
    vla_target: Annotated[str, _opt("VLA gRPC target ('' = none).", "VLA_TARGET")] = "dns:///127.0.0.1:50051",
    copilot_target: Annotated[
        str, _opt("Copilot gRPC target ('' = none).", "COPILOT_TARGET")
    ] = "dns:///127.0.0.1:50061",
    redis_url: Annotated[str, _opt("Episode log Redis (unset: $REDIS_URL, else embedded).")] = "",
    clock: Annotated[str, _opt("mujoco clock: realtime | lockstep.", "CLOCK")] = "realtime",
    control_hz: Annotated[float, _opt("Control rate (Hz).", "CONTROL_HZ")] = 50.0,
    robot_id: Annotated[str, _opt("Robot name (metrics, logs).", "ROBOT_ID")] = "robot0",
    driver_address: Annotated[str, _opt("hardware: driver socket unix:/path | tcp:host:port.", "DRIVER_ADDRESS")] = "",
    driver_spawn: Annotated[str, _opt("hardware: spawn the reference driver (mujoco | null).", "DRIVER_SPAWN")] = "",
    log_level: Annotated[str, _opt("Log level.", "LOG_LEVEL")] = "info",
) -> None:
    """Serve one robot: REST /v1 episodes on --port, Teleop gRPC on --grpc-port; SIGTERM stops cleanly."""
    os.environ.setdefault("MUJOCO_GL", "egl")  # headless offscreen rendering unless told otherwise
    logging.basicConfig(level=log_level.upper(), format="%(asctime)s robot_gateway %(levelname)s %(name)s: %(message)s")
    from services.common.errors import DexmodeError
    from services.robot_gateway.config import GatewayConfig
    from services.robot_gateway.server import serve as run

    try:
        cfg = GatewayConfig.from_env(
            robot_id=robot_id, backend=backend, scene=scene, clock=clock, control_hz=control_hz,
            vla_target=vla_target, copilot_target=copilot_target, driver_address=driver_address,
            driver_spawn=driver_spawn, redis_url=redis_url or os.environ.get("REDIS_URL", ""),
        )  # fmt: skip
        run(cfg, host, port, grpc_port)
    except DexmodeError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(1) from None

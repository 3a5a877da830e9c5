"""``dexmode serve teleop``: the teleop gateway (device WebSocket and gRPC, the VR view, the robot link).

Only typer and the standard library are imported at module level; the rest loads in the command. Every option
also reads ``DEXMODE_TELEOP_<NAME>`` (see ``services/teleop_gateway/README.md``).
"""

from __future__ import annotations

import logging
import os
import signal
from typing import Annotated

import typer

app = typer.Typer(help="Run the teleop gateway (operator devices in, feedback and the VR view out).")


@app.command("serve")
def serve(
    port: Annotated[int | None, typer.Option(help="HTTP port: device WebSocket, VR view, probes.")] = None,
    grpc_port: Annotated[int | None, typer.Option(help="Device gRPC port (0: a free one).")] = None,
    host: Annotated[str | None, typer.Option(help="Bind address.")] = None,
    robot_url: Annotated[str | None, typer.Option(help="The robot gateway's REST URL.")] = None,
    robot_grpc: Annotated[str | None, typer.Option(help="The robot gateway's Teleop gRPC HOST:PORT.")] = None,
    log_level: Annotated[str, typer.Option(help="Log level.")] = "info",
) -> None:
    """Serve one operator station's devices to one robot gateway until SIGINT/SIGTERM."""
    json_logs = os.environ.get("DEXMODE_LOG_FORMAT") == "json"
    if json_logs:  # the same JSON lines as every DexMoDE service
        from services.common.grpc_server.json_logging import configure_json_logging

        configure_json_logging("teleop_gateway", log_level)
    else:
        fmt = "%(asctime)s teleop_gateway %(levelname)s %(name)s: %(message)s"
        logging.basicConfig(level=log_level.upper(), format=fmt)
    import uvicorn

    from services.common.errors import DexmodeError
    from services.teleop_gateway.app import create_app
    from services.teleop_gateway.config import TeleopConfig

    try:
        cfg = TeleopConfig.load(port=port, grpc_port=grpc_port, host=host, robot_url=robot_url, robot_grpc=robot_grpc)
    except DexmodeError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(1) from None
    # uvicorn restores the previous handlers and re-raises the signal it caught: make that a clean exit
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, _exit_cleanly)
    log_config = None if json_logs else uvicorn.config.LOGGING_CONFIG  # None: uvicorn's records go to our handler
    uvicorn.run(
        create_app(cfg), host=cfg.host, port=cfg.port, log_level="warning", access_log=False, log_config=log_config
    )


def _exit_cleanly(signum: int, frame: object) -> None:
    raise SystemExit(0)

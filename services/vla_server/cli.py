"""``dexmode serve vla`` (the server) and ``dexmode vla ping|metadata`` (client tools).

Only typer and the standard library are imported here; everything heavy loads inside a command.
"""

from __future__ import annotations

import json
import os
import sys
import time
from enum import StrEnum
from typing import Annotated

import typer

app = typer.Typer(help="Serve MoDE-VLA over gRPC (and optionally openpi's websocket).", no_args_is_help=False)
ping_app = typer.Typer(help="VLA client tools: ping, metadata.", no_args_is_help=True)


class Device(StrEnum):
    cpu = "cpu"
    cuda = "cuda"


class Dtype(StrEnum):
    auto = "auto"
    float32 = "float32"
    bfloat16 = "bfloat16"
    float16 = "float16"


class Resize(StrEnum):
    exact = "exact"
    pad = "pad"


def _setup_logging(level: str) -> None:
    if os.environ.get("DEXMODE_LOG_FORMAT", "json") == "json":
        from services.common.grpc_server import configure_json_logging

        configure_json_logging("vla_server", level)
    else:
        import logging

        logging.basicConfig(level=level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")


@app.command("serve")
def serve(
    preset: Annotated[str | None, typer.Option(help="Preset without --checkpoint (paper, small, mini, tiny).")] = None,
    checkpoint: Annotated[str | None, typer.Option(help="Checkpoint directory (safetensors + config.json).")] = None,
    port: Annotated[int | None, typer.Option(help="gRPC port (default 50051).")] = None,
    host: Annotated[str | None, typer.Option(help="Bind address (default 0.0.0.0).")] = None,
    device: Annotated[Device | None, typer.Option(help="One engine per device (default cpu).")] = None,
    dtype: Annotated[Dtype | None, typer.Option(help="auto (default): bfloat16 on CUDA, float32 on CPU.")] = None,
    metrics_port: Annotated[int | None, typer.Option(help="Prometheus /metrics HTTP port (off when unset).")] = None,
    openpi_port: Annotated[int | None, typer.Option(help="openpi-compatible websocket port (off when unset).")] = None,
    openpi_keymap: Annotated[str | None, typer.Option(help="openpi key map: aloha, dexmode, or a .json file.")] = None,
    max_batch: Annotated[int | None, typer.Option(help="Most requests per model call (1 = no batching; 8).")] = None,
    max_queue_delay_ms: Annotated[float | None, typer.Option(help="Longest a batch waits for more (2.0 ms).")] = None,
    resize: Annotated[Resize | None, typer.Option(help="exact (default): reject non-224² frames; pad: resize.")] = None,
    compile: Annotated[
        bool | None, typer.Option("--compile/--no-compile", help="torch.compile the denoising step (off).")
    ] = None,
    cuda_graphs: Annotated[
        bool | None, typer.Option("--cuda-graphs/--no-cuda-graphs", help="Replay chunks as CUDA graphs (off; CUDA).")
    ] = None,
    threads: Annotated[int, typer.Option(help="torch intra-op threads (0 = torch default).")] = 0,
    grace: Annotated[float | None, typer.Option(help="Seconds in-flight calls get on shutdown (default 10).")] = None,
    log_level: Annotated[str, typer.Option(help="Log level.")] = "info",
) -> None:
    """Serve MoDE-VLA: health SERVING once the model is warm; SIGTERM drains, then stops.

    Settings not given as flags come from ``DEXMODE_VLA_<FIELD>`` (``DEXMODE_VLA_ENGINE__MAX_BATCH`` for the
    engine's), then ``.env``. The auth token, when wanted, comes from $DEXMODE_VLA_TOKEN (gRPC 'authorization:
    Bearer', openpi 'Api-Key').
    """
    _setup_logging(log_level)
    import asyncio

    import torch

    from services.common.errors import DexmodeError
    from services.vla_server.server import VlaServer, VlaServerConfig

    if threads > 0:
        torch.set_num_threads(threads)
    engine = {
        "max_batch": max_batch,
        "max_queue_delay_ms": max_queue_delay_ms,
        "resize": resize and resize.value,
        "compile": compile,
        "cuda_graphs": cuda_graphs,
    }
    try:
        config = VlaServerConfig.load(
            preset=preset,
            checkpoint=checkpoint,
            device=device and device.value,
            dtype=dtype and dtype.value,
            host=host,
            port=port,
            metrics_port=metrics_port,
            openpi_port=openpi_port,
            openpi_keymap=openpi_keymap,
            engine={k: v for k, v in engine.items() if v is not None} or None,  # merges over DEXMODE_VLA_ENGINE__*
            grace_s=grace,
        )
        asyncio.run(VlaServer(config).serve_forever())
    except (DexmodeError, OSError, ValueError) as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(1) from None


@ping_app.command("ping")
def ping(
    target: Annotated[str, typer.Option(help="HOST:PORT or dns:///HOST:PORT.")] = "127.0.0.1:50051",
    timeout: Annotated[float, typer.Option(help="Deadline in seconds.")] = 10.0,
    seed: Annotated[int, typer.Option(help="Noise seed.")] = 0,
    jpeg: Annotated[bool, typer.Option("--jpeg", help="Send JPEG frames instead of raw RGB8.")] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
) -> None:
    """One real Infer with a synthetic observation; prints shape, round trip and server time."""
    import grpc

    from services.common.clients.vla import VlaClient
    from services.common.vla_values import synthetic_observation

    obs = synthetic_observation(seed)
    with VlaClient(target, timeout=timeout, image_encoding="jpeg" if jpeg else "raw") as client:
        try:
            t0 = time.perf_counter()
            chunk = client.infer(obs, seed=seed)
            rtt_ms = 1e3 * (time.perf_counter() - t0)
        except grpc.RpcError as err:
            typer.secho(f"error: {err.code().name}: {err.details()}", fg=typer.colors.RED, err=True)  # type: ignore[attr-defined]
            raise typer.Exit(1) from None
    out = {
        "target": client.target,
        "shape": list(chunk.actions.shape),
        "dtype": str(chunk.actions.dtype),
        "rtt_ms": round(rtt_ms, 3),
        "server_ms": round(chunk.server_ms, 3),
        "checkpoint_id": chunk.checkpoint_id,
    }
    if as_json:
        typer.echo(json.dumps(out))
    else:
        typer.echo(" ".join(f"{k}={v}" for k, v in out.items()))


@ping_app.command("metadata")
def metadata(
    target: Annotated[str, typer.Option(help="HOST:PORT or dns:///HOST:PORT.")] = "127.0.0.1:50051",
    timeout: Annotated[float, typer.Option(help="Deadline in seconds.")] = 5.0,
) -> None:
    """Print the server's GetMetadata as JSON."""
    import dataclasses

    import grpc

    from services.common.clients.vla import VlaClient

    with VlaClient(target, timeout=timeout) as client:
        try:
            md = client.metadata()
        except grpc.RpcError as err:
            typer.secho(f"error: {err.code().name}: {err.details()}", fg=typer.colors.RED, err=True)  # type: ignore[attr-defined]
            raise typer.Exit(1) from None
    d = dataclasses.asdict(md)
    d["ablations"] = dict(md.ablations)
    json.dump(d, sys.stdout, indent=2)
    typer.echo()


if __name__ == "__main__":
    app()

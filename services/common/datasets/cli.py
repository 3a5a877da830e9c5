"""``dexmode dataset export``: logged episodes -> a LeRobotDataset v3.0 directory."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(
    pretty_exceptions_show_locals=False, help="Build datasets from the episode log.", no_args_is_help=True
)


@app.command("export")
def export(
    out: Annotated[Path, typer.Option("--out", help="Dataset directory (created, or appended to).")],
    episodes: Annotated[
        list[str] | None,
        typer.Option("--episodes", help="Episode ids (repeat, or comma-separated); default: every complete episode."),
    ] = None,
    task: Annotated[str | None, typer.Option("--task", help="Only episodes of this task name.")] = None,
    unexported: Annotated[bool, typer.Option("--unexported", help="Only episodes never exported.")] = False,
    redis_url: Annotated[
        str | None,
        typer.Option("--redis-url", help="Redis URL (default: $REDIS_URL, else the embedded store; see README)."),
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
) -> None:
    """Export episodes to a LeRobotDataset v3.0 (parquet, mp4 per camera, meta); resumable and idempotent.

    Unknown, still-recording and camera-less episodes are skipped, each named on stderr; exit 1 when none is left.
    """
    from services.common.datasets import export_dataset
    from services.common.errors import DexmodeError
    from services.common.store import open_store

    try:
        with open_store(redis_url) as url:
            ids = [i for value in episodes or [] for i in value.split(",") if i]
            result = export_dataset(url, out, ids, task=task, unexported=unexported)
    except (DexmodeError, OSError) as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(1) from None
    for eid, reason in result.skipped.items():
        typer.secho(f"skipped {eid}: {reason}", fg=typer.colors.YELLOW, err=True)
    record = dataclasses.asdict(result)
    record["seconds"] = round(result.seconds, 3)
    if as_json:
        typer.echo(json.dumps(record, indent=2))
        return
    typer.echo(
        f"{out}: +{len(result.added)} episodes ({result.frames_written} frames written), "
        f"{len(result.already)} already in, {len(result.skipped)} skipped; "
        f"now {result.total_episodes} episodes, {result.total_frames} frames"
    )

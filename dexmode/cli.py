"""The `dexmode` command: the roof that wires the services together.

Sub-commands live next to the code they drive (``sim/cli.py``, ``services/*/cli.py``) and import
their heavy dependencies inside the command, so ``dexmode --help`` stays fast.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import logging
import sys
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Annotated, Any

import typer

app = typer.Typer(
    pretty_exceptions_show_locals=False,
    help="DexMoDE: MoDE-VLA + IMCopilot for bimanual dexterous manipulation.",
    no_args_is_help=True,
)
episodes_app = typer.Typer(
    pretty_exceptions_show_locals=False,
    help="Inspect and delete logged episodes (Redis Streams).",
    no_args_is_help=True,
)
health_app = typer.Typer(
    pretty_exceptions_show_locals=False, help="Health probes (used by compose healthchecks).", no_args_is_help=True
)
serve_app = typer.Typer(pretty_exceptions_show_locals=False, help="Run a service.", no_args_is_help=True)
app.add_typer(episodes_app, name="episodes")
app.add_typer(health_app, name="health")
app.add_typer(serve_app, name="serve")


def _fail(message: str) -> None:
    typer.secho(f"error: {message}", fg=typer.colors.RED, err=True)
    raise typer.Exit(1)


def _mount(parent: typer.Typer, name: str, module: str, attr: str, help: str) -> None:
    """Mount a sub-app; a Typer with a single command is mounted as that command (``serve vla``)."""
    sub = getattr(importlib.import_module(module), attr)
    commands = getattr(sub, "registered_commands", [])
    if len(commands) == 1 and not getattr(sub, "registered_groups", []):
        parent.command(name, help=commands[0].help or help, context_settings=commands[0].context_settings)(
            commands[0].callback
        )
    else:
        parent.add_typer(sub, name=name, help=help)


_MOUNTS: list[tuple[str, str, str, str, str]] = [
    # (parent, name, module, attribute, help)
    ("root", "sim", "sim.cli", "app", "The MuJoCo robot and its tasks: info, render, bench, tasks, expert."),
    ("root", "model", "services.vla_server.model.cli", "app", "MoDE-VLA model tools."),
    ("serve", "vla", "services.vla_server.cli", "app", "Serve MoDE-VLA over gRPC."),
    ("serve", "copilot", "services.copilot_server.cli", "serve_app", "Serve IMCopilot skills over gRPC."),
    ("serve", "robot", "services.robot_gateway.cli", "app", "Run the robot gateway (control loop, REST)."),
    ("serve", "teleop", "services.teleop_gateway.cli", "app", "Run the teleop gateway (devices, feedback, VR view)."),
    ("root", "vla", "services.vla_server.cli", "ping_app", "VLA client tools."),
    ("root", "copilot", "services.copilot_server.cli", "ping_app", "Copilot client tools."),
    ("train", "copilot", "services.copilot_server.cli", "train_app", "Train an IMCopilot skill."),
    ("train", "vla", "services.vla_server.training.cli", "app", "Train MoDE-VLA on a LeRobotDataset."),
    ("train", "copilot-experts", "services.copilot_server.cli", "experts_app", "Join per-object copilot runs."),
    ("eval", "copilot", "services.copilot_server.cli", "eval_app", "Evaluate IMCopilot skills."),
    ("eval", "vla", "dexmode.eval_vla", "app", "Evaluate a MoDE-VLA checkpoint on a task through the real stack."),
    ("root", "collect", "dexmode.collect", "app", "Collect demonstrations with a task's expert as the operator."),
    ("dataset", "export", "services.common.datasets.cli", "app", "Export episodes to a LeRobotDataset v3.0."),
    ("teleop", "calibrate", "services.teleop_gateway.calibrate_cli", "app", "Solve an operator's device calibration."),
    ("teleop", "record", "services.teleop_gateway.calibrate_cli", "record_app", "Record a device stream to a file."),
]
_PARENTS: dict[str, typer.Typer] = {"root": app, "serve": serve_app}


def _mount_all() -> None:
    for parent_name, name, module, attr, help in _MOUNTS:
        if parent_name not in _PARENTS:
            _PARENTS[parent_name] = typer.Typer(no_args_is_help=True)
            app.add_typer(_PARENTS[parent_name], name=parent_name, help=f"{parent_name.capitalize()} things.")
        _mount(_PARENTS[parent_name], name, module, attr, help)


@app.command()
def up(
    only: Annotated[
        list[str] | None, typer.Option("--only", help="Start only these services (and dependencies).")
    ] = None,
    log_dir: Annotated[Path, typer.Option(help="Per-service logs.")] = Path("out/logs"),
) -> None:
    """Start the services of docker-compose.yml as local processes; Ctrl-C stops them all."""
    from dexmode.launcher import Launcher, LaunchError, run_forever, stop_on_signals

    _setup_logging()
    stop = stop_on_signals()  # before the first child starts: a SIGTERM from now on stops everything cleanly
    launcher = Launcher(only=only, log_dir=log_dir)
    try:
        launcher.start(on_healthy=lambda n: typer.echo(f"[up] {n} healthy"))
    except LaunchError as exc:
        _fail(str(exc))
    typer.echo(f"[up] all healthy; REDIS_URL={launcher.redis_url}; logs in {log_dir}/ — Ctrl-C to stop")
    raise typer.Exit(run_forever(launcher, stop))


@app.command()
def demo(
    out: Annotated[Path, typer.Option(help="Where the demo writes its outputs.")] = Path("out"),
    seconds: Annotated[float, typer.Option(help="Episode length in seconds.")] = 10.0,
    synthetic: Annotated[bool, typer.Option(help="Only record a synthetic episode through the log.")] = False,
) -> None:
    """Run the main job on the embedded default (an autonomous episode) and print what it did."""
    from dexmode.demo import run_demo

    _setup_logging()
    raise typer.Exit(run_demo(out=out, seconds=seconds, mode="synthetic" if synthetic else "autonomous"))


tls_app = typer.Typer(pretty_exceptions_show_locals=False, help="TLS for every gRPC surface.", no_args_is_help=True)
app.add_typer(tls_app, name="tls")


@tls_app.command("init")
def tls_init(
    directory: Annotated[Path, typer.Argument(help="Where ca.pem, cert.pem and key.pem go (DEXMODE_TLS_DIR).")],
    host: Annotated[
        list[str] | None, typer.Option("--host", help="Names the server certificate is valid for (repeat).")
    ] = None,
    days: Annotated[int, typer.Option(help="Validity in days.")] = 365,
) -> None:
    """Make a private CA and one server certificate; then set DEXMODE_TLS_DIR to the directory everywhere."""
    from services.common.tls import DEFAULT_HOSTS, make_pki

    if directory.exists() and any((directory / n).exists() for n in ("ca.pem", "cert.pem", "key.pem")):
        _fail(f"{directory} already holds TLS files; remove them or pick another directory")
    out = make_pki(directory, tuple(host) if host else DEFAULT_HOSTS, days)
    typer.echo(f"wrote {out}/ca.pem, cert.pem, key.pem; export DEXMODE_TLS_DIR={out.resolve()}")


@health_app.command("grpc")
def health_grpc(target: str, timeout: float = 2.0) -> None:
    """Exit 0 when grpc.health.v1 at TARGET says SERVING."""
    from dexmode.health import grpc_serving

    raise typer.Exit(0 if grpc_serving(target, timeout) else 1)


@health_app.command("http")
def health_http(url: str, timeout: float = 2.0) -> None:
    """Exit 0 when GET URL answers 2xx."""
    from dexmode.health import http_ok

    raise typer.Exit(0 if http_ok(url, timeout) else 1)


@health_app.command("redis")
def health_redis(url: str, timeout: float = 2.0) -> None:
    """Exit 0 when Redis at URL answers PING."""
    from dexmode.health import redis_ok

    raise typer.Exit(0 if redis_ok(url, timeout) else 1)


@contextlib.contextmanager
def _episode_reader(redis_url: str | None) -> Iterator[Any]:
    """A reader on the given Redis, ``REDIS_URL``, or the embedded store (started for the command if need be)."""
    from services.common.episode_log import EpisodeReader
    from services.common.store import open_store

    with open_store(redis_url) as url, EpisodeReader(url) as reader:
        yield reader


RedisOpt = Annotated[
    str | None,
    typer.Option("--redis-url", help="Redis URL (default: $REDIS_URL, else the embedded store; see README)."),
]


@episodes_app.command("list")
def episodes_list(redis_url: RedisOpt = None, as_json: Annotated[bool, typer.Option("--json")] = False) -> None:
    """List logged episodes in start order: id, task, mode, status, frames."""
    from services.common.errors import DexmodeError

    try:
        with _episode_reader(redis_url) as reader:
            rows = [(eid, reader.metadata(eid), reader.frame_count(eid)) for eid in reader.list_episodes()]
    except (DexmodeError, OSError) as exc:
        _fail(str(exc))
    if as_json:
        typer.echo(json.dumps([{**_jsonable(m), "frames": n} for _, m, n in rows], indent=2))
        return
    if not rows:
        typer.echo("no episodes")
    for eid, meta, n in rows:
        typer.echo(f"{eid}  task={meta.task}  mode={meta.mode}  status={meta.status}  frames={n}")


@episodes_app.command("show")
def episodes_show(
    episode_id: str, redis_url: RedisOpt = None, as_json: Annotated[bool, typer.Option("--json")] = False
) -> None:
    """A summary of one episode: ticks, duration, events, cameras, first/last step."""
    from services.common.errors import DexmodeError

    try:
        with _episode_reader(redis_url) as reader:
            summary, meta = reader.summary(episode_id), reader.metadata(episode_id)
    except (DexmodeError, OSError, LookupError) as exc:
        _fail(str(exc))
    record = {**_jsonable(summary), "duration_s": round(summary.duration_s, 3)}
    if as_json:
        typer.echo(json.dumps(record, indent=2))
        return
    typer.echo(f"{episode_id}  task={meta.task}  mode={meta.mode}  status={summary.status}")
    typer.echo(f"  ticks     {record['ticks']} (steps {record['first_step']}..{record['last_step']})")
    typer.echo(f"  duration  {record['duration_s']} s")
    typer.echo(f"  events    {_counts(record.get('events_by_kind', {}))}")
    typer.echo(f"  cameras   {_counts(record.get('cameras', {}))}")


def _counts(counts: Mapping[str, Any]) -> str:
    return ", ".join(f"{k}={v}" for k, v in sorted(counts.items())) or "none"


@episodes_app.command("view")
def episodes_view(
    episode_id: Annotated[str | None, typer.Argument(help="A logged episode (or use --dataset/--episode).")] = None,
    out: Annotated[Path | None, typer.Option(help="The .rrd to write (default out/view/<episode>.rrd).")] = None,
    dataset: Annotated[Path | None, typer.Option(help="An exported LeRobotDataset instead of the log.")] = None,
    episode: Annotated[int | None, typer.Option(help="The dataset's episode_index (with --dataset).")] = None,
    redis_url: RedisOpt = None,
) -> None:
    """Write an episode as a Rerun recording: every camera, joints and commands, forces, tactile, the trigger,
    hand sources and MoE routing (open it with `rerun FILE.rrd`)."""
    from services.common.errors import DexmodeError

    if (episode_id is None) == (dataset is None) or (dataset is not None and episode is None):
        _fail("give an episode id, or --dataset DIR with --episode N")
    try:
        import rerun  # noqa: F401
    except ImportError:
        _fail("the viewer needs rerun-sdk: pip install 'dexmode[viewer]'")
    from dexmode.viewer import from_dataset, from_log, write_recording

    try:
        if dataset is not None:
            assert episode is not None
            view = from_dataset(dataset, episode)
        else:
            assert episode_id is not None
            with _episode_reader(redis_url) as reader:
                view = from_log(reader, episode_id)
    except (DexmodeError, OSError, LookupError, ValueError, KeyError) as exc:
        _fail(str(exc).strip("'\""))
    path = write_recording(view, out or Path("out") / "view" / f"{view.name.replace('/', '_')}.rrd")
    typer.echo(f"wrote {path} ({len(view.step)} ticks, cameras {sorted(view.jpegs) or sorted(view.rgb)}): rerun {path}")


@episodes_app.command("delete")
def episodes_delete(episode_id: str, redis_url: RedisOpt = None) -> None:
    """Delete an episode and all its streams (explicit; nothing else removes them)."""
    from services.common.errors import DexmodeError

    try:
        with _episode_reader(redis_url) as reader:
            reader.delete(episode_id)
    except (DexmodeError, OSError, LookupError) as exc:
        _fail(str(exc))
    typer.echo(f"deleted episode {episode_id}")


def _jsonable(obj: Any) -> Any:
    import dataclasses

    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, bytes):
        return obj.decode(errors="replace")
    return obj


def _setup_logging() -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", stream=sys.stderr)


_mount_all()


def main() -> None:
    app()


if __name__ == "__main__":
    main()

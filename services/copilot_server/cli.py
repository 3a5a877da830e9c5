"""IMCopilot commands; the roof CLI mounts them (typer and stdlib only at module level):

dexmode train copilot --skill rotate --object all --steps 20000000 [--resume]
dexmode train copilot-experts --skill rotate --expert pingpong=DIR --expert tennis=DIR --expert apple=DIR
dexmode eval copilot --skill rotate --trials 30 --json
dexmode serve copilot --port 50061
dexmode copilot ping --target HOST:PORT --json
dexmode copilot skills [--target HOST:PORT]
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import typer

from services.common.skills import SKILL_NAMES, TRAINED_SKILL

train_app = typer.Typer(help="Train an IMCopilot skill (PPO teacher, then the distilled student).")
experts_app = typer.Typer(help="Join per-object IMCopilot runs into one skill behind a router.")
eval_app = typer.Typer(help="Evaluate an IMCopilot skill: the Table-I analog per object.")
serve_app = typer.Typer(help="Serve the IMCopilot skills over gRPC (dexmode.v1.CopilotService).")
ping_app = typer.Typer(help="Talk to a running copilot server.", no_args_is_help=True)


@train_app.command("copilot")
def train(
    skill: str = typer.Option(TRAINED_SKILL, help=" | ".join(SKILL_NAMES)),
    object_: str = typer.Option("all", "--object", help="pingpong | tennis | apple | all (one policy across them)"),
    steps: int = typer.Option(20_000_000, help="teacher env-steps (PPO)"),
    student_steps: int = typer.Option(2_000_000, help="student env-steps (distillation); 0 skips the student"),
    phase: str = typer.Option(
        "both", help="teacher | student | both | student-rl (PPO fine-tuning of the student in --init-from DIR)"
    ),
    resume: bool = typer.Option(False, "--resume/--fresh", help="continue from the run's last checkpoint"),
    num_envs: int = typer.Option(256, help="parallel environments"),
    threads: int = typer.Option(2, help="env worker threads"),
    seed: int = typer.Option(0),
    run_dir: Path = typer.Option(None, help="where metrics and resume state go (default out/runs/copilot/<skill>)"),
    init_from: Path = typer.Option(
        None, help="warm-start the teacher from an exported teacher.safetensors (or a skill dir holding one)"
    ),
    out: Path = typer.Option(
        None, help="checkpoint root to export into (default: out/copilot/checkpoints; the shipped root only if given)"
    ),
    student_train_head: bool = typer.Option(
        False, "--student-train-head", help="distillation also trains the copied action head (behaviour cloning)"
    ),
    presets: str = typer.Option(
        "", help="env presets replacing the skill's, comma-separated; a repeated one gets more envs"
    ),
    lr: float = typer.Option(None, help="PPO learning rate (default 5e-4; 1e-4 for student-rl)"),
    init_std: float = typer.Option(None, help="initial action noise std (default 0.4; 0.15 for student-rl)"),
) -> None:
    """Train ``skill``; writes CSV + TensorBoard metrics (each reward term) and the shipped checkpoint."""
    from services.copilot_server.training.student import StudentConfig
    from services.copilot_server.training.teacher import TeacherConfig
    from services.copilot_server.training.train import TrainOptions, run

    if phase not in ("teacher", "student", "both", "student-rl"):
        raise typer.BadParameter(f"unknown phase {phase!r}", param_hint="--phase")
    rl = phase == "student-rl"
    teacher_cfg = TeacherConfig(
        student_actor=rl,
        learning_rate=lr if lr is not None else (1e-4 if rl else 5e-4),
        init_std=init_std if init_std is not None else (0.15 if rl else 0.4),
    )

    opts = TrainOptions(
        skill=skill,
        objects=object_,
        teacher_steps=steps,
        student_steps=student_steps,
        phase=phase,
        resume=resume,
        num_envs=num_envs,
        threads=threads,
        seed=seed,
        run_dir=run_dir,
        checkpoint_root=out,
        init_teacher=None
        if rl
        else (init_from / "teacher.safetensors" if init_from and init_from.is_dir() else init_from),
        init_student=init_from if rl else None,
        presets=presets,
        teacher=teacher_cfg,
        student=StudentConfig(train_head=student_train_head),
    )
    try:
        run(opts)
    except ValueError as err:  # bad --init-from / --object: say so, no traceback
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None


@experts_app.command("copilot-experts")
def train_experts(
    skill: str = typer.Option(TRAINED_SKILL, help="the skill the experts were trained for"),
    expert: list[str] = typer.Option(..., help="NAME=SKILL_DIR, one per object, e.g. pingpong=runs/pp/ckpt/rotate"),
    out: Path = typer.Option(
        None, help="checkpoint root to write into (default: out/copilot/checkpoints; the shipped root only if given)"
    ),
    steps: int = typer.Option(400, help="control steps of router data per object and axis (400: one 20 s episode)"),
    rounds: int = typer.Option(2, help="data rounds: the experts drive round 0, the mixture itself the later ones"),
    envs: int = typer.Option(128, help="parallel envs (domain-randomization draws) per object and axis"),
    threads: int = typer.Option(2),
    seed: int = typer.Option(0),
) -> None:
    """Join per-object runs into one skill: their students behind a router trained to recognise the object."""
    from services.copilot_server.checkpoint import OUTPUT_ROOT
    from services.copilot_server.training.router import RouterOptions, compose

    sources: dict[str, Path] = {}
    for item in expert:
        name, sep, path = item.partition("=")
        if not sep or not name or not path:
            raise typer.BadParameter(f"expected NAME=SKILL_DIR, got {item!r}", param_hint="--expert")
        if name in sources:
            raise typer.BadParameter(f"expert {name!r} given twice", param_hint="--expert")
        sources[name] = Path(path)
    opts = RouterOptions(envs_per_object=envs, steps=steps, rounds=rounds, threads=threads, seed=seed)
    try:
        cfg = compose(skill, sources, out or OUTPUT_ROOT, opts)
    except (FileNotFoundError, ValueError) as err:
        typer.echo(f"error: {err}", err=True)
        raise typer.Exit(2) from None
    typer.echo(json.dumps({"checkpoint_id": cfg.checkpoint_id, "experts": list(cfg.experts)} | cfg.training["router"]))


@eval_app.command("copilot")
def evaluate(
    skill: str = typer.Option(TRAINED_SKILL, help=" | ".join(SKILL_NAMES)),
    trials: int = typer.Option(30, help="trials per object"),
    axis: str = typer.Option("z+", help="target axis for rotate"),
    objects: str = typer.Option("pingpong,tennis,apple"),
    seed: int = typer.Option(1000, help="evaluation seed (disjoint from training seeds)"),
    baseline: bool = typer.Option(True, "--baseline/--no-baseline", help="also run the open-loop finger gait"),
    teacher: bool = typer.Option(True, "--teacher/--no-teacher", help="also run the privileged teacher"),
    as_json: bool = typer.Option(False, "--json", help="print the JSON instead of the table"),
    out: Path = typer.Option(None, help="write the JSON here (default: out/eval/copilot/<skill>/eval.json)"),
    update_record: bool = typer.Option(
        False, "--update-record", help="also rewrite the evaluated checkpoint's own eval.json (a shipped record)"
    ),
    threads: int = typer.Option(2),
    checkpoints: Path = typer.Option(None, help="checkpoint root to evaluate (default: the shipped checkpoints)"),
    hand: str = typer.Option("right", help="left | right (the left is served through the mirror)"),
    on_robot: bool = typer.Option(
        False, "--on-robot", help="on the whole robot, the arm in the peeling pose, through a copilot server"
    ),
    target: str = typer.Option(None, help="--on-robot: a running copilot server HOST:PORT (default: start one)"),
) -> None:
    """Success (≥ 2π about the axis within 20 s, no drop), drop rate and mean rad/s per object."""
    from services.common.mirror import mirror_axis
    from services.copilot_server.training.evaluate import EvalOptions, format_table, run_eval

    if hand not in ("left", "right"):
        raise typer.BadParameter(f"unknown hand {hand!r}; expected left or right", param_hint="--hand")
    obj_names = tuple(o for o in objects.split(",") if o)
    if on_robot:
        from services.copilot_server.training.on_robot import OnRobotOptions, run_on_robot

        ropts = OnRobotOptions(skill=skill, hand=hand, axis=axis, trials=trials, objects=obj_names, seed=seed,
                               baseline=baseline, target=target, root=checkpoints)  # fmt: skip
        with _progress_bar(len(obj_names) * trials * (2 if baseline else 1), "on the robot") as tick:
            result = run_on_robot(ropts, progress=tick)
        if out is not None:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(result, indent=2) + "\n")
        typer.echo(json.dumps(result, indent=2) if as_json else format_table(result))
        return
    stand_axis = axis if hand == "right" else mirror_axis(axis)  # the left stand is the right one's exact mirror
    opts = EvalOptions(
        skill=skill,
        trials=trials,
        axis=stand_axis,
        objects=obj_names,
        seed=seed,
        baseline=baseline,
        teacher=teacher,
        threads=threads,
        root=checkpoints,
    )
    result = run_eval(opts, out=out, update_record=update_record and hand == "right")
    if hand == "left":
        result |= {"hand": "left", "axis": axis, "stand": f"the right stand on {stand_axis}, its exact mirror"}
    if as_json:
        typer.echo(json.dumps(result, indent=2))
    else:
        typer.echo(format_table(result))


@contextmanager
def _progress_bar(total: int, what: str) -> Iterator[Callable[[int, int], None]]:
    """A tqdm bar on stderr; yields ``tick(done, total)``."""
    from tqdm import tqdm

    bar = tqdm(total=total, desc=what, unit="trial", file=sys.stderr)
    try:
        yield lambda done, _n: bar.update(done - bar.n)
    finally:
        bar.close()


@serve_app.command("copilot")
def serve(
    host: str | None = typer.Option(None, help="bind address (default 0.0.0.0)"),
    port: int | None = typer.Option(None, help="gRPC port (default 50061)"),
    metrics_port: int | None = typer.Option(None, help="Prometheus HTTP port (off by default)"),
    checkpoints: Path | None = typer.Option(None, help="checkpoint root (default: the shipped ones)"),
    skills: str | None = typer.Option(None, help="comma-separated subset of skills to serve (default: all)"),
    grace_s: float | None = typer.Option(None, help="SIGTERM grace period (default 5 s)"),
) -> None:
    """Serve until SIGTERM; settings not given as flags come from ``DEXMODE_COPILOT_<FIELD>``, then ``.env``.

    The bearer token, when wanted, comes from ``DEXMODE_COPILOT_TOKEN``.
    """
    import asyncio

    from services.common.errors import DexmodeError
    from services.common.grpc_server import configure_json_logging
    from services.copilot_server.server import ServeOptions
    from services.copilot_server.server import serve as serve_forever

    configure_json_logging("copilot_server")
    try:
        opts = ServeOptions.load(
            host=host, port=port, metrics_port=metrics_port, grace_s=grace_s, checkpoints=checkpoints, skills=skills
        )
    except DexmodeError as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(1) from None
    asyncio.run(serve_forever(opts))


@ping_app.command("ping")
def ping(
    target: str = typer.Option("127.0.0.1:50061"),
    as_json: bool = typer.Option(False, "--json"),
    timeout: float = typer.Option(3.0),
) -> None:
    """Health, skills and one Act round trip per skill; exit 1 when the server is not serving."""
    import grpc
    import numpy as np
    from grpc_health.v1 import health_pb2, health_pb2_grpc

    from services.common.clients.copilot import CopilotClient
    from services.common.errors import DexmodeError
    from services.common.types import HandObservation

    report: dict[str, object] = {"target": target}
    token = os.environ.get("DEXMODE_COPILOT_TOKEN") or None
    try:
        from services.common.tls import load_tls, open_channel

        with open_channel(target, (), load_tls()) as ch:
            resp = health_pb2_grpc.HealthStub(ch).Check(health_pb2.HealthCheckRequest(service=""), timeout=timeout)
            report["health"] = health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)
        with CopilotClient(target, timeout=timeout, token=token) as client:
            skills = client.list_skills()
            report["skills"] = [s.__dict__ | {"axes": list(s.axes)} for s in skills]
            rtt: dict[str, float] = {}
            for s in skills:
                z = np.zeros(22, dtype=np.float32)
                obs = HandObservation("right", z, z, np.zeros(30, dtype=np.float32), skill=s.name, axis=s.axes[0])
                t0 = time.perf_counter()
                client.act(obs)
                rtt[s.name] = round((time.perf_counter() - t0) * 1e3, 3)
            report["act_ms"] = rtt
        report["ok"] = report["health"] == "SERVING"
    except (grpc.RpcError, DexmodeError) as err:
        report["ok"] = False
        report["error"] = str(err.details() if isinstance(err, grpc.RpcError) and hasattr(err, "details") else err)
    if as_json:
        typer.echo(json.dumps(report, indent=2))
    else:
        for k, v in report.items():
            typer.echo(f"{k}: {v}")
    if not report["ok"]:
        sys.exit(1)


@ping_app.command("skills")
def skills(
    target: str = typer.Option(None, help="HOST:PORT of a copilot server; without it, the skill registry"),
    as_json: bool = typer.Option(True, "--json/--text", help="JSON (default) or one line per skill"),
    timeout: float = typer.Option(3.0),
) -> None:
    """The skills a server serves (``--target``), or every skill the registry defines (no server needed)."""
    rows = _registry_skills() if target is None else _served_skills(target, timeout)
    if as_json:
        typer.echo(json.dumps(rows, indent=2))
        return
    for row in rows:
        typer.echo("  ".join(f"{k}={v}" for k, v in row.items()))


def _registry_skills() -> list[dict[str, object]]:
    from services.common.skills import SKILLS

    return [
        {
            "name": s.name,
            "axes": list(s.axes),
            "axis_agnostic": s.axis_agnostic,
            "success": s.success,
            "success_text": s.success_text,
            "description": s.description,
        }
        for s in SKILLS.values()
    ]


def _served_skills(target: str, timeout: float) -> list[dict[str, object]]:
    from services.common.clients.copilot import CopilotClient

    with CopilotClient(target, timeout=timeout, token=os.environ.get("DEXMODE_COPILOT_TOKEN") or None) as client:
        return [s.__dict__ | {"axes": list(s.axes)} for s in client.list_skills()]

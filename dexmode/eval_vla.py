"""``dexmode eval vla``: N autonomous REST episodes of a task through the real stack, scored by the task's rule.

The stack is the compose file's (robot gateway on the MuJoCo backend in lockstep, the VLA server with the
checkpoint, the copilot server, the episode store), started as local processes unless ``--gateway`` names a
running gateway. Trial seeds are ``seed, seed + 1, ...``; a range that overlaps the seeds the checkpoint was
trained on is refused.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from services.common.errors import ValidationError

DEFAULT_SEED = 5000
"""Evaluation seeds start here, far from collection's (the demo checkpoint was trained on 1000..1039)."""


@dataclass(frozen=True)
class Trial:
    seed: int
    success: bool
    progress: float
    steps: int
    metrics: dict[str, float] = field(default_factory=dict)


def training_seeds(checkpoint: str | Path) -> set[int] | None:
    """The scene seeds ``checkpoint`` was trained on, as its record tells them (None when it does not)."""
    try:
        extra = json.loads((Path(checkpoint) / "config.json").read_text()).get("extra") or {}
    except (OSError, ValueError):
        return None
    if isinstance(extra.get("training_seeds"), list):
        return {int(s) for s in extra["training_seeds"]}
    training = extra.get("training")
    if isinstance(training, str):  # the demo trainer's record: {'args': {...}} as a Python literal
        import ast

        try:
            training = ast.literal_eval(training)
        except (ValueError, SyntaxError):
            return None
    args = training.get("args", {}) if isinstance(training, dict) else {}
    if "episodes" in args and "seed" in args:  # demo_checkpoint.py collected seeds 1000 + seed + i
        first = 1000 + int(args["seed"])
        return set(range(first, first + int(args["episodes"])))
    return None


def check_seeds(checkpoint: str | Path, seed: int, trials: int) -> None:
    """Refuse trial seeds the checkpoint was trained on (one line naming the overlap)."""
    seen = training_seeds(checkpoint)
    overlap = sorted(seen & set(range(seed, seed + trials))) if seen else []
    if overlap:
        raise ValidationError(
            "--seed", f"seeds {overlap[0]}..{overlap[-1]} are among the checkpoint's training seeds; pick others"
        )


def run_trials(gateway: Any, task: str, seeds: list[int], progress_bar: bool = True) -> list[Trial]:
    """One autonomous episode per seed on ``gateway`` (a ``RobotGatewayClient``)."""
    from tqdm import tqdm

    from services.common.tasks import task_info

    info = task_info(task)
    trials = []
    for seed in tqdm(seeds, desc=f"eval {task}", unit="trial", disable=not progress_bar):
        body = {"task": task, "instruction": info.instructions[0] if info.instructions else task}
        eid = gateway.create_episode({**body, "mode": "autonomous", "seed": seed, "max_steps": info.max_steps})["id"]
        snap = gateway.get_episode(eid)
        while snap.get("status") in ("pending", "starting", "running"):
            time.sleep(0.2)
            snap = gateway.get_episode(eid)
        metrics = {k: float(v) for k, v in (snap.get("task") or {}).items()}
        success = bool(snap.get("success"))
        trials.append(
            Trial(seed, success, 1.0 if success else metrics.get("progress", 0.0), int(snap["step"]), metrics)
        )
    return trials


def summary(task: str, checkpoint: str, trials: list[Trial]) -> dict[str, Any]:
    """The report ``--json`` prints."""
    n = max(len(trials), 1)
    return {
        "task": task,
        "checkpoint": checkpoint,
        "trials": len(trials),
        "success_rate": round(sum(t.success for t in trials) / n, 4),
        "progress_mean": round(sum(t.progress for t in trials) / n, 4),
        "per_trial": [{k: v for k, v in asdict(t).items() if k != "metrics"} for t in trials],
    } | _pcr(trials)


def _pcr(trials: list[Trial]) -> dict[str, float]:
    """Peeling's completion ratio, exact and in the paper's 25 % steps, when the task reports it."""
    pcr = [t.metrics["pcr"] for t in trials if "pcr" in t.metrics]
    if not pcr:
        return {}
    steps = [t.metrics.get("pcr_25", 0.0) for t in trials if "pcr" in t.metrics]
    return {"pcr_mean": round(sum(pcr) / len(pcr), 4), "pcr_25": round(sum(steps) / len(steps), 4)}


def evaluate(task: str, checkpoint: Path, trials: int, seed: int, gateway_url: str | None, log_dir: Path) -> dict:
    """Start the stack (unless ``gateway_url``), run the trials, stop what was started."""
    from dexmode.launcher import Launcher
    from services.common.clients.robot import RobotGatewayClient
    from services.common.tasks import task_info

    check_seeds(checkpoint, seed, trials)
    seeds = list(range(seed, seed + trials))
    if gateway_url:
        with RobotGatewayClient(gateway_url, None) as gw:
            return summary(task, str(checkpoint), run_trials(gw, task, seeds))
    os.environ.setdefault("MUJOCO_GL", "egl")
    launcher = Launcher(only=["robot_gateway"], log_dir=log_dir)
    launcher.env.update(VLA_CHECKPOINT=str(checkpoint.resolve()), ROBOT_SCENE=task_info(task).scene)
    launcher.env.update(DEXMODE_ROBOT_CLOCK="lockstep")  # deterministic: inference latency counted in ticks
    launcher.start()
    try:
        with RobotGatewayClient("http://127.0.0.1:8080", None) as gw:
            return summary(task, str(checkpoint), run_trials(gw, task, seeds))
    finally:
        launcher.stop()


def _command() -> Any:
    import typer

    app = typer.Typer(help="Evaluate a MoDE-VLA checkpoint on a task through the real stack.")

    @app.command("vla")
    def eval_vla(
        task: str = typer.Option(..., help="a task with physics (dexmode sim tasks)"),
        checkpoint: Path = typer.Option(None, help="checkpoint directory (default: the shipped demo checkpoint)"),
        trials: int = typer.Option(20, min=1),
        seed: int = typer.Option(DEFAULT_SEED, help="first trial seed (disjoint from the training seeds)"),
        gateway: str = typer.Option(None, help="a running gateway's REST URL instead of starting the stack"),
        as_json: bool = typer.Option(False, "--json"),
        out: Path = typer.Option(Path("out/eval/vla"), help="where the report and the services' logs go"),
    ) -> None:
        """N autonomous episodes of TASK; success by the task's rule, progress by its marks."""
        from dexmode.demo_autonomous import DEMO_CHECKPOINT
        from dexmode.launcher import LaunchError
        from services.common.errors import DexmodeError
        from services.common.tasks import task_info

        ck = checkpoint or DEMO_CHECKPOINT
        try:
            task_info(task)
            if not (ck / "config.json").is_file():
                raise ValidationError("--checkpoint", f"{ck} is not a checkpoint directory (no config.json)")
            report = evaluate(task, ck, trials, seed, gateway, out / "logs")
        except (DexmodeError, LaunchError, OSError) as exc:
            typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
            raise typer.Exit(1) from None
        out.mkdir(parents=True, exist_ok=True)
        (out / f"{task}.json").write_text(json.dumps(report, indent=2) + "\n")
        if as_json:
            typer.echo(json.dumps(report, indent=2))
        else:
            rate, prog, path = report["success_rate"], report["progress_mean"], out / f"{task}.json"
            typer.echo(f"{task}: {rate:.0%} success, progress {prog:.2f} over {trials} trials from seed {seed}; {path}")

    return app


app = _command()

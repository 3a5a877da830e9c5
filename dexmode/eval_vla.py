"""``dexmode eval vla``: N autonomous REST episodes of a task through the real stack, scored by the task's rule.

The stack is the compose file's (robot gateway on the MuJoCo backend in lockstep, the VLA server with the
checkpoint, the copilot server, the episode store), started as local processes unless ``--gateway`` names a
running gateway. Trial seeds are ``seed, seed + 1, ...``; a range that overlaps the seeds the checkpoint was
trained on is refused.

``--table`` runs that evaluation for every (variant, task) cell of the paper's Table II, writing each cell's
report as soon as it is done (a re-run skips cells already there with the same checkpoint, trials and seed),
then ``table2.json``, ``table2.md`` and ``table2.png`` (``dexmode/eval_table.py``).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from services.common.errors import ValidationError

LATENCY_TICKS = 5
"""In lockstep, each chunk lands this many ticks (100 ms) after its observation, whatever the machine's load: a
measured latency made the same seed give different trajectories from run to run."""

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
    if "episodes" in args and "seed" in args:  # the first demo trainer collected seeds 1000 + seed + i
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


def run_trials(
    gateway: Any,
    task: str,
    seeds: list[int],
    progress_bar: bool = True,
    leave: bool = True,
    execution: dict[str, Any] | None = None,
) -> list[Trial]:
    """One autonomous episode per seed on ``gateway`` (a ``RobotGatewayClient``).

    ``execution``: how the gateway executes chunks, as the episode's ``policy`` options (``chunk_threshold``,
    ``temporal_ensemble``, ``num_steps``); None keeps the gateway's defaults.
    """
    from tqdm import tqdm

    from services.common.tasks import task_info

    info = task_info(task)
    trials = []
    for seed in tqdm(seeds, desc=f"eval {task}", unit="trial", disable=not progress_bar, leave=leave):
        body = {"task": task, "instruction": info.instructions[0] if info.instructions else task}
        if execution:
            body["policy"] = dict(execution)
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


def summary(task: str, checkpoint: str, trials: list[Trial], execution: dict[str, Any] | None = None) -> dict[str, Any]:
    """The report ``--json`` prints (``execution`` only when some chunk-execution setting was given)."""
    n = max(len(trials), 1)
    return (
        {
            "task": task,
            "checkpoint": checkpoint,
            "trials": len(trials),
            "seed": trials[0].seed if trials else None,
            "success_rate": round(sum(t.success for t in trials) / n, 4),
            "progress_mean": round(sum(t.progress for t in trials) / n, 4),
            "per_trial": [{k: v for k, v in asdict(t).items() if k != "metrics"} for t in trials],
        }
        | _pcr(trials)
        | ({"execution": dict(execution)} if execution else {})
    )


def _pcr(trials: list[Trial]) -> dict[str, float]:
    """Peeling's completion ratio, exact and in the paper's 25 % steps, when the task reports it."""
    pcr = [t.metrics["pcr"] for t in trials if "pcr" in t.metrics]
    if not pcr:
        return {}
    steps = [t.metrics.get("pcr_25", 0.0) for t in trials if "pcr" in t.metrics]
    return {"pcr_mean": round(sum(pcr) / len(pcr), 4), "pcr_25": round(sum(steps) / len(steps), 4)}


def evaluate(
    task: str,
    checkpoint: Path,
    trials: int,
    seed: int,
    gateway_url: str | None,
    log_dir: Path,
    leave: bool = True,
    execution: dict[str, Any] | None = None,
) -> dict:
    """Start the stack (unless ``gateway_url``), run the trials, stop what was started.

    ``execution``: episode fields for how chunks are executed (see :func:`run_trials`); the report records them.
    """
    from dexmode.launcher import Launcher
    from services.common.clients.robot import RobotGatewayClient
    from services.common.tasks import task_info

    check_seeds(checkpoint, seed, trials)
    seeds = list(range(seed, seed + trials))
    if gateway_url:
        with RobotGatewayClient(gateway_url, None) as gw:
            return summary(task, str(checkpoint), run_trials(gw, task, seeds, leave=leave, execution=execution),
                           execution)  # fmt: skip
    os.environ.setdefault("MUJOCO_GL", "egl")
    launcher = Launcher(only=["robot_gateway"], log_dir=log_dir)
    launcher.env.update(VLA_CHECKPOINT=str(checkpoint.resolve()), ROBOT_SCENE=task_info(task).scene)
    # deterministic: lockstep, and every chunk placed a fixed number of ticks after its observation
    launcher.env.update(DEXMODE_ROBOT_CLOCK="lockstep", DEXMODE_ROBOT_LOCKSTEP_LATENCY_TICKS=str(LATENCY_TICKS))
    launcher.start()
    try:
        with RobotGatewayClient("http://127.0.0.1:8080", None) as gw:
            return summary(task, str(checkpoint), run_trials(gw, task, seeds, leave=leave, execution=execution),
                           execution)  # fmt: skip
    finally:
        launcher.stop()


# --- Table II ---------------------------------------------------------------------------------------------


def table_tasks(spec: str) -> list[str]:
    """``all``: the paper's four tasks; else a comma list of registered tasks (a typo gets the closest)."""
    from dexmode.eval_table import PAPER_TASKS
    from services.common.tasks import task_info

    if spec.strip() == "all":
        return list(PAPER_TASKS)
    tasks = [t.strip() for t in spec.split(",") if t.strip()]
    if not tasks:
        raise ValidationError("--tasks", "expected 'all' or a comma list of tasks")
    return list(dict.fromkeys(task_info(t).name for t in tasks))


def parse_variants(specs: list[str]) -> dict[str, Path]:
    """``["full=PATH", ...]`` -> ``{"full": PATH}``; names from the fixed set, each at most once."""
    from dexmode.eval_table import variant

    out: dict[str, Path] = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            raise ValidationError("--variant", f"{spec!r}: expected NAME=PATH, e.g. full=out/train/vla/tiny-none")
        if variant(name).name in out:
            raise ValidationError("--variant", f"{name} given twice")
        out[name] = Path(path)
    if not out:
        raise ValidationError("--variant", "--table needs at least one --variant NAME=PATH")
    return out


def cell_checkpoint(root: Path, name: str, task: str) -> Path:
    """``root`` when it is a checkpoint (one for every task), else ``root/<task>``."""
    if (root / "config.json").is_file():
        return root
    if (root / task / "config.json").is_file():
        return root / task
    raise ValidationError("--variant", f"{name}: {root} has neither config.json nor {task}/config.json")


Plan = dict[tuple[str, str], Path | None]
"""``{(variant, task): checkpoint}``; None where the variant does not apply to the task."""


def plan_cells(variants: dict[str, Path], tasks: list[str], trials: int, seed: int) -> Plan:
    """Every cell's checkpoint, all checked (present, seeds disjoint from training) before any runs."""
    from dexmode.eval_table import VARIANTS, applicable
    from services.common.tasks import task_info

    plan: Plan = {}
    for name in (v for v in VARIANTS if v in variants):
        for task in tasks:
            if not applicable(name, task_info(task).copilot_hand):
                plan[name, task] = None
                continue
            ck = cell_checkpoint(variants[name], name, task).resolve()
            check_seeds(ck, seed, trials)
            plan[name, task] = ck
    return plan


def flag_warnings(plan: Plan) -> list[str]:
    """One line per (variant, checkpoint) whose model flags are not the variant's."""
    from dexmode.eval_table import mismatched_flags

    lines = []
    for name, ck in dict.fromkeys((n, c) for (n, _), c in plan.items() if c is not None):
        model = json.loads((ck / "config.json").read_text()).get("model") or {}
        problem = mismatched_flags(name, model)
        if problem:
            lines.append(f"warning: {ck}: {problem}")
    return lines


def check_gateway(variants: dict[str, Path], gateway_url: str | None) -> None:
    """A running gateway serves one VLA checkpoint, so ``--gateway`` goes with exactly one variant."""
    if gateway_url and len(variants) != 1:
        raise ValidationError(
            "--gateway", "a running gateway serves one VLA checkpoint: give exactly one --variant, or drop --gateway"
        )


def done_cell(path: Path, checkpoint: Path, trials: int, seed: int) -> dict | None:
    """The cell report at ``path`` when it was made with this checkpoint, trials and seed."""
    try:
        report = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    same = (report.get("checkpoint"), report.get("trials"), report.get("seed")) == (str(checkpoint), trials, seed)
    return report if same else None


def write_table(doc: dict, out: Path) -> list[Path]:
    """``table2.json``, ``table2.md`` and ``table2.png`` under ``out``."""
    from dexmode.eval_table import render_markdown, render_png

    out.mkdir(parents=True, exist_ok=True)
    (out / "table2.json").write_text(json.dumps(doc, indent=2, ensure_ascii=False) + "\n")
    (out / "table2.md").write_text(render_markdown(doc))
    return [out / "table2.json", out / "table2.md", render_png(doc, out / "table2.png")]


def run_table(
    variants: dict[str, Path],
    tasks: list[str],
    trials: int,
    seed: int,
    gateway_url: str | None,
    out: Path,
    command: str,
    run_cell: Any = evaluate,
    progress_bar: bool = True,
) -> dict:
    """Evaluate every (variant, task) cell not already done, writing each cell and the table as it goes.

    ``run_cell`` has :func:`evaluate`'s signature. Cell reports go to ``out/table2/<variant>/<task>.json``.
    """
    from tqdm import tqdm

    from dexmode.eval_table import table_document

    check_gateway(variants, gateway_url)
    plan = plan_cells(variants, tasks, trials, seed)
    cells: dict[str, dict[str, Any]] = {name: {} for name, _ in plan}
    for (name, task), ck in tqdm(plan.items(), desc="table2", unit="cell", disable=not progress_bar):
        path = out / "table2" / name / f"{task}.json"
        report = None if ck is None else done_cell(path, ck, trials, seed)
        if ck is not None and report is None:
            report = run_cell(task, ck, trials, seed, gateway_url, out / "table2" / "logs" / name / task, leave=False)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps(report, indent=2) + "\n")
        cells[name][task] = report
        write_table(table_document({n: str(p) for n, p in variants.items()}, tasks, trials, seed, cells, command), out)
    return table_document({n: str(p) for n, p in variants.items()}, tasks, trials, seed, cells, command)


def _command() -> Any:
    import typer

    app = typer.Typer(help="Evaluate a MoDE-VLA checkpoint on a task through the real stack.")

    @app.command("vla")
    def eval_vla(
        task: str = typer.Option(None, help="a task with physics (dexmode sim tasks)"),
        checkpoint: Path = typer.Option(None, help="checkpoint directory (default: the shipped demo checkpoint)"),
        trials: int = typer.Option(20, min=1),
        seed: int = typer.Option(DEFAULT_SEED, help="first trial seed (disjoint from the training seeds)"),
        gateway: str = typer.Option(None, help="a running gateway's REST URL instead of starting the stack"),
        as_json: bool = typer.Option(False, "--json"),
        out: Path = typer.Option(None, help="where reports and logs go (default out/eval/vla; --table: out/eval)"),
        table: bool = typer.Option(False, "--table", help="the paper's Table II: every --variant on every task"),
        variants: list[str] = typer.Option(None, "--variant", help="--table: NAME=PATH (full, pi0, no_force, ...)"),
        tasks: str = typer.Option("all", help="--table: 'all' (the paper's four) or a comma list"),
        chunk_threshold: int = typer.Option(
            None, min=1, help="request the next chunk when fewer actions remain (default: the gateway's, 25 of 50)"
        ),
        temporal_ensemble: bool = typer.Option(False, help="average the overlapping chunks (ACT-style)"),
        num_steps: int = typer.Option(None, min=1, help="Euler steps of the sampler (default: the server's)"),
    ) -> None:
        """N autonomous episodes of TASK; success by the task's rule, progress by its marks (--table: per cell)."""
        from dexmode.launcher import LaunchError
        from services.common.errors import DexmodeError

        try:
            if table:
                if task or checkpoint:
                    raise ValidationError("--table", "name tasks with --tasks and checkpoints with --variant NAME=PATH")
                _table(variants or [], tasks, trials, seed, gateway, out or Path("out/eval"), as_json)
            else:
                if variants:
                    raise ValidationError("--variant", "only with --table")
                execution = {"chunk_threshold": chunk_threshold, "temporal_ensemble": temporal_ensemble or None,
                             "num_steps": num_steps}  # fmt: skip
                execution = {k: v for k, v in execution.items() if v is not None}
                _single(task, checkpoint, trials, seed, gateway, out or Path("out/eval/vla"), as_json, execution)
        except (DexmodeError, LaunchError, OSError) as exc:
            typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
            raise typer.Exit(1) from None

    def _single(task: str | None, ck: Path | None, trials: int, seed: int, gateway: str | None, out: Path,
                as_json: bool, execution: dict[str, Any]) -> None:  # fmt: skip
        from dexmode.demo_autonomous import DEMO_CHECKPOINT
        from services.common.tasks import task_info

        if not task:
            raise ValidationError("--task", "required (or --table with --variant NAME=PATH)")
        ck = ck or DEMO_CHECKPOINT
        task_info(task)
        if not (ck / "config.json").is_file():
            raise ValidationError("--checkpoint", f"{ck} is not a checkpoint directory (no config.json)")
        report = evaluate(task, ck, trials, seed, gateway, out / "logs", execution=execution)
        out.mkdir(parents=True, exist_ok=True)
        (out / f"{task}.json").write_text(json.dumps(report, indent=2) + "\n")
        if as_json:
            typer.echo(json.dumps(report, indent=2))
        else:
            rate, prog, path = report["success_rate"], report["progress_mean"], out / f"{task}.json"
            typer.echo(f"{task}: {rate:.0%} success, progress {prog:.2f} over {trials} trials from seed {seed}; {path}")

    def _table(specs: list[str], tasks: str, trials: int, seed: int, gateway: str | None, out: Path,
               as_json: bool) -> None:  # fmt: skip
        import shlex
        import sys

        from dexmode.eval_table import render_markdown

        variants = parse_variants(specs)
        task_list = table_tasks(tasks)
        check_gateway(variants, gateway)
        for line in flag_warnings(plan_cells(variants, task_list, trials, seed)):
            typer.secho(line, fg=typer.colors.YELLOW, err=True)
        command = shlex.join(["dexmode", *sys.argv[1:]])
        doc = run_table(variants, task_list, trials, seed, gateway, out, command)
        if as_json:
            typer.echo(json.dumps(doc, indent=2, ensure_ascii=False))
        else:
            typer.echo(render_markdown(doc))
            typer.echo(f"wrote {out / 'table2.json'}, table2.md, table2.png; cells in {out / 'table2'}/")

    return app


app = _command()

"""``dexmode sim``: info, render, bench, tasks, expert. Only typer and the standard library load at import."""

from __future__ import annotations

import json
import os
from typing import Annotated, Any

import typer

app = typer.Typer(help="The MuJoCo robot: info, render, bench, tasks, expert.", no_args_is_help=True)


@app.command("info")
def info(
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
    scene: Annotated[str, typer.Option(help="Scene to describe.")] = "tabletop",
) -> None:
    """Actuated DoF, joints per group, sensor dims, cameras, timestep, control rate."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from services.common import embodiment as emb
    from sim.simulator import Simulator

    sim = Simulator(scene)
    names = [n for n, p in zip(emb.JOINT_NAMES, sim.present, strict=True) if p]
    out = {
        "scene": scene,
        "actuated_dof": int(sim.model.nu),
        "joints": {g: [n for n in emb.JOINT_NAMES[s] if n in names] for g, s in emb.GROUPS.items()},
        "sensors": {"force": emb.FORCE_DIM, "tactile": emb.TACTILE_DIM},
        "cameras": list(sim.cameras),
        "timestep": sim.timestep,
        "control_hz": emb.CONTROL_HZ,
        "physics_hz": round(1.0 / sim.timestep),
    }
    typer.echo(json.dumps(out, indent=None if as_json else 2))


@app.command("render")
def render(
    out: Annotated[str, typer.Option("--out", help="PNG file to write.")],
    scene: Annotated[str, typer.Option("--scene", help="Scene name.")] = "tabletop",
    camera: Annotated[str, typer.Option("--camera", help="Camera name.")] = "head_left",
    height: Annotated[int, typer.Option(help="Image height.")] = 480,
    width: Annotated[int, typer.Option(help="Image width.")] = 640,
    seed: Annotated[int, typer.Option(help="Reset seed.")] = 0,
    settle: Annotated[float, typer.Option(help="Seconds to simulate before the frame.")] = 0.5,
) -> None:
    """Render one camera of a scene to a PNG."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from PIL import Image

    from sim.simulator import Simulator

    sim = Simulator(scene)
    sim.reset(seed)
    cmd = sim.data.ctrl.copy() if sim.model.nu == 63 else None
    if cmd is not None:
        sim.step(cmd, max(1, round(settle / sim.timestep)))
    else:
        import mujoco

        mujoco.mj_step(sim.model, sim.data, max(1, round(settle / sim.timestep)))
    Image.fromarray(sim.render([camera], height, width)[camera]).save(out)
    typer.echo(out)


@app.command("bench")
def bench(
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
    quick: Annotated[bool, typer.Option(help="Fewer iterations (smoke).")] = False,
) -> None:
    """Physics real-time factor, render ms per 224² frame, in-hand env steps/s and its ratio to raw mj_step,
    and each task's expert-episode real-time factor."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from sim.bench import run

    res = run(quick=quick)
    typer.echo(json.dumps(res, indent=None if as_json else 2))


@app.command("tasks")
def tasks(as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False) -> None:
    """The tasks with physics: instructions, hands, copilot (hand, skill, axis), step limit, metrics."""
    from services.common.tasks import task_info
    from sim.tasks import task_classes

    out = []
    for name, cls in task_classes().items():
        info = task_info(name)
        copilot = {"hand": info.copilot_hand, "skill": info.skill, "axis": info.axis} if info.copilot_hand else None
        out.append({"name": name, "instructions": list(info.instructions), "hands": list(cls.hands),
                    "copilot": copilot, "max_steps": info.max_steps, "metrics": list(info.metrics)})  # fmt: skip
    typer.echo(json.dumps(out, indent=None if as_json else 2))


COPILOT_OPTION = typer.Option(
    "--copilot/--no-copilot",
    help="Tasks whose expert calls IMCopilot (apple_peeling): through a copilot server started on loopback "
    "(default), or the scripted stand-in.",
)


def _task(name: str, copilot: bool, target: str | None, stack: Any) -> tuple[Any, bool]:
    """The task (an unknown name exits 2 with one line); with ``copilot``, a task whose expert calls IMCopilot
    gets ``target`` or a server started on loopback for the ``stack``'s lifetime. Returns it and whether it does."""
    from services.common.names import UnknownNameError
    from sim.tasks import task_class

    try:
        cls = task_class(name)
    except UnknownNameError as e:
        typer.echo(f"error: {e.problem}", err=True)
        raise typer.Exit(2) from None
    if not (copilot and cls.calls_copilot):
        return cls(), False
    if target is None:
        from services.copilot_server.server import serve_locally

        target = stack.enter_context(serve_locally())
    return cls(copilot_target=target), True


@app.command("expert")
def expert(
    task: Annotated[str, typer.Option("--task", help="Task name (dexmode sim tasks).")],
    seeds: Annotated[int, typer.Option("--seeds", min=1, help="Episodes, one per seed.")] = 10,
    seed: Annotated[int, typer.Option("--seed", help="First seed.")] = 0,
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
    video: Annotated[str | None, typer.Option("--video", help="GIF of the first seed's episode.")] = None,
    copilot: Annotated[bool, COPILOT_OPTION] = True,
    copilot_target: Annotated[str | None, typer.Option(help="Use this running copilot server instead.")] = None,
) -> None:
    """Run a task's scripted expert over seeds; success rate, mean progress and steps, wall time."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import contextlib
    import time

    from tqdm import tqdm

    from sim.tasks.rollout import run_expert

    with contextlib.ExitStack() as stack:
        sim_task, calls_copilot = _task(task, copilot, copilot_target, stack)
        t0 = time.perf_counter()
        results = [
            run_expert(sim_task, s, video=video if s == seed else None)
            for s in tqdm(range(seed, seed + seeds), desc=task, unit="ep")
        ]
    out: dict[str, object] = {
        "task": task,
        "seeds": seeds,
        "success_rate": sum(r.success for r in results) / seeds,
        "progress_mean": round(sum(r.progress for r in results) / seeds, 4),
        "steps_mean": round(sum(r.steps for r in results) / seeds, 2),
        "wall_s": round(time.perf_counter() - t0, 2),
    }
    if calls_copilot:
        out["copilot"] = True
    if all("pcr" in r.metrics for r in results):
        out["pcr_mean"] = round(sum(r.metrics["pcr"] for r in results) / seeds, 4)
        out["pcr_25_mean"] = round(sum(r.metrics.get("pcr_25", 0.0) for r in results) / seeds, 4)
    typer.echo(json.dumps(out, indent=None if as_json else 2))


@app.command("strip")
def strip(
    task: Annotated[str, typer.Option("--task", help="Task name (dexmode sim tasks).")],
    out: Annotated[str, typer.Option("--out", help="PNG to write (e.g. docs/tasks/TASK.png).")],
    seed: Annotated[int, typer.Option("--seed", help="Episode seed.")] = 0,
    frames: Annotated[int, typer.Option("--frames", min=2, help="Key frames, evenly spaced in time.")] = 5,
    camera: Annotated[str, typer.Option("--camera", help="Camera (the robot's head camera sees the workspace).")] = (
        "head_left"
    ),
    copilot: Annotated[bool, COPILOT_OPTION] = True,
) -> None:
    """One expert episode as a strip of key frames (like the paper's Fig. 4), with each frame's time."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    import contextlib
    import tempfile
    from pathlib import Path

    from sim.render import key_frame_strip
    from sim.tasks.rollout import VIDEO_FPS, run_expert

    with contextlib.ExitStack() as stack, tempfile.TemporaryDirectory() as tmp:
        sim_task, _ = _task(task, copilot, None, stack)
        gif = Path(tmp) / "episode.gif"
        result = run_expert(sim_task, seed, video=gif, camera=camera)
        path = key_frame_strip(gif, Path(out), frames, VIDEO_FPS, title=f"{task} (seed {seed})")
    typer.echo(f"wrote {path}: success {result.success}, progress {result.progress:.2f}, {result.steps} steps")


if __name__ == "__main__":
    app()

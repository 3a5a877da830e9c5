"""``dexmode sim``: info, render, bench. Only typer and the standard library load at import."""

from __future__ import annotations

import json
import os
from typing import Annotated

import typer

app = typer.Typer(help="The MuJoCo robot: info, render, bench.", no_args_is_help=True)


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
    """Physics real-time factor, render ms per 224² frame, in-hand env steps/s and its ratio to raw mj_step."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from sim.bench import run

    res = run(quick=quick)
    typer.echo(json.dumps(res, indent=None if as_json else 2))


if __name__ == "__main__":
    app()

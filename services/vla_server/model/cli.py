"""``dexmode model``: inspect MoDE-VLA presets. Module level imports typer/stdlib only."""

from __future__ import annotations

import json

import typer

app = typer.Typer(help="MoDE-VLA model presets and parameter counts.", no_args_is_help=True)


def param_counts(preset: str) -> dict:
    """Parameter counts per component, built on the meta device (no memory is allocated)."""
    import torch

    from services.vla_server.model.config import get_preset
    from services.vla_server.model.pi0 import ModeVLA

    with torch.device("meta"):
        model = ModeVLA(get_preset(preset))
    groups = {
        "vision": ("vision.",),
        "vlm": ("embed_tokens.", "backbone.vlm."),
        "expert": ("backbone.expert.",),
        "mode": ("mode.",),
    }
    comps = dict.fromkeys([*groups, "projections"], 0)
    for name, p in model.named_parameters():
        key = next((g for g, pfx in groups.items() if name.startswith(pfx)), "projections")
        comps[key] += p.numel()
    return {"preset": preset, "total": sum(comps.values()), "components": comps}


@app.command()
def info(
    preset: str = typer.Option("tiny", "--preset", help="paper | small | tiny"),
    as_json: bool = typer.Option(False, "--json", help="print JSON"),
) -> None:
    """Parameter counts per component of a preset."""
    from services.common.names import UnknownNameError

    try:
        counts = param_counts(preset)
    except UnknownNameError as e:
        typer.echo(str(e), err=True)
        raise typer.Exit(2) from None
    if as_json:
        typer.echo(json.dumps(counts))
        return
    typer.echo(f"preset {preset}: {counts['total']:,} parameters")
    for k, v in counts["components"].items():
        typer.echo(f"  {k:<12} {v:>15,}")


@app.command("import-lerobot")
def import_lerobot(
    weights: str = typer.Argument(..., help="LeRobot PI0 model.safetensors"),
    out: str = typer.Argument(..., help="checkpoint directory to write"),
    preset: str = typer.Option("paper", "--preset"),
) -> None:
    """Convert published pi0 weights (LeRobot layout) into a MoDE-VLA checkpoint (MoDE from scratch)."""
    from safetensors.torch import load_file

    from services.vla_server.model.checkpoint import save_checkpoint
    from services.vla_server.model.config import get_preset
    from services.vla_server.model.lerobot_import import WeightImportError, import_lerobot_pi0

    try:
        model, report = import_lerobot_pi0(load_file(weights), get_preset(preset))
    except WeightImportError as e:
        typer.echo(str(e), err=True)
        raise typer.Exit(1) from None
    save_checkpoint(model, out, extra={"imported_from": weights, "padding": report.padding})
    typer.echo(f"mapped {report.mapped} tensors, ignored {report.ignored}, fresh MoDE tensors {len(report.fresh)}")
    for k, v in report.padding.items():
        typer.echo(f"  {k}: {v}")


@app.command()
def presets() -> None:
    """List the registered presets."""
    from services.vla_server.model.config import preset_names

    for name in preset_names():
        typer.echo(name)


if __name__ == "__main__":
    app()

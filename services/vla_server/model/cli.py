"""``dexmode model``: inspect MoDE-VLA presets. Module level imports typer/stdlib only."""

from __future__ import annotations

import json
from pathlib import Path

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
    source: str = typer.Argument(..., help="LeRobot pi0 weights: model.safetensors, or a Hub directory (shards)"),
    out: str = typer.Argument(..., help="checkpoint directory to write"),
    preset: str = typer.Option("paper", "--preset"),
    tokenizer: str = typer.Option(
        None, help="PaliGemma tokenizer.model (default: the one in SOURCE); required for a preset with its vocab"
    ),
) -> None:
    """Convert published pi0 weights (LeRobot layout) into a MoDE-VLA checkpoint (MoDE from scratch)."""
    from services.common.errors import DexmodeError
    from services.vla_server.model.checkpoint import save_checkpoint
    from services.vla_server.model.config import get_preset
    from services.vla_server.model.hub_import import copy_tokenizer, find_tokenizer, load_weights
    from services.vla_server.model.lerobot_import import WeightImportError, import_lerobot_pi0

    try:
        cfg = get_preset(preset)
        tok = find_tokenizer(tokenizer, source)
        if tokenizer and tok is None:
            raise DexmodeError(f"--tokenizer {tokenizer}: not a tokenizer.model file")
        if tok is None and cfg.vocab_size > 259:
            raise DexmodeError(f"{source} ships no tokenizer.model and preset {preset!r} needs one: pass --tokenizer")
        model, report = import_lerobot_pi0(load_weights(source), cfg)
        Path(out).mkdir(parents=True, exist_ok=True)
        record = copy_tokenizer(tok, out)
        save_checkpoint(
            model, out, extra={"imported_from": str(source), "padding": report.padding, "tokenizer": record}
        )
    except (WeightImportError, DexmodeError) as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(1) from None
    typer.echo(f"mapped {report.mapped} tensors, ignored {report.ignored}, fresh MoDE tensors {len(report.fresh)}")
    typer.echo(f"tokenizer: {record['kind']}" + (f" ({record['file']})" if "file" in record else ""))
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

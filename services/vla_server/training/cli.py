"""``dexmode train vla``: train MoDE-VLA on a LeRobotDataset. Module level imports typer/stdlib only.

dexmode train vla --dataset out/datasets/pick --preset small --out out/train/pick-small
torchrun --nproc-per-node 2 --no-python dexmode train vla --dataset ... --preset mini --out ...
"""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(pretty_exceptions_show_locals=False, help="Train MoDE-VLA.", no_args_is_help=True)


@app.command("vla")
def train_vla(
    dataset: Annotated[Path, typer.Option("--dataset", help="LeRobotDataset v3.0 directory.")],
    preset: Annotated[str, typer.Option("--preset", help="Model preset: paper, small, mini, tiny.")],
    out: Annotated[
        Path | None, typer.Option("--out", help="Run directory (default out/train/vla/PRESET-ABLATION).")
    ] = None,
    steps: Annotated[int, typer.Option(help="Optimizer steps.")] = 60_000,
    batch_size: Annotated[int, typer.Option(help="Samples per process per step.")] = 32,
    lr: Annotated[float, typer.Option(help="Peak learning rate (AdamW).")] = 2.5e-5,
    warmup_steps: Annotated[int, typer.Option(help="Linear warm-up steps.")] = 1000,
    min_lr_ratio: Annotated[float, typer.Option(help="Cosine floor as a fraction of the peak.")] = 0.1,
    weight_decay: Annotated[float, typer.Option(help="AdamW weight decay.")] = 1e-10,
    ablation: Annotated[str, typer.Option(help="none | no_force | no_tactile | no_copilot | pi0.")] = "none",
    key_map: Annotated[str | None, typer.Option("--key-map", help='JSON (or a JSON file): {"theirs": "ours"}.')] = None,
    init_from: Annotated[Path | None, typer.Option("--init-from", help="Checkpoint or imported pi0 directory.")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the latest checkpoint in --out.")] = False,
    stop_at: Annotated[int | None, typer.Option(help="Stop after this step (a slice of a longer run).")] = None,
    seed: Annotated[int, typer.Option(help="Seed of weights, order, noise and jitter.")] = 0,
    save_every: Annotated[int, typer.Option(help="Checkpoint every N steps (and at the end).")] = 1000,
    val_every: Annotated[int, typer.Option(help="Validate every N steps (0: at each checkpoint).")] = 0,
    log_every: Annotated[int, typer.Option(help="A train.csv row every N steps.")] = 10,
    val_frac: Annotated[float, typer.Option(help="Fraction of episodes held out for validation.")] = 0.1,
    frame_stride: Annotated[int, typer.Option(help="Use every N-th tick as a sample.")] = 1,
    color_jitter: Annotated[bool, typer.Option("--color-jitter/--no-color-jitter", help="Colour jitter.")] = True,
    random_shift: Annotated[int, typer.Option(min=0, help="Shift each training view by up to N pixels.")] = 0,
    state_noise: Annotated[
        float, typer.Option(min=0.0, help="Std of Gaussian noise on the training state (rad).")
    ] = 0.0,
    router_jitter: Annotated[float | None, typer.Option(help="MoE router input jitter (default: preset's).")] = None,
    keep: Annotated[int, typer.Option(help="Checkpoints kept.")] = 3,
    device: Annotated[str, typer.Option(help="auto | cpu | cuda.")] = "auto",
    precision: Annotated[str, typer.Option(help="auto (bf16 autocast on CUDA) | fp32 | bf16.")] = "auto",
    threads: Annotated[int, typer.Option(help="torch threads per process.")] = 1,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print {steps, final_loss, val_loss, checkpoint, samples_per_s}.")
    ] = False,
) -> None:
    """Train MoDE-VLA (flow matching + MoE aux losses, copilot hand masked while c > 0.5); torchrun for DDP."""
    from services.common.errors import DexmodeError
    from services.common.names import UnknownNameError
    from services.vla_server.model.config import check_capacity
    from services.vla_server.training.lerobot_data import load_key_map
    from services.vla_server.training.setup import TrainArgs
    from services.vla_server.training.trainer import Trainer

    try:
        args = TrainArgs(
            dataset=dataset, preset=preset, out=out or Path("out/train/vla") / f"{preset}-{ablation}", steps=steps,
            batch_size=batch_size, lr=lr, warmup_steps=warmup_steps, min_lr_ratio=min_lr_ratio,
            weight_decay=weight_decay, ablation=ablation, key_map=load_key_map(key_map), init_from=init_from,
            resume=resume, stop_at=stop_at, seed=seed, save_every=save_every, val_every=val_every, log_every=log_every,
            val_frac=val_frac, frame_stride=frame_stride, color_jitter=color_jitter, random_shift=random_shift,
            state_noise=state_noise, router_jitter=router_jitter,
            keep=keep, device=device, precision=precision, threads=threads, progress=not as_json,
            command=shlex.join(["dexmode", *sys.argv[1:]]),
        )  # fmt: skip
        trainer = Trainer(args)
        if (why := check_capacity(trainer.cfg)) and trainer.dist.main:
            typer.secho(f"warning: {why}", fg=typer.colors.YELLOW, err=True)
        summary = trainer.run()
        trainer.close()
    except (DexmodeError, UnknownNameError, ValueError, OSError) as exc:
        typer.secho(f"error: {exc}", fg=typer.colors.RED, err=True)
        raise typer.Exit(1) from None
    if as_json and trainer.dist.main:
        typer.echo(json.dumps(summary))

"""Run setup: the arguments, the process group (torchrun), the model (fresh, ``--init-from``) and the data split."""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from services.vla_server.training.lerobot_data import DatasetError, LeRobotSource, TrainDataset


@dataclass(frozen=True)
class TrainArgs:
    """Everything a run is given (the CLI's options); ``batch_size`` is per process."""

    dataset: Path
    preset: str
    out: Path
    steps: int = 60_000
    batch_size: int = 32
    lr: float = 2.5e-5
    warmup_steps: int = 1000
    min_lr_ratio: float = 0.1
    weight_decay: float = 1e-10
    grad_clip: float = 1.0
    ablation: str = "none"
    key_map: dict[str, str] = field(default_factory=dict)
    init_from: Path | None = None
    resume: bool = False
    stop_at: int | None = None
    """Stop (with a checkpoint) after this step, as a preempted or time-sliced job does; ``--resume`` goes on."""
    seed: int = 0
    save_every: int = 1000
    val_every: int = 0
    """0 = at every checkpoint."""
    log_every: int = 10
    val_frac: float = 0.1
    val_samples: int = 256
    frame_stride: int = 1
    color_jitter: bool = True
    random_shift: int = 0
    """Pixels each training view is shifted by at most (0: none)."""
    state_noise: float = 0.0
    """Std of the Gaussian noise on the training state, in its own units (rad; 0: none)."""
    router_jitter: float | None = None
    """None = the preset's."""
    keep: int = 3
    device: str = "auto"
    precision: str = "auto"
    """auto = bf16 autocast on CUDA, fp32 on CPU."""
    threads: int = 1
    progress: bool = True
    command: str = ""


@dataclass(frozen=True)
class Dist:
    """This process's place in the run (world 1 without torchrun)."""

    rank: int
    world: int
    device: torch.device

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: str) -> Dist:
    """From torchrun's env vars: gloo on CPU, NCCL on CUDA; one process otherwise."""
    import torch.distributed as dist

    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    use_cuda = device == "cuda" or (device == "auto" and torch.cuda.is_available())
    dev = torch.device(f"cuda:{local}" if use_cuda else "cpu")
    if use_cuda:
        torch.cuda.set_device(dev)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    return Dist(rank, world, dev)


def model_config(args: TrainArgs) -> Any:
    """The preset with the ablation's flags (and ``--router-jitter``)."""
    from services.vla_server.model.config import get_preset
    from services.vla_server.training.recipe import get_ablation

    cfg = get_preset(args.preset, **get_ablation(args.ablation).overrides)
    if args.router_jitter is not None:
        cfg = dataclasses.replace(cfg, mode=dataclasses.replace(cfg.mode, router_jitter=args.router_jitter))
    return cfg


def build_model(cfg: Any, init_from: Path | None) -> tuple[Any, dict[str, Any]]:
    """A fresh model, or one starting from a checkpoint / LeRobot pi0 weights; returns it and the parent's record.

    Tensors whose names and shapes match are copied; the rest (e.g. MoDE on a pi0 parent) start fresh.
    """
    from safetensors.torch import load_file

    from services.vla_server.model.checkpoint import CONFIG, WEIGHTS, checkpoint_id
    from services.vla_server.model.pi0 import ModeVLA

    model = ModeVLA(cfg)
    if init_from is None:
        return model, {}
    weights = Path(init_from) / WEIGHTS
    if not weights.is_file():
        raise DatasetError(f"--init-from {init_from}: no {WEIGHTS}")
    state = load_file(str(weights))
    if not (Path(init_from) / CONFIG).is_file():  # published pi0 (LeRobot layout): the explicit key map
        from services.vla_server.model.lerobot_import import import_lerobot_pi0

        state = import_lerobot_pi0(state, cfg)[0].state_dict()
    own = model.state_dict()
    bad = [k for k, v in state.items() if k in own and own[k].shape != v.shape]
    if bad:
        raise DatasetError(f"--init-from: {bad[0]} is {list(state[bad[0]].shape)}, ours {list(own[bad[0]].shape)}")
    copied = {k: v for k, v in state.items() if k in own}
    model.load_state_dict(copied, strict=False)
    fresh = sorted(set(own) - set(copied))
    return model, {"path": str(init_from), "checkpoint_id": checkpoint_id(init_from), "fresh_tensors": len(fresh)}


def split_episodes(n: int, val_frac: float) -> tuple[list[int], list[int]]:
    """Held-out validation by episode: the last ``round(frac·n)`` (at least 1 when n ≥ 2 and frac > 0)."""
    n_val = 0 if n < 2 or val_frac <= 0 else max(1, min(n - 1, round(val_frac * n)))
    return list(range(n - n_val)), list(range(n - n_val, n))


def datasets(args: TrainArgs, cfg: Any, tokenizer: Any) -> tuple[LeRobotSource, TrainDataset, TrainDataset | None]:
    """Check the dataset against the model, read it and split it (train, val) by episode."""
    source = LeRobotSource(args.dataset, args.key_map)
    source.check(cfg)
    norm = source.norm_stats()
    episodes = source.episodes()
    tr, va = split_episodes(len(episodes), args.val_frac)
    train = TrainDataset(source, [episodes[i] for i in tr], cfg, norm, tokenizer, args.frame_stride)
    val = TrainDataset(source, [episodes[i] for i in va], cfg, norm, tokenizer, args.frame_stride) if va else None
    return source, train, val

"""Checkpoints: ``model.safetensors`` (weights, dtype preserved) + ``config.json`` (the ModelConfig).

A round trip is bit-exact. ``checkpoint_id`` is a short content hash of the weights file, stable across
machines, for telemetry and ``GetMetadata``.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import TYPE_CHECKING

import torch

from services.common.errors import NotFoundError
from services.vla_server.model.config import ModelConfig

if TYPE_CHECKING:
    from services.vla_server.model.pi0 import ModeVLA

WEIGHTS = "model.safetensors"
CONFIG = "config.json"
FORMAT_VERSION = 1


def save_checkpoint(model: ModeVLA, directory: str | Path, extra: dict | None = None) -> Path:
    """Write weights and config to ``directory`` (created); returns the directory."""
    from safetensors.torch import save_file

    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    save_file(tensors, str(out / WEIGHTS), metadata={"format_version": str(FORMAT_VERSION)})
    doc = {"format_version": FORMAT_VERSION, "model": model.config.to_dict(), "extra": extra or {}}
    (out / CONFIG).write_text(json.dumps(doc, indent=2, sort_keys=True))
    return out


def read_config(directory: str | Path) -> ModelConfig:
    path = Path(directory) / CONFIG
    if not path.is_file():
        raise NotFoundError(f"no checkpoint config at {path}")
    return ModelConfig.from_dict(json.loads(path.read_text())["model"])


def checkpoint_id(directory: str | Path) -> str:
    h = hashlib.sha256()
    with open(Path(directory) / WEIGHTS, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()[:12]


def load_checkpoint(directory: str | Path, device: torch.device | str = "cpu") -> ModeVLA:
    """Rebuild the model from ``config.json`` and load the weights strictly; returned in eval mode."""
    from safetensors.torch import load_file

    from services.vla_server.model.pi0 import ModeVLA

    cfg = read_config(directory)
    weights = Path(directory) / WEIGHTS
    if not weights.is_file():
        raise NotFoundError(f"no checkpoint weights at {weights}")
    state = load_file(str(weights), device=str(device))
    with torch.device("meta"):
        model = ModeVLA(cfg)
    model.load_state_dict(state, strict=True, assign=True)
    if model.mode is not None:
        model.mode.make_buffers(device)  # non-persistent tables are rebuilt, not stored
    return model.eval()


def load_model(path: str | Path, device: torch.device | str = "cpu") -> ModeVLA:
    """Alias of :func:`load_checkpoint`."""
    return load_checkpoint(path, device)

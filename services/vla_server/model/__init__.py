"""MoDE-VLA in PyTorch (DESIGN §6): pi0 backbone + Mixture-of-Dexterous-Experts.

from services.vla_server.model import ModelInputs, build_model, make_tokenizer
model = build_model("tiny").eval()
actions = model.sample_actions(ModelInputs.from_observations(obs, make_tokenizer(model.config), model.config))
"""

from __future__ import annotations

from typing import Any

import torch

from services.vla_server.model.checkpoint import load_checkpoint, load_model, save_checkpoint
from services.vla_server.model.config import GemmaConfig, MoDEConfig, ModelConfig, VisionConfig, get_preset
from services.vla_server.model.observation import ModelInputs
from services.vla_server.model.pi0 import ModeVLA
from services.vla_server.model.tokenizer import ByteTokenizer, SentencePieceTokenizer, make_tokenizer


def build_model(
    preset_or_config: str | ModelConfig,
    *,
    device: torch.device | str | None = None,
    dtype: torch.dtype | None = None,
    **overrides: Any,
) -> ModeVLA:
    """A freshly initialised model from a preset name or a config; ``overrides`` replace config fields."""
    import dataclasses

    if isinstance(preset_or_config, str):
        cfg = get_preset(preset_or_config, **overrides)
    else:
        cfg = dataclasses.replace(preset_or_config, **overrides) if overrides else preset_or_config
    model = ModeVLA(cfg)
    if device is not None or dtype is not None:
        model = model.to(device=device, dtype=dtype)
    return model


__all__ = [
    "ByteTokenizer",
    "GemmaConfig",
    "ModeVLA",
    "ModelConfig",
    "ModelInputs",
    "MoDEConfig",
    "SentencePieceTokenizer",
    "VisionConfig",
    "build_model",
    "get_preset",
    "load_checkpoint",
    "load_model",
    "make_tokenizer",
    "save_checkpoint",
]

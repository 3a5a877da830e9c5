"""``build_model``: a freshly initialised MoDE-VLA from a preset name or a config."""

from __future__ import annotations

from typing import Any

import torch

from services.vla_server.model.config import ModelConfig, get_preset
from services.vla_server.model.pi0 import ModeVLA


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

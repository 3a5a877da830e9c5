"""MoDE-VLA in PyTorch (DESIGN §6): pi0 backbone + Mixture-of-Dexterous-Experts.

from services.vla_server.model import ModelInputs, build_model, make_tokenizer
model = build_model("tiny").eval()
actions = model.sample_actions(ModelInputs.from_observations(obs, make_tokenizer(model.config), model.config))

Exports resolve lazily (PEP 562), so importing a light submodule such as ``model.cli`` or
``model.config`` does not import torch: ``dexmode --help`` stays fast.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

_EXPORTS: dict[str, str] = {
    "load_checkpoint": "checkpoint",
    "load_model": "checkpoint",
    "save_checkpoint": "checkpoint",
    "GemmaConfig": "config",
    "MoDEConfig": "config",
    "ModelConfig": "config",
    "VisionConfig": "config",
    "get_preset": "config",
    "ModelInputs": "observation",
    "ModeVLA": "pi0",
    "ByteTokenizer": "tokenizer",
    "SentencePieceTokenizer": "tokenizer",
    "make_tokenizer": "tokenizer",
    "build_model": "factory",
}

if TYPE_CHECKING:
    from services.vla_server.model.checkpoint import load_checkpoint, load_model, save_checkpoint
    from services.vla_server.model.config import GemmaConfig, MoDEConfig, ModelConfig, VisionConfig, get_preset
    from services.vla_server.model.factory import build_model
    from services.vla_server.model.observation import ModelInputs
    from services.vla_server.model.pi0 import ModeVLA
    from services.vla_server.model.tokenizer import ByteTokenizer, SentencePieceTokenizer, make_tokenizer


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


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

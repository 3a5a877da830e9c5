"""Everything the engine needs from a checkpoint directory or a preset: model, tokenizer, id, stats."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from services.vla_server.normalize import NormStats, load_norm_stats


@dataclass(frozen=True)
class LoadedModel:
    """A model ready to serve, with what travels beside it."""

    model: Any  # ModeVLA
    tokenizer: Any
    checkpoint_id: str
    preset: str
    norm: NormStats


def load_for_serving(
    preset: str = "tiny",
    checkpoint: str | None = None,
    *,
    device: str = "cpu",
    dtype: str = "auto",
    seed: int = 0,
    **overrides: Any,
) -> LoadedModel:
    """From a checkpoint directory, or from a preset with seeded random weights.

    A checkpoint's id is ``{directory name}-{content hash}``, so two trainings written to the same place
    are told apart; a preset's is ``{preset}-init-seed{seed}`` (the same on every replica).
    """
    from services.vla_server import model as vla_model
    from services.vla_server.model.checkpoint import checkpoint_id as content_hash

    if checkpoint:
        model = vla_model.load_checkpoint(checkpoint, device=device)
        ckpt_id = f"{Path(checkpoint).resolve().name}-{content_hash(checkpoint)}"
        preset = getattr(model.config, "name", "") or preset
    else:
        with torch.random.fork_rng(devices=[]):  # leave the caller's global RNG alone
            torch.manual_seed(seed)
            model = vla_model.build_model(preset, **overrides)
        ckpt_id = f"{preset}-init-seed{seed}"
    model = model.to(device=device, dtype=torch_dtype(dtype, device))
    tokenizer = vla_model.make_tokenizer(model.config, path=tokenizer_path(checkpoint))
    return LoadedModel(model, tokenizer, ckpt_id, preset, load_norm_stats(checkpoint))


def torch_dtype(name: str, device: str) -> torch.dtype:
    """``auto`` = bf16 on CUDA, fp32 elsewhere; otherwise a named float dtype."""
    if name == "auto":
        return torch.bfloat16 if str(device).startswith("cuda") else torch.float32
    table = {"float32": torch.float32, "fp32": torch.float32, "bfloat16": torch.bfloat16, "bf16": torch.bfloat16}
    table |= {"float16": torch.float16, "fp16": torch.float16}
    if name not in table:
        raise ValueError(f"unknown dtype {name!r}; expected auto or one of {sorted(table)}")
    return table[name]


def tokenizer_path(checkpoint: str | None) -> str | None:
    """The tokenizer file a checkpoint was trained with, or None for the byte tokenizer.

    A checkpoint records its tokenizer (``extra.tokenizer``: ``{"kind": "byte"}`` or ``{"kind":
    "sentencepiece", "file": ...}``); one without a record uses a ``tokenizer.model`` beside it if there is one.

    Raises:
        NotFoundError: the recorded file is missing, or a checkpoint with a vocabulary larger than the byte
            tokenizer's has no tokenizer at all (its prompts would be garbage).
    """
    import json

    from services.common.errors import NotFoundError
    from services.vla_server.model.hub_import import find_tokenizer
    from services.vla_server.model.tokenizer import ByteTokenizer

    if not checkpoint:
        return None
    doc = json.loads((Path(checkpoint) / "config.json").read_text())
    record = (doc.get("extra") or {}).get("tokenizer")
    if record is not None:
        if record.get("kind") == "byte":
            return None
        path = Path(checkpoint) / str(record.get("file", ""))
        if not path.is_file():
            raise NotFoundError(f"{checkpoint}: trained with tokenizer {record.get('file')!r}, which is not there")
        return str(path)
    found = find_tokenizer(checkpoint)
    if found is None and int(doc["model"].get("vocab_size", 0)) > ByteTokenizer.vocab_size:
        raise NotFoundError(f"{checkpoint}: no tokenizer.model for its {doc['model']['vocab_size']}-token vocabulary")
    return str(found) if found else None

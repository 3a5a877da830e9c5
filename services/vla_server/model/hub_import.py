"""Published pi0 weights in the Hub layout → a MoDE-VLA checkpoint, with its tokenizer.

A source is a ``model.safetensors`` file, or a directory holding ``model.safetensors`` or sharded weights with
``model.safetensors.index.json`` (its ``weight_map`` names each tensor's shard), a ``config.json`` and, when it
ships one, the PaliGemma SentencePiece tokenizer (``tokenizer.model``). The checkpoint records its tokenizer
(``extra.tokenizer``), and the tokenizer file travels into the checkpoint directory.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from torch import Tensor

from services.common.errors import NotFoundError, ValidationError

INDEX = "model.safetensors.index.json"
WEIGHTS = "model.safetensors"
TOKENIZER_FILES = ("tokenizer.model",)
"""Tokenizer files a source or checkpoint may carry (SentencePiece), in the order they are looked for."""


def weight_files(source: str | Path) -> list[Path]:
    """The safetensors files of ``source`` (a file, or a directory with one file or an index of shards)."""
    src = Path(source)
    if src.is_file():
        return [src]
    if not src.is_dir():
        raise NotFoundError(f"no weights at {src}")
    if (src / INDEX).is_file():
        weight_map = json.loads((src / INDEX).read_text()).get("weight_map")
        if not isinstance(weight_map, dict) or not weight_map:
            raise ValidationError(INDEX, f"{src / INDEX} has no weight_map")
        shards = [src / name for name in sorted(set(weight_map.values()))]
        missing = [s.name for s in shards if not s.is_file()]
        if missing:
            raise NotFoundError(f"{src}: shards named by {INDEX} are missing: {', '.join(missing)}")
        return shards
    if (src / WEIGHTS).is_file():
        return [src / WEIGHTS]
    raise NotFoundError(f"{src} holds neither {WEIGHTS} nor {INDEX}")


def load_weights(source: str | Path, progress: bool = True) -> dict[str, Tensor]:
    """Every tensor of ``source``, shard by shard (a progress bar over the bytes read)."""
    from safetensors.torch import load_file
    from tqdm import tqdm

    files = weight_files(source)
    out: dict[str, Tensor] = {}
    with tqdm(total=sum(f.stat().st_size for f in files), unit="B", unit_scale=True, disable=not progress) as bar:
        for f in files:
            part = load_file(str(f))
            clash = sorted(set(part) & set(out))
            if clash:
                raise ValidationError("weights", f"{f.name} repeats tensors of an earlier shard: {clash[:3]}")
            out.update(part)
            bar.update(f.stat().st_size)
    return out


def find_tokenizer(*places: str | Path | None) -> Path | None:
    """The first tokenizer file in ``places`` (a file, or a directory holding one of :data:`TOKENIZER_FILES`)."""
    for place in places:
        if place is None:
            continue
        p = Path(place)
        if p.is_file() and p.name in TOKENIZER_FILES:
            return p
        for name in TOKENIZER_FILES if p.is_dir() else ():
            if (p / name).is_file():
                return p / name
    return None


def tokenizer_record(path: Path | None) -> dict[str, Any]:
    """What a checkpoint says of its tokenizer: the file and its hash, or the byte tokenizer."""
    if path is None:
        return {"kind": "byte"}
    return {"kind": "sentencepiece", "file": path.name, "sha256": hashlib.sha256(path.read_bytes()).hexdigest()}


def copy_tokenizer(path: Path | None, checkpoint: str | Path) -> dict[str, Any]:
    """Copy the tokenizer file into ``checkpoint`` (when there is one); returns its record."""
    if path is not None and path.resolve() != (Path(checkpoint) / path.name).resolve():
        shutil.copy(path, Path(checkpoint) / path.name)
    return tokenizer_record(path)


def source_config(source: str | Path) -> Mapping[str, Any]:
    """The source directory's ``config.json`` ({} for a bare weights file or none)."""
    src = Path(source)
    path = src / "config.json" if src.is_dir() else src.with_name("config.json")
    try:
        return dict(json.loads(path.read_text()))
    except (OSError, ValueError):
        return {}

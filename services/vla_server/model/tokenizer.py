"""Prompt tokenizers: PaliGemma's SentencePiece model for real weights, a byte-level one for tiny/small.

Both follow openpi's ``PaligemmaTokenizer``: clean the prompt, ``[BOS] prompt "\\n"``, truncate or pad to
the preset's ``max_token_len`` with pad id 0, and return a validity mask.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Protocol, runtime_checkable

import torch
from jaxtyping import Bool, Int
from torch import Tensor

from services.common.errors import ValidationError
from services.vla_server.model.config import ModelConfig

PAD_ID = 0


def clean_prompt(prompt: str) -> str:
    """openpi's cleaning: strip, underscores and newlines to spaces; an empty prompt is an error."""
    if not isinstance(prompt, str):
        raise ValidationError("prompt", f"expected str, got {type(prompt).__name__}")
    cleaned = prompt.strip().replace("_", " ").replace("\n", " ")
    if not cleaned:
        raise ValidationError("prompt", "empty prompt")
    return cleaned


@runtime_checkable
class Tokenizer(Protocol):
    max_len: int
    vocab_size: int

    def encode(self, prompt: str) -> list[int]: ...


def _pad(ids: list[int], max_len: int) -> tuple[list[int], list[bool]]:
    ids = ids[:max_len]
    n = len(ids)
    return ids + [PAD_ID] * (max_len - n), [True] * n + [False] * (max_len - n)


def encode_batch(tok: Tokenizer, prompts: Sequence[str]) -> tuple[Int[Tensor, "b l"], Bool[Tensor, "b l"]]:
    """Tokens ``[b, max_len]`` int64 and mask ``[b, max_len]`` bool (True = real token)."""
    rows = [_pad(tok.encode(p), tok.max_len) for p in prompts]
    ids = torch.tensor([r[0] for r in rows], dtype=torch.int64).reshape(len(rows), tok.max_len)
    mask = torch.tensor([r[1] for r in rows], dtype=torch.bool).reshape(len(rows), tok.max_len)
    return ids, mask


class ByteTokenizer:
    """Dependency-free: id 0 pad, 1 BOS, 2 EOS (unused), 3 + byte for each UTF-8 byte (vocab 259)."""

    BOS, EOS, OFFSET = 1, 2, 3
    vocab_size = 259

    def __init__(self, max_len: int) -> None:
        self.max_len = max_len

    def encode(self, prompt: str) -> list[int]:
        data = (clean_prompt(prompt) + "\n").encode("utf-8")
        return [self.BOS] + [self.OFFSET + b for b in data]

    def __call__(self, prompts: Sequence[str]) -> tuple[Tensor, Tensor]:
        return encode_batch(self, prompts)


class SentencePieceTokenizer:
    """PaliGemma's SentencePiece model (``paligemma_tokenizer.model``, vocab 257,152)."""

    def __init__(self, model_path: str | Path, max_len: int) -> None:
        import sentencepiece

        self.max_len = max_len
        self._sp = sentencepiece.SentencePieceProcessor(model_file=str(model_path))
        self.vocab_size = int(self._sp.get_piece_size())

    def encode(self, prompt: str) -> list[int]:
        return list(self._sp.encode(clean_prompt(prompt), add_bos=True)) + list(self._sp.encode("\n"))

    def __call__(self, prompts: Sequence[str]) -> tuple[Tensor, Tensor]:
        return encode_batch(self, prompts)


def make_tokenizer(cfg: ModelConfig, path: str | Path | None = None) -> ByteTokenizer | SentencePieceTokenizer:
    """SentencePiece when a model file is given, the byte tokenizer otherwise."""
    tok: ByteTokenizer | SentencePieceTokenizer
    tok = SentencePieceTokenizer(path, cfg.max_token_len) if path is not None else ByteTokenizer(cfg.max_token_len)
    if tok.vocab_size > cfg.vocab_size:
        raise ValueError(f"tokenizer vocab {tok.vocab_size} exceeds the model's embedding table {cfg.vocab_size}")
    return tok

"""Real-time chunking inputs (DESIGN §3): the previous chunk's not-yet-executed tail and the expected delay.

While a request is in flight the robot keeps executing the previous chunk. ``tail[j]`` is the action the
robot has for tick ``obs.step + j``; the first ``delay`` of them run before the new chunk can arrive, so the
new chunk must agree with them exactly, and should blend into the rest of the tail rather than jump. The
model realizes that by inpainting (``ModeVLA.sample_actions(prefix=..., prefix_weight=...)``) with the
weights below: 1 over the delay, then a linear ramp down to 0 across the rest of the tail, 0 beyond it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from services.common import embodiment as emb
from services.common.errors import ValidationError

if TYPE_CHECKING:
    from services.vla_server.normalize import NormStats


@dataclass(frozen=True)
class ChunkPrefix:
    """A validated real-time-chunking constraint.

    Attributes:
        tail: ``[k, 64]`` float32 actions in robot units, ``1 <= k <= H``.
        delay: steps of the tail that execute before the new chunk arrives, ``0 <= delay <= k``.
    """

    tail: np.ndarray
    delay: int

    def weights(self, horizon: int) -> np.ndarray:
        """``[horizon]`` inpainting weights: 1 over the delay, a ramp to 0 over the rest of the tail, then 0."""
        k, d = len(self.tail), self.delay
        w = np.zeros(horizon, dtype=np.float32)
        w[:d] = 1.0
        if k > d:
            w[d:k] = (k - np.arange(d, k)) / (k - d + 1)
        return w

    def padded(self, horizon: int) -> np.ndarray:
        """``[horizon, 64]``: the tail, then its last action repeated (weight 0 there, any finite value)."""
        out = np.repeat(self.tail[-1:], horizon, axis=0)
        out[: len(self.tail)] = self.tail
        return out


def parse_prefix(tail: np.ndarray | None, delay: int, horizon: int) -> ChunkPrefix | None:
    """Validate what a request carried; None when it carried no tail (a delay alone is meaningless)."""
    if tail is None or tail.size == 0:
        if delay:
            raise ValidationError("expected_delay_steps", "given without previous_tail")
        return None
    arr = np.asarray(tail)
    if arr.ndim != 2 or arr.shape[1] != emb.ACTION_DIM or not 1 <= arr.shape[0] <= horizon:
        raise ValidationError(
            "previous_tail", f"expected [k, {emb.ACTION_DIM}] with 1 <= k <= {horizon}, got {list(arr.shape)}"
        )
    arr = arr.astype(np.float32)
    if not np.isfinite(arr).all():
        raise ValidationError("previous_tail", "contains NaN or Inf")
    if not 0 <= int(delay) <= arr.shape[0]:
        raise ValidationError("expected_delay_steps", f"expected 0..{arr.shape[0]} (the tail's length), got {delay}")
    return ChunkPrefix(arr, int(delay))


def batch_prefixes(
    prefixes: Sequence[ChunkPrefix | None], horizon: int, norm: NormStats | None
) -> tuple[np.ndarray, np.ndarray]:
    """``[B, H, 64]`` tails in model units and ``[B, H]`` weights; a request without a prefix gets weight 0."""
    tails = np.zeros((len(prefixes), horizon, emb.ACTION_DIM), np.float32)
    weights = np.zeros((len(prefixes), horizon), np.float32)
    for i, p in enumerate(prefixes):
        if p is not None:
            tails[i], weights[i] = p.padded(horizon), p.weights(horizon)
    if norm is not None:
        tails = norm.normalize("actions", tails).astype(np.float32)
    return tails, weights

"""Action chunks on the loop's time line: alignment to the arrival tick and optional temporal ensembling.

Convention: a chunk answering the observation of tick ``s`` holds ``actions[k]`` for tick ``s + k``.
When it arrives at tick ``t > s``, actions for ticks ``< t`` have already passed and are dropped.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from services.common.types import ActionChunk


@dataclass(frozen=True)
class AlignedChunk:
    """A chunk placed on the loop's tick line.

    Attributes:
        actions: ``[H, 64]`` actions; ``actions[k]`` is for tick ``start + k``.
        start: the tick of the observation the chunk answers.
        arrival: the first tick it may be used at (earlier actions are dropped).
        latency_ms: measured request round trip.
    """

    actions: np.ndarray
    start: int
    arrival: int
    latency_ms: float = 0.0

    @property
    def end(self) -> int:
        """One past the last tick this chunk covers."""
        return self.start + int(self.actions.shape[0])

    def covers(self, step: int) -> bool:
        return max(self.start, self.arrival) <= step < self.end


class ChunkBuffer:
    """The chunks the loop executes from; only the loop thread touches it.

    Args:
        ensemble: average the actions of every live chunk covering a tick (ACT-style temporal
            ensembling) instead of using only the newest chunk.
        ensemble_decay: weight ``exp(-decay * i)`` for the i-th newest chunk (0 = newest).
        keep: how many chunks are kept for ensembling.
    """

    def __init__(self, ensemble: bool = False, ensemble_decay: float = 0.1, keep: int = 4) -> None:
        self.ensemble = ensemble
        self.decay = ensemble_decay
        self._chunks: deque[AlignedChunk] = deque(maxlen=max(1, keep))

    def push(self, chunk: ActionChunk, arrival: int, latency_ms: float = 0.0) -> AlignedChunk:
        """Place ``chunk`` on the tick line; it is usable from tick ``arrival`` on."""
        aligned = AlignedChunk(np.asarray(chunk.actions), int(chunk.step), int(arrival), latency_ms)
        self._chunks.append(aligned)
        return aligned

    def clear(self) -> None:
        """Forget every chunk (the VLA is gone: never execute a stale plan)."""
        self._chunks.clear()

    @property
    def newest(self) -> AlignedChunk | None:
        return self._chunks[-1] if self._chunks else None

    def remaining(self, step: int) -> int:
        """Actions the newest chunk still holds for ticks ``>= step``."""
        c = self.newest
        return 0 if c is None else max(0, c.end - max(step, c.start))

    def tail(self, step: int) -> np.ndarray | None:
        """``[k, 64]``: what the newest chunk still holds for ticks ``step, step + 1, ...`` (None when nothing).

        This is the ``previous_tail`` of a real-time-chunking request for an observation taken at ``step``.
        """
        c = self.newest
        if c is None or self.remaining(step) == 0:
            return None
        return c.actions[max(step, c.start) - c.start :]

    def action_for(self, step: int) -> np.ndarray | None:
        """The ``[64]`` action for tick ``step``, or None when no chunk covers it."""
        live = [c for c in reversed(self._chunks) if c.covers(step)]
        if not live:
            return None
        if not self.ensemble:
            return live[0].actions[step - live[0].start]
        weights = np.array([math.exp(-self.decay * i) for i in range(len(live))], dtype=np.float64)
        stacked = np.stack([c.actions[step - c.start] for c in live]).astype(np.float64)
        return (weights[:, None] * stacked).sum(0).astype(np.float32) / np.float32(weights.sum())

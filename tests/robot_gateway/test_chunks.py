"""Chunk alignment (actions for passed ticks are dropped) and temporal ensembling, by hand."""

from __future__ import annotations

import numpy as np

from services.common import embodiment as emb
from services.common.types import ActionChunk
from services.robot_gateway.chunks import ChunkBuffer


def chunk(step: int, value0: float, h: int = 10) -> ActionChunk:
    """actions[k] = value0 + k in every dimension (trigger 0)."""
    a = np.zeros((h, emb.ACTION_DIM), dtype=np.float32) + (value0 + np.arange(h, dtype=np.float32))[:, None]
    a[:, emb.TRIGGER] = 0.0
    return ActionChunk(a, step=step)


def test_alignment_drops_passed_ticks() -> None:
    buf = ChunkBuffer()
    buf.push(chunk(step=100, value0=0.0), arrival=103)  # observation at 100, arrived at 103
    assert buf.action_for(102) is None  # already passed when it arrived
    assert buf.action_for(103)[0] == 3.0  # actions[3] is for tick 103
    assert buf.action_for(109)[0] == 9.0
    assert buf.action_for(110) is None
    assert buf.remaining(103) == 7 and buf.remaining(110) == 0


def test_newer_chunk_takes_over_and_lockstep_future_arrival() -> None:
    buf = ChunkBuffer()
    buf.push(chunk(0, 0.0), arrival=1)
    buf.push(chunk(5, 100.0), arrival=8)  # lockstep: placed 3 ticks after its observation
    assert buf.action_for(7)[0] == 7.0  # the old chunk until the new one arrives
    assert buf.action_for(8)[0] == 103.0


def test_clear_forgets_everything() -> None:
    buf = ChunkBuffer()
    buf.push(chunk(0, 0.0), arrival=0)
    buf.clear()
    assert buf.action_for(1) is None and buf.remaining(1) == 0


def test_temporal_ensemble_weights() -> None:
    buf = ChunkBuffer(ensemble=True, ensemble_decay=np.log(2.0))  # weights 1 (newest), 1/2 (older)
    buf.push(chunk(0, 0.0), arrival=0)
    buf.push(chunk(4, 100.0), arrival=5)
    # tick 6: old chunk says 6, new chunk says 102; (1*102 + 0.5*6) / 1.5 = 70
    assert np.isclose(buf.action_for(6)[0], 70.0)
    assert buf.action_for(3)[0] == 3.0  # only the old chunk covers tick 3

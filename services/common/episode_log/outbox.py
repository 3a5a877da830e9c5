"""``Outbox``: the records of one episode on their way to Redis, shared by the writer and its drain thread.

The writer's callers put records in; the drain thread (``drain.Drainer``) takes them out. Both
hold the same ``Outbox`` and neither reaches into the other. Records leave in the order they
came in: the in-memory queue while Redis keeps up, the spill file once it does not (see ``spill``).
"""

from __future__ import annotations

import threading
from collections import deque

from services.common.episode_log.ops import Op, pack_op
from services.common.episode_log.spill import SpillLog


class Outbox:
    """Queue, spill and counters of one episode; ``lock`` guards ``queue``, ``spilling`` and ``submitted``.

    Args:
        spill: the episode's spill log; leftover records in it (an earlier run's) go out first.
        queue_size: most records held in memory before new ones go to the spill.
    """

    def __init__(self, spill: SpillLog, queue_size: int) -> None:
        self.lock = threading.Lock()
        self.queue: deque[tuple[int, Op]] = deque()
        """``(seq, op)`` in append order, oldest first; all of it is newer than the spill when not spilling."""
        self.spill = spill
        self.spilling = len(spill) > 0
        """True while records go to the spill; cleared by the drain thread once the spill is replayed."""
        self.submitted = len(spill)
        """Records accepted so far, counting leftovers found on disk."""
        self.queue_size = queue_size

    def put(self, seq: int, op: Op) -> None:
        """Queue ``op``, or spill it when the queue is full or Redis is away. Caller holds ``lock``.

        Raises:
            OSError: it had to spill and the disk refused.
        """
        if not self.spilling and len(self.queue) < self.queue_size:
            self.queue.append((seq, op))
        else:
            self.spilling = True  # from now on newer records go after the spill, keeping order
            self.spill.append(seq, pack_op(op))
        self.submitted += 1

    def take_memory(self) -> list[tuple[int, Op]]:
        """Empty the in-memory queue and return what it held, oldest first. Caller holds ``lock``."""
        held = list(self.queue)
        self.queue.clear()
        return held

    def spill_memory(self, held: list[tuple[int, Op]]) -> None:
        """Write ``held`` (older than everything on disk) to the spill as its new oldest segment, fsynced."""
        if held:
            self.spill.prepend(held[0][0], [pack_op(op) for _, op in held])

    def where(self) -> str:
        """Where pending records are, in a few words."""
        return f"{self.spill.pending} spilled in {self.spill.dir}, {len(self.queue)} in memory"

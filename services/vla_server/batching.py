"""Dynamic batching for the VLA engine (DESIGN §3): the Triton / Ray Serve policy, on one event loop.

A batch closes at ``max_batch`` requests or ``max_delay_s`` after its first request arrived, whichever comes
first. Requests that were cancelled or whose deadline passed in the queue are dropped before compute; the
rest are grouped by Euler step count (one model call per group). A batched call that fails is retried one
request at a time, so one bad input never fails the robots batched with it.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from services.common.types import Observation
    from services.vla_server.rtc import ChunkPrefix

log = logging.getLogger(__name__)


@dataclass
class Pending:
    """One queued request; the compute function fills ``result`` or ``error``."""

    obs: Observation
    seed: int
    num_steps: int
    deadline: float | None  # time.monotonic() seconds
    t_enqueue: float
    prefix: ChunkPrefix | None = None
    future: asyncio.Future[Any] | None = None
    result: Any = field(default=None, repr=False)
    error: Exception | None = None


class DynamicBatcher:
    """Forms batches from a queue and runs them through ``compute`` (an awaitable over a list of requests).

    Args:
        max_batch: most requests per batch.
        max_delay_s: longest a batch waits for company after its first request arrived.
        compute: runs one model call over its requests (on the engine's worker), filling result/error.
    """

    def __init__(self, max_batch: int, max_delay_s: float, compute: Callable[[list[Pending]], Awaitable[None]]):
        self.max_batch, self.max_delay_s, self.compute = max_batch, max_delay_s, compute

    async def run(
        self,
        queue: asyncio.Queue[Pending | None],
        on_batch: Callable[[int], None] = lambda n: None,
        on_drop: Callable[[str], None] = lambda reason: None,
    ) -> None:
        """Serve ``queue`` until a ``None`` arrives (the requests before it are still served)."""
        stopping = False
        while not stopping:
            first = await queue.get()
            if first is None:
                break
            batch = [first]
            close_at = first.t_enqueue + self.max_delay_s
            while len(batch) < self.max_batch:
                wait = close_at - time.monotonic()
                try:
                    nxt = queue.get_nowait() if wait <= 0 else await asyncio.wait_for(queue.get(), wait)
                except (asyncio.QueueEmpty, TimeoutError):
                    break
                if nxt is None:
                    stopping = True
                    break
                batch.append(nxt)
            on_batch(len(batch))
            try:
                await self._run_batch(batch, on_drop)
            except Exception as exc:  # never let one bad batch kill the loop that every request waits on
                log.exception("batch failed")
                for item in batch:
                    if item.future is not None and not item.future.done():
                        item.future.set_exception(exc)

    async def _run_batch(self, batch: list[Pending], on_drop: Callable[[str], None]) -> None:
        now = time.monotonic()
        live: list[Pending] = []
        for item in batch:
            assert item.future is not None
            if item.future.done():  # the caller went away (cancelled RPC)
                on_drop("cancelled")
            elif item.deadline is not None and item.deadline <= now:
                on_drop("deadline")
                item.future.set_exception(
                    TimeoutError(f"deadline passed after {1e3 * (now - item.t_enqueue):.1f} ms in the queue")
                )
            else:
                live.append(item)
        groups: dict[int, list[Pending]] = {}
        for item in live:
            groups.setdefault(item.num_steps, []).append(item)
        for group in groups.values():
            if len(group) == 1:
                await self._run_alone(group[0])
                continue
            try:
                await self.compute(group)
            except Exception:
                # Isolate the culprit: one bad request must not fail the robots batched with it.
                log.exception("batched model call failed; retrying its requests one by one")
                for item in group:
                    await self._run_alone(item)
                continue
            resolve(group)

    async def _run_alone(self, item: Pending) -> None:
        try:
            await self.compute([item])
        except Exception as exc:
            log.exception("model call failed")
            if item.future is not None and not item.future.done():
                item.future.set_exception(exc)
            return
        resolve([item])


def resolve(items: list[Pending]) -> None:
    """Complete each request's future with its result or error (skipping callers that went away)."""
    for item in items:
        if item.future is None or item.future.done():
            continue
        if item.error is not None:
            item.future.set_exception(item.error)
        elif item.result is not None:
            item.future.set_result(item.result)

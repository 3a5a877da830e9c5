"""The chunk scheduler (DESIGN §8): inference on its own thread, never on the loop thread.

The loop asks :meth:`ChunkScheduler.wants_observation` each tick; when the newest chunk holds
fewer than ``threshold`` actions (and no request is in flight, and no retry back-off is running)
it builds an observation and :meth:`submit`\\ s it. :meth:`poll` places arrived chunks on the tick
line: in real time at the tick they are picked up, in lockstep at ``submit tick + latency ticks``.
Each request gets a request id, bound while ``infer`` runs (the VLA client sends it as ``x-request-id``,
the server logs it) and written into the request's ``chunk`` or ``vla_error`` event.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from services.common.net import request_id_scope
from services.common.types import ActionChunk, Observation
from services.robot_gateway.chunks import ChunkBuffer

log = logging.getLogger(__name__)

InferFn = Callable[..., ActionChunk]
"""``infer(obs)`` → chunk; with real-time chunking ``infer(obs, previous_tail=..., expected_delay_steps=...)``.
Raises on any failure (dead server, deadline, bad answer)."""


@dataclass
class _Result:
    chunk: ActionChunk | None
    submit_step: int
    latency_s: float
    error: str = ""
    request_id: str = ""


@dataclass
class SchedulerStats:
    """Counters for metrics and the episode summary."""

    requests: int = 0
    chunks: int = 0
    failures: int = 0
    latencies_ms: deque[float] = field(default_factory=lambda: deque(maxlen=512))


def describe(exc: BaseException) -> str:
    """One line for the log: the gRPC status and details when there are some."""
    code, details = getattr(exc, "code", None), getattr(exc, "details", None)
    if callable(code) and callable(details):
        return f"{code().name}: {details()}"[:300]
    return f"{type(exc).__name__}: {exc}"[:300]


class ChunkScheduler:
    """Requests chunks on a worker thread and hands them to the loop.

    Args:
        infer: the chunk source (a VLA client call).
        threshold: request the next chunk when fewer actions than this remain.
        dt: control period (s), to convert latency into ticks.
        lockstep: block the loop on each request and place the chunk ``latency ticks`` later.
        fixed_latency_ticks: in lockstep, use this latency instead of the measured one.
        retry_s: back-off after a failed request, doubling up to ``max_retry_s``.
        real_time_chunking: send the unexecuted tail of the newest chunk and the expected delay in ticks with
            each request, so the next chunk starts on what the robot is doing (:mod:`services.vla_server.rtc`).
        episode_id: named in the log line of each request.
    """

    def __init__(
        self,
        infer: InferFn,
        threshold: int,
        dt: float,
        lockstep: bool = False,
        fixed_latency_ticks: int | None = None,
        retry_s: float = 0.1,
        max_retry_s: float = 1.0,
        lockstep_timeout_s: float = 30.0,
        real_time_chunking: bool = False,
        episode_id: str = "",
    ) -> None:
        self._infer = infer
        self.episode_id = episode_id
        self.threshold, self.dt, self.lockstep = threshold, dt, lockstep
        self.fixed_latency_ticks = fixed_latency_ticks
        self._retry0, self._retry_max, self._lock_timeout = retry_s, max_retry_s, lockstep_timeout_s
        self._retry = retry_s
        self._next_try = 0.0
        self.real_time_chunking = real_time_chunking
        self._requests: queue.Queue[tuple[Observation, int, dict[str, Any]] | None] = queue.Queue(maxsize=1)
        self._results: queue.Queue[_Result] = queue.Queue()
        self._in_flight = False
        self.alive = True
        """False after a failed request until the next success: the loop holds meanwhile."""
        self.stats = SchedulerStats()
        self._thread = threading.Thread(target=self._run, name="chunk-scheduler", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        """Stop the worker; an in-flight request is abandoned after ``timeout``."""
        self._requests.put(None)
        self._thread.join(timeout)

    def wants_observation(self, step: int, buffer: ChunkBuffer) -> bool:
        """True when the loop should build an observation and submit it this tick."""
        if self._in_flight or time.monotonic() < self._next_try:
            return False
        return buffer.remaining(step) < self.threshold

    def submit(self, obs: Observation, step: int, tail: Any = None) -> None:
        """Hand ``obs`` (taken at tick ``step``) to the worker; never blocks in real time.

        ``tail`` (``ChunkBuffer.tail(step)``) goes with the request when real-time chunking is on.
        """
        self._in_flight = True
        self.stats.requests += 1
        rtc: dict[str, Any] = {}
        if self.real_time_chunking and tail is not None and len(tail):
            rtc = {"previous_tail": tail, "expected_delay_steps": min(len(tail), self.expected_delay_ticks())}
        self._requests.put((obs, step, rtc))

    def expected_delay_ticks(self) -> int:
        """Ticks a request is expected to take: the fixed lockstep latency, else the median of recent ones."""
        if self.lockstep and self.fixed_latency_ticks is not None:
            return max(1, self.fixed_latency_ticks)
        if not self.stats.latencies_ms:
            return 1
        recent = sorted(self.stats.latencies_ms)[len(self.stats.latencies_ms) // 2]
        return max(1, math.ceil(recent / 1e3 / self.dt))

    def poll(self, step: int, buffer: ChunkBuffer) -> list[tuple[str, dict[str, Any]]]:
        """Place arrived chunks into ``buffer``; return ``(kind, fields)`` events for the log."""
        events: list[tuple[str, dict[str, Any]]] = []
        block = self.lockstep and self._in_flight
        while True:
            try:
                res = self._results.get(timeout=self._lock_timeout) if block else self._results.get_nowait()
            except queue.Empty:
                return events
            block = False
            self._in_flight = False
            events.extend(self._place(res, step, buffer))

    def _place(self, res: _Result, step: int, buffer: ChunkBuffer) -> list[tuple[str, dict[str, Any]]]:
        ms = res.latency_s * 1e3
        if res.chunk is None:
            self.stats.failures += 1
            self._next_try = time.monotonic() + self._retry
            self._retry = min(self._retry * 2, self._retry_max)
            events = [("vla_error", {"error": res.error, "latency_ms": ms, "request_id": res.request_id})]
            if self.alive:
                self.alive = False
                buffer.clear()  # never execute a plan from a server we just lost
                events.append(("vla_lost", {"error": res.error}))
            return events
        self._retry, self._next_try = self._retry0, 0.0
        arrival = step
        if self.lockstep:
            ticks = self.fixed_latency_ticks
            if ticks is None:
                ticks = math.ceil(res.latency_s / self.dt)
            arrival = res.submit_step + max(1, ticks)
        aligned = buffer.push(res.chunk, arrival, ms)
        self.stats.chunks += 1
        self.stats.latencies_ms.append(ms)
        chunk = res.chunk
        info = {"obs_step": aligned.start, "arrival": arrival, "latency_ms": round(ms, 3),
                "server_ms": round(chunk.server_ms, 3), "checkpoint_id": chunk.checkpoint_id,
                "expert_counts": [int(x) for x in chunk.expert_counts],  # MoE routing telemetry
                "request_id": res.request_id}  # fmt: skip
        events = [("chunk", info)]
        if not self.alive:
            self.alive = True
            events.append(("vla_restored", {"latency_ms": ms}))
        return events

    def _run(self) -> None:
        while True:
            item = self._requests.get()
            if item is None:
                return
            obs, step, rtc = item
            with request_id_scope() as rid:
                log.debug("vla request %s at step %d", rid, step, extra={"episode_id": self.episode_id, "step": step})
                t0 = time.perf_counter()
                try:
                    chunk: ActionChunk | None = self._infer(obs, **rtc)
                    err = ""
                except Exception as exc:  # any failure degrades to hold; the loop logs it
                    chunk, err = None, describe(exc)
            self._results.put(_Result(chunk, step, time.perf_counter() - t0, err, rid))

"""Loop counters: per episode (the episode's summary) and over the gateway's life (its Prometheus metrics).

:class:`LoopStats` is one episode's: percentiles over a window, for the stop event and ``GET /v1/episodes/{id}``.
Each of its updates also goes to the :class:`GatewayTotals` it was given, which the core keeps across episodes:
monotonic counters and histograms (seconds) that ``/metrics`` exports.
"""

from __future__ import annotations

import time
from bisect import bisect_left
from collections import Counter, deque
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

TICK_BUCKETS_S = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1)
"""Upper bounds of the tick-work histogram (s); 0.02 is a 50 Hz tick's whole period."""
CHUNK_BUCKETS_S = (0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0)
"""Upper bounds of the VLA round-trip histogram (s)."""


class Histogram:
    """Prometheus-style buckets, filled on the loop thread (one bisect per value) and read at scrape time.

    Args:
        bounds: increasing upper bounds; a value ``v`` counts in every bucket with ``v <= bound`` (and ``+Inf``).
    """

    def __init__(self, bounds: Sequence[float]) -> None:
        self.bounds = tuple(float(b) for b in bounds)
        self.counts = [0] * (len(self.bounds) + 1)
        """Per bucket, not cumulative; the last is above every bound."""
        self.sum = 0.0

    def observe(self, value: float) -> None:
        self.counts[bisect_left(self.bounds, value)] += 1
        self.sum += value

    def cumulative(self) -> tuple[list[tuple[str, int]], float]:
        """``[(le, count of values <= le), ..., ("+Inf", count)]`` and the sum, from one copy of the counts."""
        counts, total, out = list(self.counts), 0, []
        for le, n in zip([*map(str, self.bounds), "+Inf"], counts, strict=True):
            total += n
            out.append((le, total))
        return out, self.sum


class GatewayTotals:
    """What every episode of the gateway added up: the counters and histograms of ``/metrics``."""

    def __init__(self) -> None:
        self.ticks = 0
        self.overruns = 0
        self.copilot_ticks = 0
        self.hand_sources: Counter[tuple[str, str]] = Counter()
        """(side, source) -> ticks."""
        self.events: Counter[str] = Counter()
        self.episodes: Counter[str] = Counter()
        """Finished episodes by final status."""
        self.chunks: Counter[str] = Counter()
        """VLA chunk requests by outcome (``ok`` | ``failed``)."""
        self.tick_seconds = Histogram(TICK_BUCKETS_S)
        self.chunk_seconds = Histogram(CHUNK_BUCKETS_S)

    def tick(self, hand_sources: tuple[str, str], copilot: bool, seconds: float) -> None:
        self.ticks += 1
        self.copilot_ticks += int(copilot)
        self.hand_sources["left", hand_sources[0]] += 1
        self.hand_sources["right", hand_sources[1]] += 1
        self.tick_seconds.observe(seconds)

    def event(self, kind: str, fields: Mapping[str, Any]) -> None:
        """Count an event; the scheduler's results (``chunk``, ``vla_error``) and episode ends also feed their own."""
        self.events[kind] += 1
        if kind == "chunk":
            self.chunks["ok"] += 1
            self.chunk_seconds.observe(float(fields.get("latency_ms", 0.0)) / 1e3)
        elif kind == "vla_error":
            self.chunks["failed"] += 1
        elif kind == "stop":
            self.episodes[str(fields.get("status", "unknown"))] += 1


def _pct(values: Any, q: float) -> float | None:
    arr = np.asarray(list(values), dtype=np.float64)
    return None if arr.size == 0 else round(float(np.percentile(arr, q)), 4)


class LoopStats:
    """One episode's counters, updated on the loop thread; readers take consistent-enough snapshots.

    Args:
        totals: the gateway's counters across episodes; every update here goes there too (None: a private one).
        window: ticks the percentiles of :meth:`summary` cover.
    """

    def __init__(self, totals: GatewayTotals | None = None, window: int = 5000) -> None:
        self.totals = totals if totals is not None else GatewayTotals()
        self.ticks = 0
        self.overruns = 0
        self.copilot_ticks = 0
        self.tick_s: deque[float] = deque(maxlen=window)
        """Wall time of each tick's work (excludes the pacing sleep)."""
        self.tick_cpu_s: deque[float] = deque(maxlen=window)
        """CPU time of the loop thread per tick (excludes preemption by other threads/processes)."""
        self.sources: dict[str, Counter[str]] = {"left": Counter(), "right": Counter()}
        self.events: Counter[str] = Counter()
        self.started = time.monotonic()
        self._last_log: dict[str, float] = {}

    def tick(self, hand_sources: tuple[str, str], copilot: bool, seconds: float, cpu_s: float = 0.0) -> None:
        self.ticks += 1
        self.tick_s.append(seconds)
        self.tick_cpu_s.append(cpu_s)
        self.sources["left"][hand_sources[0]] += 1
        self.sources["right"][hand_sources[1]] += 1
        self.copilot_ticks += int(copilot)
        self.totals.tick(hand_sources, copilot, seconds)

    def restart_clock(self) -> None:
        """Rates count from the first tick, not from construction."""
        self.started = time.monotonic()

    def count_event(self, kind: str, fields: Mapping[str, Any] | None = None) -> None:
        self.events[kind] += 1
        self.totals.event(kind, fields or {})

    def overrun(self) -> None:
        """A tick that missed its deadline."""
        self.overruns += 1
        self.totals.overruns += 1

    def should_log(self, kind: str, every_s: float = 1.0) -> bool:
        """Overruns and deadline misses are always counted but logged as events at most once per ``every_s``."""
        now = time.monotonic()
        if now - self._last_log.get(kind, -1e9) >= every_s:
            self._last_log[kind] = now
            return True
        return False

    def summary(self, scheduler: Any = None) -> dict[str, Any]:
        """A JSON-able summary for the REST view and the stop event."""
        elapsed = max(time.monotonic() - self.started, 1e-9)
        tick_ms = [s * 1e3 for s in self.tick_s]
        out: dict[str, Any] = {
            "ticks": self.ticks,
            "tick_rate_hz": round(self.ticks / elapsed, 3),
            "tick_ms_p50": _pct(tick_ms, 50),
            "tick_ms_p99": _pct(tick_ms, 99),
            "overruns": self.overruns,
            "copilot_ticks": self.copilot_ticks,
            "hand_sources": {k: dict(v) for k, v in self.sources.items()},
            "events": dict(self.events),
        }
        if scheduler is not None:
            st = scheduler.stats
            out["chunks"] = {
                "requests": st.requests, "received": st.chunks, "failures": st.failures,
                "latency_ms_p50": _pct(st.latencies_ms, 50), "latency_ms_p99": _pct(st.latencies_ms, 99),
            }  # fmt: skip
        return out

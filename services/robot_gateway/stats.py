"""Per-episode loop counters: tick time, overruns, hand sources, events, chunk latency."""

from __future__ import annotations

import time
from collections import Counter, deque
from typing import Any

import numpy as np


def _pct(values: Any, q: float) -> float | None:
    arr = np.asarray(list(values), dtype=np.float64)
    return None if arr.size == 0 else round(float(np.percentile(arr, q)), 4)


class LoopStats:
    """Counters the loop updates on its own thread; readers take consistent-enough snapshots."""

    def __init__(self, window: int = 5000) -> None:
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

    def restart_clock(self) -> None:
        """Rates count from the first tick, not from construction."""
        self.started = time.monotonic()

    def count_event(self, kind: str) -> None:
        self.events[kind] += 1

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

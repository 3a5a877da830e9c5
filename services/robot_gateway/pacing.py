"""Tick pacing: sleep to each wall-clock deadline, count overruns, never burst to catch up."""

from __future__ import annotations

import time


class Pacer:
    """Wall-clock deadlines every ``dt``; unpaced (lockstep) returns at once.

    Args:
        dt: control period (s).
        paced: False for lockstep (as fast as the work allows).
        spin_s: busy-wait the last part of each sleep for a tighter deadline.
    """

    def __init__(self, dt: float, paced: bool = True, spin_s: float = 0.0005) -> None:
        self.dt, self.paced, self.spin_s = dt, paced, spin_s
        self._next = 0.0

    def start(self) -> None:
        self._next = time.perf_counter() + self.dt

    def wait(self) -> float:
        """Wait for the next deadline; return how late this tick finished (0 when on time)."""
        if not self.paced:
            return 0.0
        now = time.perf_counter()
        if now > self._next:
            late = now - self._next
            self._next = now + self.dt  # resynchronise: a late tick shifts the grid instead of bursting
            return late
        remaining = self._next - now
        if remaining > self.spin_s:
            time.sleep(remaining - self.spin_s)
        while time.perf_counter() < self._next:
            pass
        self._next += self.dt
        return 0.0

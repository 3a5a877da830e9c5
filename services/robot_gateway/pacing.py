"""Tick pacing: sleep to each wall-clock deadline, count overruns, never burst to catch up.

The last ``spin_s`` before a deadline is spent spinning, not sleeping, for a tight deadline. When the loop
gives a ``warm`` callable, the spin runs it: side-effect-free work on the tick's own code path (the safety
clamps, the state and record constructors), so the tick that follows finds its code and data in the caches.
On a shared VM that halves the paced tick (the caches are emptied while the loop sleeps); it costs nothing
the spin did not already burn.
"""

from __future__ import annotations

import time
from collections.abc import Callable


class Pacer:
    """Wall-clock deadlines every ``dt``; unpaced (lockstep) returns at once.

    Args:
        dt: control period (s).
        paced: False for lockstep (as fast as the work allows).
        spin_s: busy-wait the last part of each sleep for a tighter deadline.
        warm: called repeatedly during that spin (see the module docstring); must not have side effects.
    """

    def __init__(
        self, dt: float, paced: bool = True, spin_s: float = 0.0005, warm: Callable[[], None] | None = None
    ) -> None:
        self.dt, self.paced, self.spin_s, self.warm = dt, paced, spin_s, warm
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
        warm = self.warm
        while time.perf_counter() < self._next:
            if warm is not None:
                warm()
        self._next += self.dt
        return 0.0

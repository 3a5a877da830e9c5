"""Where the loop writes ticks, events and camera frames (DESIGN §5).

:class:`EpisodeSink` is the loop's narrow view of the episode log; :class:`RedisSink` (in
``eplog.py``) is the production one over ``services.common.episode_log``. :class:`MemorySink`
keeps the last entries in memory for the REST views and for the null-backend benchmark.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np


@dataclass(frozen=True)
class TickRecord:
    """One control tick as logged.

    Attributes:
        step: tick index from 0.
        sim_time / wall_time: backend clock and Unix wall time (s).
        state / qvel: ``[63]`` measured at the start of the tick.
        force / tactile: ``[14]`` / ``[60]`` measured.
        command: ``[64]`` the command actually sent (``[63]`` joints + the trigger as used).
        vla_action: ``[64]`` this tick's VLA action (NaN when there was none).
        hand_sources: (left, right), each ``vla|copilot|teleop|hold``.
        arm_source: who commanded arms and body.
        trigger: the trigger label: 1 on every tick a copilot commands a hand (engaged by the VLA's trigger or a
            pedal), else ``c`` as the arbiter used it, in [0, 1] (without a chunk: the latched decision, 0 or 1).
        safety: ``held|clipped|ok``.
    """

    step: int
    sim_time: float
    wall_time: float
    state: np.ndarray
    qvel: np.ndarray
    force: np.ndarray
    tactile: np.ndarray
    command: np.ndarray
    vla_action: np.ndarray
    hand_sources: tuple[str, str]
    arm_source: str
    trigger: float
    safety: str


class EpisodeSink(Protocol):
    """The loop's view of the episode log; every call must return without blocking on I/O."""

    def frame(self, rec: TickRecord) -> None: ...

    def event(self, kind: str, step: int, fields: dict[str, Any]) -> None: ...

    def image(self, step: int, camera: str, rgb: np.ndarray, sim_time: float) -> None: ...

    def close(self) -> None: ...


class MemorySink:
    """Keeps the newest ``keep`` ticks and every event in memory."""

    def __init__(self, keep: int = 1000) -> None:
        self.frames: deque[TickRecord] = deque(maxlen=keep)
        self.events: list[tuple[str, int, dict[str, Any]]] = []
        self.images: deque[tuple[int, str]] = deque(maxlen=keep)
        self.closed = False

    def frame(self, rec: TickRecord) -> None:
        self.frames.append(rec)

    def event(self, kind: str, step: int, fields: dict[str, Any]) -> None:
        self.events.append((kind, step, fields))

    def image(self, step: int, camera: str, rgb: np.ndarray, sim_time: float) -> None:
        self.images.append((step, camera))

    def close(self) -> None:
        self.closed = True


class TeeSink:
    """Write to several sinks (e.g. Redis and the in-memory view)."""

    def __init__(self, *sinks: EpisodeSink) -> None:
        self.sinks = sinks

    def frame(self, rec: TickRecord) -> None:
        for s in self.sinks:
            s.frame(rec)

    def event(self, kind: str, step: int, fields: dict[str, Any]) -> None:
        for s in self.sinks:
            s.event(kind, step, fields)

    def image(self, step: int, camera: str, rgb: np.ndarray, sim_time: float) -> None:
        for s in self.sinks:
            s.image(step, camera, rgb, sim_time)

    def close(self) -> None:
        for s in self.sinks:
            s.close()

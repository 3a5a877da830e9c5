"""Shared factories for the robot gateway tests."""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from services.common import embodiment as emb
from services.common.types import ActionChunk, HandCommand, HandObservation, Observation

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering, as `make test` sets it


def wait_until(cond: Callable[[], object], timeout: float = 10.0, every: float = 0.02) -> object:
    """Poll ``cond`` until truthy; fail the test after ``timeout``."""
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        out = cond()
        if out:
            return out
        time.sleep(every)
    raise AssertionError(f"condition not met within {timeout}s")


class ScriptedPolicy:
    """A chunk source in-process: actions step away from the observed state; trigger 1 from ``trigger_from``.

    ``down`` makes every call fail (a dead server); ``latency_s`` sleeps per call.
    """

    def __init__(self, horizon: int = 50, trigger_from: int | None = None, latency_s: float = 0.0) -> None:
        self.horizon, self.trigger_from, self.latency_s = horizon, trigger_from, latency_s
        self.down = False
        self.calls = 0

    def __call__(self, obs: Observation) -> ActionChunk:
        self.calls += 1
        if self.latency_s:
            time.sleep(self.latency_s)
        if self.down:
            raise ConnectionError("UNAVAILABLE: scripted outage")
        a = np.zeros((self.horizon, emb.ACTION_DIM), dtype=np.float32)
        a[:, : emb.STATE_DIM] = obs.state + 0.001 * np.arange(1, self.horizon + 1, dtype=np.float32)[:, None]
        if self.trigger_from is not None:
            a[:, emb.TRIGGER] = (obs.step + np.arange(self.horizon) >= self.trigger_from).astype(np.float32)
        return ActionChunk(a, step=obs.step)


class ScriptedCopilot:
    """Copilot streams in-process: target = previous target + 0.002; ``down`` breaks every stream."""

    def __init__(self) -> None:
        self.down = False
        self.opened = 0

    def open(self, side: str, skill: str, axis: str):
        def stream(requests: Iterator[HandObservation]) -> Iterator[HandCommand]:
            self.opened += 1
            if self.down:
                raise ConnectionError("UNAVAILABLE: scripted outage")
            for obs in requests:
                if self.down:
                    raise ConnectionError("UNAVAILABLE: scripted outage")
                yield HandCommand(side, obs.prev_target + 0.002, np.zeros(emb.HAND_DOF, np.float32), obs.step, skill)

        return stream


@pytest.fixture
def policy() -> ScriptedPolicy:
    return ScriptedPolicy()

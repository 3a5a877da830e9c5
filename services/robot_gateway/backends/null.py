"""``null``: an ideal robot that reaches every target in one tick; for benchmarks and tests.

It has no physics and no cameras, so the loop's own overhead can be measured in isolation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from services.common import embodiment as emb
from services.robot_gateway.backends.base import ClockSpec, JointLimits, RobotBackend, RobotState
from services.robot_gateway.backends.registry import register_backend


def nominal_limits(max_delta: float = 0.05) -> JointLimits:
    """Plausible limits for a robot without a model: arms ±2.5, fingers [-0.3, 1.6], body ±1 rad."""
    lower = np.zeros(emb.STATE_DIM, dtype=np.float32)
    upper = np.zeros(emb.STATE_DIM, dtype=np.float32)
    lower[emb.ARM], upper[emb.ARM] = -2.5, 2.5
    lower[emb.HAND], upper[emb.HAND] = -0.3, 1.6
    lower[emb.BODY], upper[emb.BODY] = -1.0, 1.0
    return JointLimits(lower, upper, np.full(emb.STATE_DIM, max_delta, dtype=np.float32))


@register_backend("null")
class NullBackend(RobotBackend):
    """Ideal position tracking; time advances one control period per command.

    Args:
        clock: ``lockstep`` (default, no pacing) or ``realtime``.
        control_hz: control rate.
        max_delta: per-tick delta limit (rad).
    """

    name = "null"

    def __init__(self, clock: str = "lockstep", control_hz: float = emb.CONTROL_HZ, max_delta: float = 0.05) -> None:
        self.clock = ClockSpec(mode=clock, control_hz=control_hz)
        self._limits = nominal_limits(max_delta)
        self._q = self._limits.center().copy()
        self._zeros63 = np.zeros(emb.STATE_DIM, dtype=np.float32)
        self._zeros_f = np.zeros(emb.FORCE_DIM, dtype=np.float32)
        self._zeros_t = np.zeros(emb.TACTILE_DIM, dtype=np.float32)
        self._black: dict[tuple[int, int], np.ndarray] = {}
        self._time = 0.0
        self._connected = False
        self.received: list[np.ndarray] = []
        """Every command the backend received, for tests (cleared on reset)."""
        self.record = False

    def connect(self) -> None:
        self._connected = True

    def disconnect(self) -> None:
        self._connected = False

    def reset(self, seed: int = 0) -> RobotState:
        rng = np.random.default_rng(seed)
        span = self._limits.upper - self._limits.lower
        self._q = (self._limits.center() + rng.uniform(-0.05, 0.05, emb.STATE_DIM) * span).astype(np.float32)
        self._time = 0.0
        self.received.clear()
        return self.read_state()

    def read_state(self) -> RobotState:
        return RobotState(self._q, self._zeros63, self._zeros_f, self._zeros_t, self._time)

    def send_command(self, target: np.ndarray) -> np.ndarray:
        sent = np.clip(np.asarray(target, dtype=np.float32), self._limits.lower, self._limits.upper)
        self._q = sent
        self._time += self.clock.dt
        if self.record:
            self.received.append(sent.copy())
        return sent

    def limits(self) -> JointLimits:
        return self._limits

    def render(self, cameras: Sequence[str], height: int, width: int) -> Mapping[str, np.ndarray]:
        """Black frames (one shared read-only array per size): no cameras on an ideal robot."""
        key = (int(height), int(width))
        if key not in self._black:
            self._black[key] = np.zeros((height, width, 3), dtype=np.uint8)
            self._black[key].flags.writeable = False
        return {c: self._black[key] for c in cameras}

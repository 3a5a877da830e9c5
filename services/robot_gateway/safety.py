"""The safety layer (DESIGN §8): joint position limits, per-tick delta limits, NaN -> hold.

It sits above every backend and returns the command actually sent. Order of the clamps:
delta first (around the last command sent), then position, so that position limits win when
the last command itself was outside them (e.g. a first read slightly past a joint stop).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.common import embodiment as emb
from services.robot_gateway.backends.base import JointLimits


@dataclass(frozen=True)
class SafetyReport:
    """What the layer did on one tick.

    Attributes:
        held: the whole command was replaced by the last one (non-finite input or e-stop).
        clipped_position: joints clamped to their position limits.
        clipped_delta: joints clamped to their per-tick delta limit.
    """

    held: bool = False
    clipped_position: int = 0
    clipped_delta: int = 0
    reason: str = ""


_OK = SafetyReport()


class SafetyLayer:
    """Clamp ``[63]`` joint targets into the limits and the per-tick delta of the last command.

    Args:
        limits: position and per-tick delta limits.
    """

    def __init__(self, limits: JointLimits) -> None:
        self.limits = limits
        self._lo = limits.lower.astype(np.float32)
        self._hi = limits.upper.astype(np.float32)
        self._d = limits.max_delta.astype(np.float32)

    def hold(self, last_sent: np.ndarray) -> np.ndarray:
        """The hold command: the last command sent, kept inside the position limits."""
        return np.minimum(np.maximum(np.asarray(last_sent, dtype=np.float32), self._lo), self._hi)

    def apply(self, target: np.ndarray, last_sent: np.ndarray) -> tuple[np.ndarray, SafetyReport]:
        """Return the ``[63]`` command to send and what was changed.

        Args:
            target: ``[63]`` proposed joint targets (any float dtype; NaN/Inf allowed).
            last_sent: ``[63]`` the previous command actually sent (finite).
        """
        target = np.asarray(target, dtype=np.float32).reshape(-1)
        if target.shape != (emb.STATE_DIM,) or not np.isfinite(target).all():
            return self.hold(last_sent), SafetyReport(held=True, reason="non-finite or malformed command")
        last = np.asarray(last_sent, dtype=np.float32)
        # minimum/maximum rather than np.clip: the same clamps without clip's Python-level dispatch, on the loop
        # thread every tick.
        stepped = np.minimum(np.maximum(target, last - self._d), last + self._d)
        sent = np.minimum(np.maximum(stepped, self._lo), self._hi)
        n_delta = int(np.count_nonzero(stepped != target))
        n_pos = int(np.count_nonzero(sent != stepped))
        if n_delta == 0 and n_pos == 0:
            return sent, _OK
        return sent, SafetyReport(clipped_position=n_pos, clipped_delta=n_delta)

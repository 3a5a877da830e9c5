"""The operator's side of the loop: the newest teleop targets and pedals, and feedback fan-out.

The gRPC Teleop adapter writes into :class:`TeleopInbox` and reads :class:`FeedbackHub`; the
loop reads the inbox each tick and publishes each tick to the hub. Both are thread-safe. The values they
hold (:class:`~services.common.teleop.TeleopTargets`, ``Pedals``, ``Feedback``) are the common teleop contract.
"""

from __future__ import annotations

import threading
import time

import numpy as np

from services.common.teleop import Feedback, Pedals, TeleopTargets


class TeleopInbox:
    """Latest operator targets by group; a group left unset keeps its previous target."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._targets = TeleopTargets()
        self._pedals = Pedals()
        self._stamp = -1e18
        self.seq = 0

    def update(self, seq: int, arm: np.ndarray | None, hand: np.ndarray | None, body: np.ndarray | None,
               pedals: Pedals | None) -> None:  # fmt: skip
        """Merge one operator command (already shape-checked by the adapter)."""
        with self._lock:
            t = self._targets
            self._targets = TeleopTargets(
                arm if arm is not None else t.arm, hand if hand is not None else t.hand,
                body if body is not None else t.body,
            )  # fmt: skip
            if pedals is not None:
                self._pedals = pedals
            self._stamp = time.monotonic()
            self.seq = seq

    def fresh(self, timeout_s: float) -> tuple[TeleopTargets | None, Pedals]:
        """Targets if the operator spoke within ``timeout_s`` (else None), and the pedals (released when stale)."""
        with self._lock:
            if time.monotonic() - self._stamp > timeout_s:
                return None, Pedals()
            return self._targets, self._pedals

    def clear(self) -> None:
        with self._lock:
            self._targets, self._pedals, self._stamp = TeleopTargets(), Pedals(), -1e18


class FeedbackHub:
    """Latest-value broadcast: readers wait for a tick newer than the one they saw."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._latest: Feedback | None = None
        self._version = 0

    def publish(self, fb: Feedback) -> None:
        with self._cond:
            self._latest, self._version = fb, self._version + 1
            self._cond.notify_all()

    def wait_newer(self, version: int, timeout: float) -> tuple[int, Feedback | None]:
        """Block until a newer tick than ``version`` (or timeout); return (version, feedback)."""
        with self._cond:
            self._cond.wait_for(lambda: self._version > version, timeout)
            return self._version, self._latest

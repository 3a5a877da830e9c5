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
    """Latest operator targets by group; a group left unset keeps its previous target.

    Attributes:
        seq: the newest operator ``seq`` merged (acknowledged in the feedback).
        version: commands merged so far; lockstep waits for it to pass the one the loop consumed.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._targets = TeleopTargets()
        self._pedals = Pedals()
        self._stamp = -1e18
        self._stale = False
        """The targets are an ended stream's: not used, and the next command starts from none."""
        self._down = False
        """No operator stream is open since one ended: lockstep does not wait."""
        self.seq = 0
        self.version = 0

    def update(self, seq: int, arm: np.ndarray | None, hand: np.ndarray | None, body: np.ndarray | None,
               pedals: Pedals | None) -> None:  # fmt: skip
        """Merge one operator command (already shape-checked by the adapter)."""
        with self._cond:
            t = TeleopTargets() if self._stale else self._targets
            self._targets = TeleopTargets(
                arm if arm is not None else t.arm, hand if hand is not None else t.hand,
                body if body is not None else t.body,
            )  # fmt: skip
            if pedals is not None or self._stale:
                self._pedals = pedals or Pedals()
            self._stamp = time.monotonic()
            self._stale = self._down = False
            self.seq = seq
            self.version += 1
            self._cond.notify_all()

    def fresh(self, timeout_s: float) -> tuple[TeleopTargets | None, Pedals]:
        """Targets if the operator spoke within ``timeout_s`` (else None), and the pedals (released when stale)."""
        with self._cond:
            if self._stale or time.monotonic() - self._stamp > timeout_s:
                return None, Pedals()
            return self._targets, self._pedals

    def wait_newer(self, version: int, timeout: float) -> tuple[int, TeleopTargets | None, Pedals]:
        """Block until a command newer than ``version`` is merged, the link is down, or ``timeout`` s.

        Returns:
            :attr:`version` now, and with a newer one the merged targets and pedals, taken together with it
            (also when its stream ended right after sending it); else None and released pedals.
        """
        with self._cond:
            if self._cond.wait_for(lambda: self.version > version or self._down, timeout) and self.version > version:
                return self.version, self._targets, self._pedals
            return self.version, None, Pedals()

    @property
    def link_down(self) -> bool:
        """The operator's stream ended and none opened since (:meth:`mark_stale`)."""
        with self._cond:
            return self._down

    def mark_stale(self) -> None:
        """The operator's stream ended: hold from the next tick, and forget its targets and pedals, so commands of
        a new stream start from the robot's last command instead of jumping back to the old stream's targets."""
        with self._cond:
            self._stale = self._down = True
            self._cond.notify_all()

    def mark_live(self) -> None:
        """An operator's stream opened: lockstep waits for its commands again."""
        with self._cond:
            self._down = False

    def clear(self) -> None:
        """Forget targets and pedals (a new episode starts from its reset pose)."""
        with self._cond:
            self._targets, self._pedals, self._stamp = TeleopTargets(), Pedals(), -1e18


class FeedbackHub:
    """Latest-value broadcast: readers wait for a tick newer than the one they saw.

    Attributes:
        streams: operator streams reading the hub; the loop renders operator frames and reads the privileged
            sim state only while there is one.
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._latest: Feedback | None = None
        self._version = 0
        self.streams = 0

    @property
    def watched(self) -> bool:
        return self.streams > 0

    def publish(self, fb: Feedback) -> None:
        with self._cond:
            self._latest, self._version = fb, self._version + 1
            self._cond.notify_all()

    def wait_newer(self, version: int, timeout: float) -> tuple[int, Feedback | None]:
        """Block until a newer tick than ``version`` (or timeout); return (version, feedback)."""
        with self._cond:
            self._cond.wait_for(lambda: self._version > version, timeout)
            return self._version, self._latest

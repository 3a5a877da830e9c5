"""One copilot control stream per engaged hand, on its own thread (DESIGN §3, §7, §8).

The loop pushes a :class:`HandObservation` at the copilot's rate (latest wins, never blocks) and
reads the newest :class:`HandCommand` target back; an answer older than ``stale_s`` counts as
missing, so a dead copilot degrades that hand to hold. A broken stream is reopened with back-off
while the hand stays engaged (the server starts a fresh history on every new stream). Each stream gets a
request id, bound while it is open (the copilot client sends it as ``x-request-id``) and named in the
``copilot_up`` / ``copilot_lost`` events.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from services.common.net import request_id_scope
from services.common.types import HandCommand, HandObservation

StreamFn = Callable[[Iterator[HandObservation]], Iterator[HandCommand]]
"""Open a Control stream: requests in, commands out; raises when the stream breaks."""

_CLOSE = object()


class CopilotLink:
    """The stream for one hand while it is engaged.

    Args:
        side: ``left`` or ``right``.
        open_stream: opens a Control stream (a copilot client call).
        skill: skill name; axis: target axis.
        stale_s: a target older than this (wall seconds) is not used.
        retry_s: back-off before reopening a broken stream.
    """

    def __init__(
        self, side: str, open_stream: StreamFn, skill: str, axis: str, stale_s: float = 0.25, retry_s: float = 0.1
    ) -> None:
        self.side, self.skill, self.axis = side, skill, axis
        self._open, self.stale_s, self.retry_s = open_stream, stale_s, retry_s
        self._out: queue.Queue[Any] = queue.Queue(maxsize=1)
        self._lock = threading.Lock()
        self._latest: tuple[np.ndarray, float] | None = None
        self._stop = threading.Event()
        self.events: deque[tuple[str, dict[str, Any]]] = deque()
        """Transitions for the loop to log (appended here, drained by the loop thread)."""
        self.up = False
        self.commands = 0
        self._thread = threading.Thread(target=self._run, name=f"copilot-{side}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def close(self, timeout: float = 2.0) -> None:
        """End the stream and the thread."""
        self._stop.set()
        self._offer(_CLOSE)
        self._thread.join(timeout)

    def push(self, obs: HandObservation) -> None:
        """Offer the newest observation; a not-yet-sent older one is replaced."""
        self._offer(obs)

    def target(self) -> np.ndarray | None:
        """The newest ``[22]`` target if it is fresh, else None (hold)."""
        with self._lock:
            latest = self._latest
        if latest is None or time.monotonic() - latest[1] > self.stale_s:
            return None
        return latest[0]

    def _offer(self, item: Any) -> None:
        while True:
            try:
                self._out.put_nowait(item)
                return
            except queue.Full:
                with contextlib.suppress(queue.Empty):
                    self._out.get_nowait()

    def _requests(self, done: threading.Event) -> Iterator[HandObservation]:
        while not (self._stop.is_set() or done.is_set()):
            try:
                item = self._out.get(timeout=0.05)
            except queue.Empty:
                continue
            if item is _CLOSE:
                return
            yield item

    def _run(self) -> None:
        reported_down = False
        while not self._stop.is_set():
            done = threading.Event()
            rid = ""
            try:
                with request_id_scope() as rid:  # one id per stream: the client sends the bound one
                    for cmd in self._open(self._requests(done)):
                        with self._lock:
                            self._latest = (np.asarray(cmd.target, dtype=np.float32), time.monotonic())
                        self.commands += 1
                        if not self.up:
                            self.up, reported_down = True, False
                            up = {"side": self.side, "skill": self.skill, "request_id": rid}
                            self.events.append(("copilot_up", up))
                if self._stop.is_set():
                    return
                raise ConnectionError("stream ended by the server")
            except Exception as exc:  # the stream broke: hold at once, report once per outage, back off, reopen
                done.set()
                with self._lock:
                    self._latest = None
                if self._stop.is_set():
                    return
                self.up = False
                if not reported_down:
                    reported_down = True
                    err = f"{type(exc).__name__}: {exc}"[:300].splitlines()[0]
                    self.events.append(("copilot_lost", {"side": self.side, "error": err, "request_id": rid}))
                self._stop.wait(self.retry_s)

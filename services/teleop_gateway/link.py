"""The teleop gateway's link to the robot gateway: one ``Teleop`` stream, opened while an operator is connected.

The stream carries :class:`~services.common.teleop.TeleopCommand` out and
:class:`~services.common.teleop.Feedback` in (the common client, ``services.common.clients``). A pump thread
hands every feedback to ``on_feedback`` and reopens the stream after ``reconnect_s`` when the robot gateway goes
away (restart, network), for as long as the link is wanted; ``on_state`` hears ``up``/``down`` changes.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

import numpy as np

from services.common.clients.robot import RobotGatewayClient
from services.common.clients.teleop_stream import TeleopStream
from services.common.errors import DexmodeError, UnavailableError
from services.common.teleop import Feedback, TeleopCommand

log = logging.getLogger(__name__)


class RobotLink:
    """The ``Teleop`` stream to one robot gateway, with its joint limits.

    Args:
        client: the robot gateway's client (REST for the limits, gRPC for the stream).
        on_feedback: called on the pump thread with every feedback.
        on_state: called with ``("up" | "down", reason)`` when the link changes.
        reconnect_s: pause between attempts while the link is wanted and down.
    """

    def __init__(
        self,
        client: RobotGatewayClient,
        on_feedback: Callable[[Feedback], None],
        on_state: Callable[[str, str], None],
        reconnect_s: float = 0.5,
    ) -> None:
        self.client, self.on_feedback, self.on_state, self.reconnect_s = client, on_feedback, on_state, reconnect_s
        self.state, self.reason = "down", "no operator connected"
        self.opened = 0
        """Streams opened so far (a reconnect opens another)."""
        self._stream: TeleopStream | None = None
        self._wanted = threading.Event()
        self._closed = threading.Event()
        """Set while the link is not wanted: cuts a reconnect pause short."""
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._limits: tuple[np.ndarray, np.ndarray] | None = None

    def limits(self) -> tuple[np.ndarray, np.ndarray]:
        """The robot's joint limits ``(lower[63], upper[63])``, fetched once (UnavailableError when unreachable)."""
        if self._limits is None:
            body = self.client.request("GET", "/v1/robot/limits", timeout=5.0)
            self._limits = (np.asarray(body["lower"], dtype=np.float32), np.asarray(body["upper"], dtype=np.float32))
        return self._limits

    def open(self) -> None:
        """Want the link: the pump opens the stream (and reopens it until :meth:`close`)."""
        with self._lock:
            self._wanted.set()
            self._closed.clear()
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(target=self._pump, name="robot-link", daemon=True)
                self._thread.start()

    def close(self) -> None:
        """No operator any more: half-close the stream (the robot holds) and stop reconnecting."""
        with self._lock:
            self._wanted.clear()
            self._closed.set()
            stream, self._stream = self._stream, None
        if stream is not None:
            stream.close(timeout=0.5)

    def send(self, cmd: TeleopCommand) -> None:
        """Forward one command; UnavailableError while the link is down."""
        stream = self._stream
        if stream is None:
            raise UnavailableError(f"robot link down: {self.reason}")
        stream.send(cmd)

    def _set(self, state: str, reason: str) -> None:
        if (state, reason) != (self.state, self.reason):
            self.state, self.reason = state, reason
            self.on_state(state, reason)

    def _pump(self) -> None:
        while self._wanted.is_set():
            try:
                stream = self.client.teleop(decode_images=False)  # frames are relayed as they came
            except DexmodeError as exc:
                self._set("down", str(exc))
                self._closed.wait(self.reconnect_s)
                continue
            with self._lock:
                if not self._wanted.is_set():
                    stream.close(timeout=0.2)
                    break
                self._stream = stream
                self.opened += 1
            self._set("up", "")
            error = self._read(stream)
            with self._lock:
                if self._stream is stream:
                    self._stream = None
            if self._wanted.is_set():
                self._set("down", error or "robot gateway ended the stream")
                log.warning("robot link down: %s; reconnecting in %.1fs", self.reason, self.reconnect_s)
                self._closed.wait(self.reconnect_s)
        self._set("down", "no operator connected")

    def _read(self, stream: TeleopStream) -> str:
        """Hand every feedback over until the stream ends; returns why it ended ('' when closed on purpose)."""
        while True:
            try:
                fb = stream.recv(timeout=1.0)
            except UnavailableError as exc:
                if stream.alive:  # an idle robot (no episode) sends nothing: the stream is still open
                    continue
                return "" if not self._wanted.is_set() else str(exc)
            except DexmodeError as exc:
                return str(exc)
            try:
                self.on_feedback(fb)
            except Exception:  # a consumer's bug must not end the operator's link
                log.exception("feedback consumer failed")

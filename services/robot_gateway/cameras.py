"""The camera frames of an episode beside the VLA's: the episode log's and the operator's (DESIGN §5, §12).

On a tick where frames are due, the frames the loop already rendered this tick (the VLA capture's) are
reused and the rest are rendered once, off the loop thread (``backend.render_async``), for the log and the
operator together when both want that tick; they are picked up on the first tick they are done. Log frames
go to the sink in step order; the operator gets the newest finished ones, with at most one render of them in
flight, so their rate follows a renderer slower than ``feedback_hz`` instead of queueing work it never shows.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from concurrent.futures import Future
from dataclasses import dataclass

import numpy as np

from services.robot_gateway.backends.base import RobotBackend
from services.robot_gateway.sinks import EpisodeSink

Frames = Mapping[str, np.ndarray]
"""Camera name -> ``[H, W, 3]`` uint8 frame."""


def every(control_hz: float, hz: float) -> int:
    """Ticks between frames at ``hz`` (0: never)."""
    return max(1, round(control_hz / hz)) if hz > 0 else 0


@dataclass
class Shot:
    """The frames of one tick: those ready now, and a render in flight for the rest.

    Attributes:
        step / time: the tick and its backend time.
        ready: frames reused from this tick's other renders.
        pending: the render of the others (None: nothing left to render).
    """

    step: int
    time: float
    ready: dict[str, np.ndarray]
    pending: Future[Frames] | None = None

    def done(self) -> bool:
        return self.pending is None or self.pending.done()

    def frames(self) -> dict[str, np.ndarray]:
        """Every frame of the shot (waits for the render; raises its error)."""
        return self.ready if self.pending is None else {**self.ready, **self.pending.result()}


def shoot(backend: RobotBackend, cameras: Sequence[str], size: int, have: Frames, step: int, t: float) -> Shot:
    """Start the frames of ``cameras`` at ``size`` for this tick, reusing those in ``have`` of that size."""
    reuse = {c: have[c] for c in cameras if c in have and have[c].shape[:2] == (size, size)}
    missing = [c for c in cameras if c not in reuse]
    return Shot(step, t, reuse, backend.render_async(missing, size, size) if missing else None)


class EpisodeCameras:
    """Which frames are due on a tick, their renders, and where the finished ones go.

    Args:
        backend: renders (the loop thread asks, under the backend lock).
        sink: takes the log frames.
        log: (cameras, ticks between frames (0: none), size) of the episode log.
        operator: (cameras, ticks between frames (0: none), size) of the operator's feedback, rendered only
            while somebody watches.
        wait_log / wait_operator: wait for the frames on the tick they were asked (lockstep).
    """

    def __init__(self, backend: RobotBackend, sink: EpisodeSink, log: tuple[Sequence[str], int, int],
                 operator: tuple[Sequence[str], int, int], wait_log: bool, wait_operator: bool) -> None:  # fmt: skip
        self.backend, self.sink = backend, sink
        (self.log_cameras, self.log_every, self.log_size) = log
        (self.op_cameras, self.op_every, self.op_size) = operator
        self.wait_log, self.wait_operator = wait_log, wait_operator
        self._log: deque[Shot] = deque()
        self._op: Shot | None = None
        self._op_step = -(10**9)
        """The tick the operator's frames were last asked on."""
        self.operator_frames: Frames = {}
        """The newest finished operator frames; a new mapping each time they change (``{}``: none)."""

    def warm_up(self, watched: bool) -> None:
        """Render once before the first tick (a renderer's first frame is slow); the operator's frames of the
        initial state when somebody watches."""
        if self.log_every:
            self.backend.render(self.log_cameras, self.log_size, self.log_size)
        if watched and self.op_every:
            self.operator_frames = dict(self.backend.render(self.op_cameras, self.op_size, self.op_size))

    def tick(self, step: int, t: float, have: Frames, watched: bool) -> None:
        """Start the frames due this tick (after its command, so they show its result) and pass on finished ones."""
        self.flush()  # a render finished since the last tick: its operator frames free the slot
        log_due = bool(self.log_every) and step % self.log_every == 0
        op_due = watched and bool(self.op_every) and self._op is None and step - self._op_step >= self.op_every
        if op_due:
            self._op_step = step
        if log_due and op_due and self.log_size == self.op_size:  # one render for both
            both = list(dict.fromkeys([*self.log_cameras, *self.op_cameras]))
            self._log.append(shot := shoot(self.backend, both, self.log_size, have, step, t))
            self._op = shot
        else:
            if log_due:
                self._log.append(shoot(self.backend, self.log_cameras, self.log_size, have, step, t))
            if op_due:
                self._op = shoot(self.backend, self.op_cameras, self.op_size, have, step, t)
        if not watched and self.operator_frames:
            self.operator_frames = {}
        self.flush(wait_log=self.wait_log and log_due, wait_operator=self.wait_operator and op_due)

    def flush(self, wait_log: bool = False, wait_operator: bool = False) -> None:
        """Hand finished log frames to the sink, oldest first, and take the newest finished operator frames;
        ``wait_*`` blocks for every pending one."""
        q = self._log
        while q and (wait_log or q[0].done()):
            shot = q.popleft()
            frames = shot.frames()
            for cam in self.log_cameras:
                self.sink.image(shot.step, cam, frames[cam], shot.time)
        op = self._op
        if op is not None and (wait_operator or op.done()):
            self._op = None
            frames = op.frames()
            self.operator_frames = {c: frames[c] for c in self.op_cameras}

"""The production sink: ticks, events and camera frames into the episode log (DESIGN §5).

The loop thread only queues references to its records; the sink's own thread builds, validates and
encodes them (JPEG included) and hands them to ``EpisodeWriter``'s bounded queue, so the loop never waits
on Redis and never encodes.
The loop's event kinds map onto the log's fixed vocabulary (``schema.EVENT_KINDS``); kinds the
log does not name (server lost/restored, chunk starvation, overruns, safety holds) are written
as ``fault`` with ``what`` = the loop's kind and ``recovered`` for the transitions back to normal.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from typing import Any

import numpy as np

from services.common.episode_log.records import Event, Frame, ImageRecord
from services.common.episode_log.schema import EVENT_KINDS
from services.common.episode_log.writer import EpisodeWriter
from services.robot_gateway.config import EpisodeSpec
from services.robot_gateway.sinks import TickRecord

log = logging.getLogger(__name__)
_RENAMED = {"chunk": "chunk_received"}
_RECOVERED = {"vla_restored", "chunk_resumed", "copilot_up"}


def log_kind(kind: str, fields: dict[str, Any]) -> tuple[str, dict[str, Any]]:
    """Map a loop event onto the log's vocabulary."""
    kind = _RENAMED.get(kind, kind)
    if kind in EVENT_KINDS:
        return kind, fields
    return "fault", {"what": kind, "recovered": kind in _RECOVERED, **fields}


class RedisSink:
    """One episode's writer.

    Args:
        url: Redis URL.
        episode_id: the gateway's episode id.
        spec: the episode, written as start metadata.
        robot_id: written as metadata.
        jpeg_quality: camera frames' JPEG quality.
    """

    def __init__(
        self,
        url: str,
        episode_id: str,
        spec: EpisodeSpec,
        robot_id: str = "",
        jpeg_quality: int = 85,
        max_pending: int = 4096,
    ):
        extra: dict[str, str | int | float] = {"robot_id": robot_id, "max_steps": spec.max_steps}
        extra["copilot_hand"] = spec.copilot_hand or ""
        self.writer = EpisodeWriter(url, episode_id, task=spec.task, instruction=spec.instruction, mode=spec.mode,
                                    seed=spec.seed, extra=extra)  # fmt: skip
        self.quality = jpeg_quality
        self._sim_time = 0.0
        self.errors = 0
        self._last_error_log = 0.0
        # The loop thread only queues references; building, validating and encoding records (JPEG included)
        # happens on this sink's own thread, which runs while the loop sleeps between ticks.
        self._pending: deque[tuple[str, Any]] = deque()
        self._max_pending = max_pending
        self._cond = threading.Condition()
        self._closed = False
        self._thread = threading.Thread(target=self._encode_loop, name=f"eplog-{episode_id}", daemon=True)
        self._thread.start()

    def _failed(self, what: str, exc: Exception) -> None:
        """A record the log refused: count it and say so (rate-limited); never stop the robot for it."""
        self.errors += 1
        if time.monotonic() - self._last_error_log > 1.0:
            self._last_error_log = time.monotonic()
            log.error("episode log refused a %s (%d so far): %s", what, self.errors, exc)

    # --- loop thread: queue a reference and return ----------------------------------------------

    def _put(self, kind: str, item: Any) -> None:
        with self._cond:
            while len(self._pending) >= self._max_pending and not self._closed:
                self._cond.wait(0.1)  # back-pressure, never a dropped record
            if not self._closed:
                self._pending.append((kind, item))
                self._cond.notify()
                return
        try:  # after close the encoder is gone: try inline, so a late record is refused loudly, not lost silently
            self._encode(kind, item)
        except Exception as exc:
            self._failed(kind, exc)

    def frame(self, rec: TickRecord) -> None:
        self._put("frame", rec)

    def event(self, kind: str, step: int, fields: dict[str, Any]) -> None:
        self._put("event", (kind, step, fields, time.time()))

    def image(self, step: int, camera: str, rgb: np.ndarray, sim_time: float) -> None:
        self._put("image", (step, camera, rgb, time.time()))

    def backlog(self) -> tuple[int, int]:
        """(records not yet in Redis: queued here or in the writer, of those spilled to disk), for ``/metrics``."""
        st = self.writer.stats()
        return len(self._pending) + st.pending, st.spilled

    def close(self) -> None:
        """Encode what is queued, then flush the writer."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
        self._thread.join()
        try:
            self.writer.close(timeout=3.0)
        except Exception as exc:  # records stay in the spill directory; a later writer replays them
            log.warning("episode log close: %s", exc)

    # --- the sink's thread: build, validate, encode, append ----------------------------------------

    def _encode_loop(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._closed:
                    self._cond.wait()
                if not self._pending:
                    return
                batch = list(self._pending)
                self._pending.clear()
                self._cond.notify_all()
            for kind, item in batch:
                try:
                    self._encode(kind, item)
                except Exception as exc:
                    self._failed(kind, exc)

    def _encode(self, kind: str, item: Any) -> None:
        if kind == "frame":
            rec: TickRecord = item
            self._sim_time = rec.sim_time
            self.writer.append_frame(Frame(
                rec.step, rec.state, rec.command, rec.force, rec.tactile, rec.vla_action, rec.hand_sources,  # type: ignore[arg-type]
                rec.trigger, rec.sim_time, rec.wall_time,
            ))  # fmt: skip
        elif kind == "event":
            name, step, fields, wall = item
            name, payload = log_kind(name, fields)
            self.writer.append_event(Event(name, step, payload, wall, self._sim_time))
            if name == "stop" and payload.get("success") is not None:
                self.writer.update_metadata(success=int(bool(payload["success"])))
        else:
            step, camera, rgb, wall = item
            self.writer.append_image(ImageRecord.from_rgb(camera, step, rgb, self.quality, wall))

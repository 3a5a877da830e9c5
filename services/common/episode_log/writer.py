"""``EpisodeWriter``: lossless, never-blocking logging of one episode to Redis Streams (DESIGN §5).

The caller's thread validates and encodes a record, then puts one op on a bounded in-memory queue
(or, when the queue is full or Redis is away, appends it to the episode's spill file). It never
touches the network. A background thread drains the queue in pipelined batches. Records reach
Redis in exactly the order they were appended: memory queue, then spill segments, oldest first.

When Redis is unreachable (connection refused, reset or timed out after ``socket_timeout``), the
drain thread moves what it holds in memory into the spill, callers append to the spill directly,
and the thread PINGs with backoff; once Redis answers, it replays the spill in order and then goes
back to the queue. Ids derived from the step make every retry idempotent.

Guarantees:
    ``append_*`` raise ``ValidationError`` for a bad record (nothing queued) and otherwise return in
    microseconds; a record is lost only if the disk is unwritable *and* Redis is down (then
    ``UnavailableError``). ``flush(t)`` returns once everything appended before it is in Redis and
    raises ``UnavailableError`` (with the reason) if that has not happened within ``t`` seconds;
    nothing is dropped when it raises. ``close(t)`` writes the end metadata, flushes and stops the
    thread; if Redis is still down it leaves the rest fsynced in the spill directory, where the next
    writer of that episode or :func:`replay_spill` picks it up, and raises ``UnavailableError``.

One writer per episode at a time. An entry id names a record: a writer that resumes an episode
(same id, same spill directory) re-sends the same records for the same steps, as a retry does;
a different event at an already-written (step, seq) would be taken for a retry and not stored.
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import time
import weakref
from collections.abc import Mapping
from pathlib import Path

import redis

from services.common.episode_log import schema
from services.common.episode_log.config import MODES, WriterConfig, WriterStats
from services.common.episode_log.drain import Drainer
from services.common.episode_log.ops import Op
from services.common.episode_log.outbox import Outbox
from services.common.episode_log.records import Event, Frame, ImageRecord
from services.common.episode_log.spill import SpillLog, replay_directory
from services.common.errors import ConflictError, UnavailableError, ValidationError
from services.common.redis_conn import connect

log = logging.getLogger(__name__)
_LIVE: weakref.WeakSet[EpisodeWriter] = weakref.WeakSet()


class EpisodeWriter:
    """Writes one episode: metadata on open, frames/events/images while running, end metadata on close.

    Args:
        url: Redis URL (see ``services.common.redis_conn.ensure_redis``).
        episode_id: ``[A-Za-z0-9_.-]{1,128}``; reopening an id resumes it idempotently.
        task, instruction, mode, seed: start metadata; ``mode`` is ``autonomous|teleop|shared``.
        extra: more metadata fields (str/int/float values).
        config: queue, batch, spill and timeout settings.

    Example:
        >>> with EpisodeWriter(url, "ep-1", task="pick", mode="teleop") as w:
        ...     w.append_frame(frame)
    """

    def __init__(
        self,
        url: str,
        episode_id: str,
        *,
        task: str = "",
        instruction: str = "",
        mode: str = "autonomous",
        seed: int = 0,
        extra: Mapping[str, str | int | float] | None = None,
        config: WriterConfig | None = None,
    ) -> None:
        self.episode_id = schema.check_episode_id(episode_id)
        if mode not in MODES:
            raise ValidationError("mode", f"expected one of {list(MODES)}, got {mode!r}")
        meta = {"episode_id": episode_id, "task": task, "instruction": instruction, "mode": mode, "seed": int(seed)}
        meta |= {"status": schema.STATUS_RECORDING, "schema": schema.SCHEMA_VERSION, **(extra or {})}
        start_meta = _strings(meta)  # validated before anything is created
        self.config = cfg = config or WriterConfig()
        self.url = url
        self._keys = schema.episode_keys(episode_id)
        spill = SpillLog(cfg.resolved_spill_dir() / episode_id)
        self._box = Outbox(spill, cfg.queue_size)  # leftovers of an earlier run go first
        self._lock = self._box.lock
        self._seq = spill.next_seq
        self._closed = False
        self._last_frame, self._last_image, self._last_event = -1, (-1, -1), (-1, -1)
        self.n_frames = self.n_images = self.n_events = 0
        self._started_at = time.time()
        client = connect(url, socket_timeout=cfg.socket_timeout)
        self._drainer = Drainer(self._box, client, cfg, episode_id=episode_id, url=url)
        with self._lock:
            self._submit(("hnx", self._keys[0], "started_at", repr(self._started_at)))
            self._submit(("h", self._keys[0], start_meta))
            self._submit(("znx", schema.INDEX_KEY, self._started_at, episode_id))
        self._drainer.start()
        _track(self)

    # --- caller side: validate, then queue (or spill); never the network ---------------------

    def append_frame(self, frame: Frame) -> None:
        """Log one control tick. Steps must strictly increase.

        Raises:
            ValidationError: not a Frame, or its step is not above the last one.
            ConflictError: the writer is closed.
        """
        if not isinstance(frame, Frame):
            raise ValidationError("frame", f"expected a Frame, got {type(frame).__name__}")
        op = ("x", self._keys[1], schema.entry_id(frame.step), frame.to_msgpack())
        with self._lock:
            if frame.step <= self._last_frame:
                raise ValidationError(
                    "step", f"frame steps must strictly increase: {frame.step} after {self._last_frame}"
                )
            self._submit(op)
            self._last_frame = frame.step
            self.n_frames += 1

    def append_event(self, event: Event) -> None:
        """Log one event. Steps must not decrease; events of one step keep their order.

        Raises:
            ValidationError: not an Event, or its step is below the last event's.
            ConflictError: the writer is closed.
        """
        if not isinstance(event, Event):
            raise ValidationError("event", f"expected an Event, got {type(event).__name__}")
        payload = event.to_msgpack()
        with self._lock:
            last_step, last_seq = self._last_event
            if event.step < last_step:
                raise ValidationError("step", f"event steps must not decrease: {event.step} after {last_step}")
            seq = last_seq + 1 if event.step == last_step else 0
            self._submit(("x", self._keys[3], schema.entry_id(event.step, seq), payload))
            self._last_event = (event.step, seq)
            self.n_events += 1

    def append_image(self, image: ImageRecord) -> None:
        """Log one JPEG frame. Per episode, (step, camera index in ``CAMERAS``) must strictly increase.

        Raises:
            ValidationError: not an ImageRecord, or out of order.
            ConflictError: the writer is closed.
        """
        if not isinstance(image, ImageRecord):
            raise ValidationError("image", f"expected an ImageRecord, got {type(image).__name__}")
        key = (image.step, schema.CAMERA_INDEX[image.camera])
        op = ("x", self._keys[2], schema.entry_id(*key), image.to_msgpack())
        with self._lock:
            if key <= self._last_image:
                raise ValidationError(
                    "step", f"images must come in (step, camera) order: {key} after {self._last_image}"
                )
            self._submit(op)
            self._last_image = key
            self.n_images += 1

    def update_metadata(self, **fields: str | int | float) -> None:
        """Set metadata fields (e.g. ``success=1``) through the same ordered, lossless path."""
        if not fields:
            return
        with self._lock:
            self._submit(("h", self._keys[0], _strings(fields)))

    def _submit(self, op: Op) -> None:
        """Hand ``op`` to the outbox (queue, or spill when full or Redis is away). Caller holds ``_lock``."""
        if self._closed:
            raise ConflictError(f"episode {self.episode_id}: the writer is closed")
        try:
            self._box.put(self._seq, op)
        except OSError as exc:
            raise UnavailableError(f"episode log: queue full and spill failed ({exc})") from exc
        self._seq += 1
        self._drainer.wake()

    # --- lifecycle --------------------------------------------------------------------------

    def flush(self, timeout: float | None = 10.0) -> None:
        """Block until everything appended so far is in Redis.

        Raises:
            UnavailableError: not done within ``timeout`` seconds; the message says why (Redis down
                since when, how much is spilled where). Nothing is lost; writing goes on.
        """
        with self._lock:
            target = self._box.submitted
        if not self._drainer.wait_done(target, timeout):
            raise UnavailableError(f"episode {self.episode_id}: flush timed out: {self._drainer.reason()}")

    def close(self, status: str = schema.STATUS_COMPLETE, timeout: float | None = 10.0) -> None:
        """Write end metadata, flush, stop the thread. A second call is a no-op.

        Raises:
            UnavailableError: Redis still down at the deadline; the rest is fsynced in
                ``stats().spill_dir`` for a later writer of this episode or :func:`replay_spill`.
        """
        with self._lock:
            if self._closed:
                return
            end = {"ended_at": repr(time.time()), "status": status, "n_frames": self.n_frames}
            end |= {"n_images": self.n_images, "n_events": self.n_events, "last_step": self._last_frame}
            self._submit(("h", self._keys[0], _strings(end)))
            self._closed = True
            target = self._box.submitted
        ok = self._drainer.wait_done(target, timeout)
        reason = self._drainer.reason()
        self._shutdown()
        _LIVE.discard(self)
        if not ok:
            raise UnavailableError(f"episode {self.episode_id}: closed with records spilled: {reason}")

    def _shutdown(self) -> None:
        """Stop the thread, move anything still in memory to the spill, fsync, drop empty spill dirs."""
        self._drainer.stop()
        with self._lock:
            self._closed = True
            mem = self._box.take_memory()
        spill = self._box.spill
        self._box.spill_memory(mem)
        spill.close()
        if not spill.segments:
            with contextlib.suppress(OSError):  # a dead-letter file is there
                spill.dir.rmdir()

    def stats(self) -> WriterStats:
        """Counters for health checks and tests."""
        return self._drainer.stats()

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type: object, *_: object) -> None:
        self.close(status=schema.STATUS_COMPLETE if exc_type is None else "aborted")


def _strings(fields: Mapping[str, object]) -> dict[str, str]:
    """Metadata values as strings (Redis hashes hold strings); floats via repr, so they read back exactly."""
    out = {}
    for k, v in fields.items():
        if not isinstance(v, str | int | float) or isinstance(v, bool):
            raise ValidationError(f"metadata.{k}", f"expected str, int or float, got {type(v).__name__}")
        out[k] = repr(v) if isinstance(v, float) else str(v)
    return out


def replay_spill(url: str, spill_dir: str | Path | None = None, episode_id: str | None = None) -> int:
    """Replay leftover spill segments (e.g. after a crash) into Redis; returns the records replayed.

    Args:
        url: Redis URL.
        spill_dir: the spill root (default: ``WriterConfig().resolved_spill_dir()``).
        episode_id: one episode, or None for every episode directory found.

    Raises:
        redis.ConnectionError, redis.TimeoutError: Redis unreachable (what was replayed stays replayed).
    """
    root = Path(spill_dir) if spill_dir is not None else WriterConfig().resolved_spill_dir()
    dirs = [root / episode_id] if episode_id else sorted(p for p in root.glob("*") if p.is_dir())
    client = connect(url)
    try:
        return sum(replay_directory(client, d) for d in dirs if d.is_dir())
    finally:
        client.close()


_hook_registered = False


def _track(writer: EpisodeWriter) -> None:
    """Remember an open writer; the exit hook is registered with the first one.

    atexit runs hooks last-registered-first, so registering here (after any embedded Redis the
    writer talks to was started, and its stop hook registered) lets writers flush before it stops.
    """
    global _hook_registered
    if not _hook_registered:
        atexit.register(_close_at_exit)
        _hook_registered = True
    _LIVE.add(writer)


def _close_at_exit() -> None:
    """At interpreter exit: give each open writer a moment to flush, then spill the rest to disk."""
    for w in list(_LIVE):
        try:
            w._drainer.wait_done(w._box.submitted, w.config.exit_flush_s)
            w._shutdown()
        except (OSError, redis.RedisError) as exc:  # exit path: report, never raise
            log.error("episode %s: shutdown at exit failed: %s", w.episode_id, exc)

"""The drain thread of an ``EpisodeWriter``: queue and spill -> pipelined Redis writes, in order.

One loop, one owner (the writer, which stops it on close):
1. take a batch: the in-memory queue first (oldest), else the next spill records;
2. write it in one pipeline; settle what landed (idempotent retries count as written);
3. on an unreachable Redis, move memory into the spill, then PING with backoff until it answers.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import redis

from services.common.episode_log.config import WriterConfig, WriterStats
from services.common.episode_log.ops import Applied, Op, apply_ops, unpack_op
from services.common.episode_log.outbox import Outbox
from services.common.episode_log.spill import write_dead_letters

log = logging.getLogger(__name__)
DOWN_ERRORS = (redis.ConnectionError, redis.TimeoutError, OSError)
"""Errors meaning "Redis unreachable" (redis-py's BusyLoadingError is a ConnectionError)."""


class Drainer:
    """Background writer thread for one episode: takes records out of its ``Outbox`` into Redis.

    Args:
        outbox: the queue, spill and counters it shares with the episode's writer.
        client: a Redis connection of its own (closed on ``stop``).
        config: batch size, backoff, fsync interval and socket timeout.
        episode_id: names the thread and the log lines.
        url: the Redis URL, for error messages.
    """

    def __init__(self, outbox: Outbox, client: redis.Redis, config: WriterConfig, *, episode_id: str, url: str) -> None:
        self._box = outbox
        self._client = client
        self._config = config
        self._episode_id = episode_id
        self._url = url
        self._wake = threading.Event()
        self._halt = threading.Event()
        self._idle = False
        self._cv = threading.Condition()
        self._done = 0
        self._up, self._down_since, self._last_error = True, 0.0, ""
        self._duplicates = self._rejected = self._batches = self._outages = self._streak = 0
        self._last_sync = time.monotonic()
        self._thread = threading.Thread(target=self._run, name=f"episode-log-{episode_id}", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def wake(self) -> None:
        """Called by appenders; costs nothing unless the thread is idle."""
        if self._idle:
            self._wake.set()

    def stop(self) -> None:
        """Ask the loop to end and wait for it (at most one in-flight round trip)."""
        self._halt.set()
        self._wake.set()
        if self._thread.is_alive() and self._thread is not threading.current_thread():
            self._thread.join(timeout=4 * self._config.socket_timeout + 2.0)
        self._client.close()

    def wait_done(self, target: int, timeout: float | None) -> bool:
        """Wait until ``target`` ops are settled in Redis; False on timeout."""
        with self._cv:
            return self._cv.wait_for(lambda: self._done >= target, timeout)

    def reason(self) -> str:
        """Why records are still pending, in one line."""
        box = self._box
        where = box.where()
        if not self._up:
            since = time.strftime("%H:%M:%S", time.localtime(self._down_since))
            return f"Redis at {self._url} unreachable since {since} ({self._last_error}); {where}"
        return f"{box.submitted - self._done} records pending ({where}); last error: {self._last_error or 'none'}"

    def stats(self) -> WriterStats:
        box = self._box
        return WriterStats(
            submitted=box.submitted,
            written=self._done,
            pending=box.submitted - self._done,
            spilled=box.spill.pending,
            duplicates=self._duplicates,
            rejected=self._rejected,
            batches=self._batches,
            outages=self._outages,
            redis_up=self._up,
            last_error=self._last_error,
            spill_dir=box.spill.dir,
        )

    # --- the loop ---------------------------------------------------------------------------

    def _run(self) -> None:
        while not self._halt.is_set():
            batch, from_spill = self._next_batch()
            if batch is None:
                self._sleep_idle()
            elif batch and not self._write(batch, from_spill):
                self._wait_for_redis()
            if self._box.spilling and time.monotonic() - self._last_sync >= self._config.sync_interval_s:
                self._sync()

    def _next_batch(self) -> tuple[list[Any] | None, bool]:
        """``(items, from_spill)``; items None when idle, [] when the caller should simply loop again."""
        box, n = self._box, self._config.batch_size
        with box.lock:
            if box.queue:
                q = box.queue
                return [q.popleft() for _ in range(min(n, len(q)))], False
            if not box.spilling:
                return None, False
        bodies = box.spill.peek(n)
        if bodies:
            return bodies, True
        with box.lock:
            if box.spill.drained():
                box.spilling = False  # spill replayed to its end: callers go back to the queue
        return [], True

    def _write(self, batch: list[Any], from_spill: bool) -> bool:
        """Write one batch; True when all of it is settled."""
        ops: list[Op] = [unpack_op(b) for b in batch] if from_spill else [op for _, op in batch]
        try:
            res = apply_ops(self._client, ops)
        except (*DOWN_ERRORS, redis.RedisError) as exc:  # any failure: nothing settled, retry all later
            self._went_down(exc, [] if from_spill else batch)
            return False
        self._settle(res, from_spill)
        if res.error is not None:
            self._went_down(res.error, [] if from_spill else batch[res.done :])
            return False
        self._streak = 0
        return True

    def _settle(self, res: Applied, from_spill: bool) -> None:
        if res.rejected:
            write_dead_letters(self._box.spill.dir, res.rejected)
        if from_spill:
            self._box.spill.commit(res.done)
        self._duplicates += res.duplicates
        self._rejected += len(res.rejected)
        self._batches += 1
        with self._cv:
            self._done += res.done
            self._cv.notify_all()

    def _went_down(self, exc: BaseException, held: list[tuple[int, Op]]) -> None:
        """Redis failed: record why, and move what memory holds into the spill (oldest first)."""
        box = self._box
        self._last_error = f"{type(exc).__name__}: {exc}"
        if self._up:
            self._up, self._down_since = False, time.time()
            self._outages += 1
            log.warning("episode %s: Redis unavailable (%s); spilling to %s", self._episode_id, exc, box.spill.dir)
        with box.lock:
            rest = held + box.take_memory()
            box.spilling = True
        try:
            box.spill_memory(rest)
        except OSError as err:  # disk trouble too: keep the records in memory, still oldest first
            log.error("episode %s: cannot spill (%s); holding %d records in memory", self._episode_id, err, len(rest))
            with box.lock:
                box.queue.extendleft(reversed(rest))

    def _wait_for_redis(self) -> None:
        """Back off (doubling) until PING answers or the writer stops."""
        cfg = self._config
        while not self._halt.is_set():
            self._streak += 1
            if self._halt.wait(min(cfg.backoff_min_s * 2 ** (self._streak - 1), cfg.backoff_max_s)):
                return
            self._sync()
            try:
                self._client.ping()
            except (*DOWN_ERRORS, redis.RedisError) as exc:
                self._last_error = f"{type(exc).__name__}: {exc}"
                continue
            if not self._up:
                log.warning("episode %s: Redis back after %.1f s", self._episode_id, time.time() - self._down_since)
            self._up = True
            return

    def _sleep_idle(self) -> None:
        self._idle = True
        with self._box.lock:
            busy = bool(self._box.queue) or self._box.spilling
        if not busy:
            self._wake.wait(0.5)
        self._wake.clear()
        self._idle = False

    def _sync(self) -> None:
        self._last_sync = time.monotonic()
        try:
            self._box.spill.sync()
        except OSError as exc:
            log.error("episode %s: spill fsync failed: %s", self._episode_id, exc)

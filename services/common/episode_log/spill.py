"""Local append-only spill for records that could not reach Redis yet (DESIGN §5).

One directory per episode holds ordered *segments*, ``{first_seq:020d}.spill``. A record is
``<u32 length><u32 crc32>`` followed by ``length`` bytes (a msgpack-encoded Redis op). Records are
replayed oldest segment first, in file order; a segment is deleted once all of it is in Redis.

Order: a writer only ever appends to the newest segment, which it created itself, or (when Redis goes away) puts what it
held in memory into a new segment whose first seq is lower than every segment on disk, because
those records are older. Replay therefore reproduces the caller's order exactly.

Fsync policy: every record is one ``write(2)`` (no user-space buffer), so a process crash loses
nothing that was appended. ``sync()`` fsyncs the newest segment and the directory; the writer calls
it about once a second while spilling, after moving memory to disk, and on close, so a power loss
loses at most about a second of spilled records. A torn or corrupt record (power loss) ends its
segment's replay with a logged error.

``replay_directory`` replays a directory left behind (e.g. by a crash) into Redis; ops Redis cannot
place in order go to ``rejected.log`` beside the segments, in the same framing.
"""

from __future__ import annotations

import logging
import os
import struct
import threading
import zlib
from collections.abc import Iterator
from pathlib import Path

import redis

from services.common.episode_log.ops import Op, apply_ops, pack_op, unpack_op
from services.common.errors import UnavailableError

log = logging.getLogger(__name__)
_HEADER = struct.Struct("<II")
SUFFIX = ".spill"
DEAD_LETTERS = "rejected.log"


def frame_record(body: bytes) -> bytes:
    """``body`` with its length and CRC32 header."""
    return _HEADER.pack(len(body), zlib.crc32(body)) + body


class SpillLog:
    """The ordered spill segments of one episode.

    ``append`` is called by the writer's callers (under the ``Outbox`` lock), ``prepend``, ``peek`` and
    ``commit`` by its drain thread alone; an internal lock guards the segment list between them.

    Args:
        directory: the episode's spill directory (created when the first record spills; leftover
            segments in it are replayed first).
    """

    def __init__(self, directory: str | Path) -> None:
        self.dir = Path(directory)  # created on the first spilled record, so a healthy episode leaves none
        self._mu = threading.Lock()
        self._segments = sorted(self.dir.glob(f"*{SUFFIX}")) if self.dir.is_dir() else []
        self._sizes = {p: p.stat().st_size for p in self._segments}
        self._live: Path | None = None  # the segment this instance appends to; leftovers are never appended
        self._tail_fd: int | None = None
        self._read_off = 0  # committed byte offset into the oldest segment
        self._peek_ends: list[int] = []  # byte offset after each record of the last peek
        self.pending = 0
        """Records on disk not yet committed."""
        self.corrupt = 0
        """Segments whose replay stopped early at a torn or corrupt record."""
        self.next_seq = 0
        """A seq newer than every record on disk."""
        for path in self._segments:
            n = sum(1 for _ in self._scan(path, 0, self._sizes[path]))
            self.pending += n
            self.next_seq = max(self.next_seq, int(path.stem) + n)

    def __len__(self) -> int:
        return self.pending

    @property
    def segments(self) -> list[Path]:
        """Segment files, oldest first."""
        with self._mu:
            return list(self._segments)

    def append(self, seq: int, body: bytes) -> None:
        """Append one record at the end (newest). ``seq`` names the segment when a new one is opened."""
        data = frame_record(body)
        with self._mu:
            if self._live is None or self._tail_fd is None:
                path = self.dir / f"{seq:020d}{SUFFIX}"
                if self._segments and path <= self._segments[-1]:
                    raise RuntimeError(f"spill order violated: {path.name} not newer than {self._segments[-1].name}")
                self.dir.mkdir(parents=True, exist_ok=True)
                self._tail_fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
                self._segments.append(path)
                self._sizes[path] = 0
                self._live = path
            os.write(self._tail_fd, data)
            self._sizes[self._live] += len(data)  # published after the write: readers never see half a record
            self.pending += 1

    def prepend(self, first_seq: int, bodies: list[bytes]) -> None:
        """Write ``bodies`` (older than everything on disk) as a new oldest segment, fsynced."""
        if not bodies:
            return
        path = self.dir / f"{first_seq:020d}{SUFFIX}"
        data = b"".join(frame_record(b) for b in bodies)
        self.dir.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        try:
            os.write(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        with self._mu:
            if self._segments and (path >= self._segments[0] or self._read_off):
                raise RuntimeError(f"spill order violated: {path.name} not older than {self._segments[0].name}")
            self._segments.insert(0, path)
            self._sizes[path] = len(data)
            self.pending += len(bodies)
        self._fsync_dir()

    def peek(self, max_records: int) -> list[bytes]:
        """Up to ``max_records`` of the oldest records not yet committed (never crossing a segment)."""
        while True:
            with self._mu:
                if not self._segments:
                    return []
                head, size, last = self._segments[0], self._sizes[self._segments[0]], len(self._segments) == 1
            out: list[bytes] = []
            self._peek_ends = []
            for body, pos in self._scan(head, self._read_off, size):
                out.append(body)
                self._peek_ends.append(pos)
                if len(out) >= max_records:
                    break
            if out or last:
                return out
            with self._mu:
                self._drop_head()  # an older segment read to its end: done

    def commit(self, n: int) -> None:
        """Mark the first ``n`` records of the last ``peek`` as stored in Redis."""
        if n <= 0:
            return
        with self._mu:
            self._read_off = self._peek_ends[n - 1]
            self._peek_ends = []
            self.pending -= n
            if len(self._segments) > 1 and self._read_off >= self._sizes[self._segments[0]]:
                self._drop_head()

    def drained(self) -> bool:
        """True, with the last segment removed, when every record is committed.

        Call it under the ``Outbox`` lock, so that no append can slip in between the check and the
        writer switching back to its in-memory queue.
        """
        with self._mu:
            if len(self._segments) > 1 or (self._segments and self._read_off < self._sizes[self._segments[0]]):
                return False
            if self._segments:
                self._drop_head()
            return True

    def sync(self) -> None:
        """fsync the newest segment and the directory."""
        with self._mu:
            if self._tail_fd is not None:
                os.fsync(self._tail_fd)
        self._fsync_dir()

    def close(self) -> None:
        """fsync and close the open segment; files stay on disk for a later replay."""
        self.sync()
        with self._mu:
            if self._tail_fd is not None:
                os.close(self._tail_fd)
            self._tail_fd, self._live = None, None

    def _drop_head(self) -> None:
        """Remove the oldest segment (caller holds ``_mu``)."""
        head = self._segments.pop(0)
        if head == self._live:
            if self._tail_fd is not None:
                os.close(self._tail_fd)
            self._tail_fd, self._live = None, None
        self._sizes.pop(head, None)
        head.unlink(missing_ok=True)
        self._read_off = 0
        self._peek_ends = []

    def _fsync_dir(self) -> None:
        if not self.dir.is_dir():
            return
        fd = os.open(self.dir, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def _corrupt(self, path: Path, pos: int, what: str) -> None:
        log.error("spill %s: %s at byte %d; the rest of this segment is skipped", path, what, pos)
        with self._mu:
            self._sizes[path] = pos  # the segment ends here as far as replay is concerned
            self.corrupt += 1

    def _scan(self, path: Path, offset: int, size: int) -> Iterator[tuple[bytes, int]]:
        """Yield ``(body, end_offset)`` for whole records in ``[offset, size)``."""
        with open(path, "rb") as f:
            f.seek(offset)
            pos = offset
            while pos + _HEADER.size <= size:
                length, crc = _HEADER.unpack(f.read(_HEADER.size))
                if pos + _HEADER.size + length > size:
                    self._corrupt(path, pos, "torn record")
                    return
                body = f.read(length)
                if zlib.crc32(body) != crc:
                    self._corrupt(path, pos, "CRC mismatch")
                    return
                pos += _HEADER.size + length
                yield body, pos


def write_dead_letters(directory: Path, ops: list[Op]) -> None:
    """Keep ops Redis cannot take in order in ``rejected.log`` (same framing as the spill)."""
    log.error("episode log: %d op(s) could not be placed in order; kept in %s", len(ops), directory / DEAD_LETTERS)
    directory.mkdir(parents=True, exist_ok=True)
    with open(directory / DEAD_LETTERS, "ab") as f:
        f.write(b"".join(frame_record(pack_op(op)) for op in ops))


def replay_directory(client: redis.Redis, directory: Path) -> int:
    """Replay one episode's leftover spill into Redis, in order; returns the ops replayed.

    Do not point it at the spill of a writer that is still running.

    Raises:
        UnavailableError: Redis failed part-way (what was replayed stays replayed).
    """
    spill = SpillLog(directory)
    n = 0
    try:
        while bodies := spill.peek(256):
            res = apply_ops(client, [unpack_op(b) for b in bodies])
            if res.rejected:
                write_dead_letters(directory, res.rejected)
            spill.commit(res.done)
            n += res.done
            if res.error is not None:
                raise UnavailableError(f"replay of {directory} stopped: {res.error}")
        spill.drained()
    finally:
        spill.close()
    if not spill.segments and not any(directory.iterdir()):
        directory.rmdir()
    return n

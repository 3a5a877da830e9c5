"""Settings and counters of the episode-log writer."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Final

MODES: Final = ("autonomous", "teleop", "shared")
SPILL_ENV: Final = "DEXMODE_SPILL_DIR"


def default_spill_dir() -> Path:
    """``$DEXMODE_SPILL_DIR``, else ``$XDG_STATE_HOME/dexmode/spill``, else ``~/.local/state/dexmode/spill``.

    Not under /tmp: spilled records must survive a reboot.
    """
    if os.environ.get(SPILL_ENV):
        return Path(os.environ[SPILL_ENV])
    state = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(state) / "dexmode" / "spill"


@dataclass(frozen=True)
class WriterConfig:
    """How an ``EpisodeWriter`` queues, batches and spills.

    Attributes:
        queue_size: records held in memory before callers append to the spill file instead.
        batch_size: ops per pipelined round trip.
        spill_dir: spill root (one sub-directory per episode); None uses :func:`default_spill_dir`.
        socket_timeout: seconds before a silent Redis counts as down.
        backoff_min_s: first wait between reconnect attempts; doubles up to ``backoff_max_s``.
        backoff_max_s: longest wait between reconnect attempts.
        sync_interval_s: fsync the spill about this often while spilling.
        exit_flush_s: at interpreter exit, how long an unclosed writer may still flush.
    """

    queue_size: int = 8192
    batch_size: int = 256
    spill_dir: str | Path | None = None
    socket_timeout: float = 1.0
    backoff_min_s: float = 0.05
    backoff_max_s: float = 1.0
    sync_interval_s: float = 1.0
    exit_flush_s: float = 2.0

    def resolved_spill_dir(self) -> Path:
        """The spill root actually used."""
        return Path(self.spill_dir) if self.spill_dir is not None else default_spill_dir()


@dataclass(frozen=True)
class WriterStats:
    """A snapshot of a writer's progress.

    Attributes:
        submitted: ops accepted from callers (incl. metadata ops and leftovers of an earlier run).
        written: ops settled in Redis (written, found already present, or dead-lettered).
        pending: ``submitted - written``.
        spilled: of those pending, how many sit in the spill file.
        duplicates: retried writes found already present (counted once, never duplicated).
        rejected: ops that could not be placed in order, kept in ``rejected.log`` (should stay 0).
        batches: pipelined round trips that succeeded.
        outages: times Redis went from reachable to unreachable.
        redis_up: whether the last attempt reached Redis.
        last_error: the last Redis error, or "".
        spill_dir: this episode's spill directory.
    """

    submitted: int
    written: int
    pending: int
    spilled: int
    duplicates: int
    rejected: int
    batches: int
    outages: int
    redis_up: bool
    last_error: str
    spill_dir: Path

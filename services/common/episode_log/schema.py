"""Redis key layout and entry ids of the episode log (DESIGN §5).

Keys, for an episode ``{id}``:

- ``dexmode:episode:{id}:frames`` stream, one entry per control tick, id ``{step+1}-0``.
- ``dexmode:episode:{id}:images`` stream, one entry per camera frame, id ``{step+1}-{camera_index}``
  (camera index in ``embodiment.CAMERAS`` order).
- ``dexmode:episode:{id}:events`` stream, id ``{step+1}-{seq}``, ``seq`` counting the events of one step.
- ``dexmode:episode:{id}`` hash, the metadata (all values stored as strings).
- ``dexmode:episodes`` sorted set, member = episode id, score = ``started_at`` (unix seconds); it lists
  episodes in start order with ``ZRANGE`` in O(log n + k), and a delete is one ``ZREM``.

Every stream entry has one field, ``m``: a msgpack map whose arrays are raw little-endian float32
bytes. Ids are ``step + 1`` because Redis refuses the id ``0-0``. Because the ids are derived from
the step, a retried ``XADD`` of an entry already stored fails with "equal or smaller" instead of
duplicating it; the writer checks the entry is there and counts it as written.
Streams are never trimmed; only an explicit delete removes them.
"""

from __future__ import annotations

import re
from typing import Final

from services.common import embodiment as emb

PREFIX: Final = "dexmode"
INDEX_KEY: Final = f"{PREFIX}:episodes"
FIELD: Final = b"m"
"""The one field of every stream entry (msgpack bytes)."""
SCHEMA_VERSION: Final = 1

EVENT_KINDS: Final = (
    "start",
    "stop",
    "mode_switch",
    "pedal",
    "copilot_engage",
    "copilot_release",
    "chunk_received",
    "fault",
    "estop",
    "estop_reset",
)
CAMERA_INDEX: Final = {cam: i for i, cam in enumerate(emb.CAMERAS)}

STATUS_RECORDING: Final = "recording"
STATUS_COMPLETE: Final = "complete"

_ID_RE: Final = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.\-]{0,127}$")


def check_episode_id(episode_id: str) -> str:
    """Return ``episode_id`` if it is a safe key and file-name part (``[A-Za-z0-9_.-]``, ≤ 128), else raise."""
    from services.common.errors import ValidationError

    if not isinstance(episode_id, str) or not _ID_RE.match(episode_id):
        raise ValidationError("episode_id", f"expected 1-128 chars of [A-Za-z0-9_.-], got {episode_id!r}")
    return episode_id


def meta_key(episode_id: str) -> str:
    """Key of the metadata hash."""
    return f"{PREFIX}:episode:{episode_id}"


def frames_key(episode_id: str) -> str:
    """Key of the frames stream."""
    return f"{PREFIX}:episode:{episode_id}:frames"


def images_key(episode_id: str) -> str:
    """Key of the images stream."""
    return f"{PREFIX}:episode:{episode_id}:images"


def events_key(episode_id: str) -> str:
    """Key of the events stream."""
    return f"{PREFIX}:episode:{episode_id}:events"


def episode_keys(episode_id: str) -> tuple[str, str, str, str]:
    """All keys of one episode: metadata, frames, images, events."""
    return meta_key(episode_id), frames_key(episode_id), images_key(episode_id), events_key(episode_id)


def entry_id(step: int, seq: int = 0) -> str:
    """Stream entry id of ``(step, seq)``: ``"{step+1}-{seq}"``."""
    return f"{step + 1}-{seq}"


def parse_entry_id(raw: bytes | str) -> tuple[int, int]:
    """Inverse of :func:`entry_id`: ``b"11-2"`` -> ``(10, 2)``."""
    text = raw.decode() if isinstance(raw, bytes) else raw
    ms, _, seq = text.partition("-")
    return int(ms) - 1, int(seq)

"""The lossless episode log on Redis Streams (DESIGN §5).

    from services.common.episode_log import EpisodeReader, EpisodeWriter, Event, Frame
    from services.common.redis_conn import ensure_redis

    url = ensure_redis()
    with EpisodeWriter(url, "ep-42", task="pick_cube", mode="teleop") as log:
        log.append_event(Event("start", step=0))
        log.append_frame(Frame(step=0, state=q, action=a, force=f, tactile=g))
    frames = list(EpisodeReader(url).frames("ep-42"))

Modules: ``schema`` (keys and ids), ``records`` (typed records and their msgpack form), ``writer``
(the caller's side: validate, order, queue), ``outbox`` (queue, spill and counters shared by the writer
and its thread), ``spill`` (the append-only spill file and its replay), ``ops`` (idempotent Redis ops),
``drain`` (the writer's thread), ``reader``, ``synthetic`` (demo episodes).
"""

from services.common.episode_log.config import WriterConfig, WriterStats, default_spill_dir
from services.common.episode_log.reader import EpisodeMeta, EpisodeReader, EpisodeSummary
from services.common.episode_log.records import Event, Frame, ImageRecord
from services.common.episode_log.schema import EVENT_KINDS, INDEX_KEY, episode_keys
from services.common.episode_log.writer import EpisodeWriter, replay_spill

__all__ = [
    "EVENT_KINDS",
    "INDEX_KEY",
    "EpisodeMeta",
    "EpisodeReader",
    "EpisodeSummary",
    "EpisodeWriter",
    "Event",
    "Frame",
    "ImageRecord",
    "WriterConfig",
    "WriterStats",
    "default_spill_dir",
    "episode_keys",
    "replay_spill",
]

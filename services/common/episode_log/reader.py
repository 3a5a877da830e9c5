"""``EpisodeReader``: list, read, summarize, export-mark and delete logged episodes (DESIGN §5)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from types import MappingProxyType

from services.common import embodiment as emb
from services.common.episode_log import schema
from services.common.episode_log.records import Event, Frame, ImageRecord
from services.common.errors import NotFoundError, ValidationError
from services.common.redis_conn import connect

_KNOWN = frozenset(
    ("episode_id", "task", "instruction", "mode", "seed", "status", "started_at", "ended_at", "n_frames", "exported_at")
)
# Counts a stream's entries by the sequence part of their ids, inside Redis (no payloads on the wire).
_COUNT_BY_SEQ = """
local counts, start = {}, '-'
while true do
  local page = redis.call('XRANGE', KEYS[1], start, '+', 'COUNT', 1000)
  if #page == 0 then break end
  for _, e in ipairs(page) do
    local seq = string.match(e[1], '%-(%d+)$')
    counts[seq] = (counts[seq] or 0) + 1
  end
  start = '(' .. page[#page][1]
end
local out = {}
for seq, n in pairs(counts) do out[#out + 1] = seq; out[#out + 1] = n end
return out
"""


def _float(v: bytes | None) -> float | None:
    return float(v) if v else None


@dataclass(frozen=True)
class EpisodeMeta:
    """The metadata hash of an episode.

    Attributes:
        episode_id, task, instruction, mode, seed, status: as given at start (status updated at close).
        started_at, ended_at, exported_at: unix seconds; None when not (yet) set.
        n_frames: frames the writer reported at close (None while recording); ``frame_count`` is authoritative.
        extra: every other field, as strings.
    """

    episode_id: str
    task: str
    instruction: str
    mode: str
    seed: int
    status: str
    started_at: float | None
    ended_at: float | None
    n_frames: int | None
    exported_at: float | None
    extra: Mapping[str, str]


@dataclass(frozen=True)
class EpisodeSummary:
    """What ``dexmode episodes show`` prints.

    Attributes:
        ticks: frames stored.
        first_step, last_step: step of the first and last frame (None when there are none).
        sim_duration_s, wall_duration_s: time between the first and the last frame.
        events_by_kind: event kind -> count.
        cameras: camera -> images stored.
    """

    episode_id: str
    status: str
    ticks: int
    first_step: int | None
    last_step: int | None
    sim_duration_s: float
    wall_duration_s: float
    events_by_kind: Mapping[str, int]
    cameras: Mapping[str, int]

    @property
    def duration_s(self) -> float:
        """Episode length: the first-to-last span (sim time in sim, else wall time) plus one mean tick.

        Each frame covers one tick, so 500 frames at 50 Hz last 10.0 s, not 9.98 s.
        """
        span = self.sim_duration_s if self.sim_duration_s > 0 else self.wall_duration_s
        return span * self.ticks / (self.ticks - 1) if self.ticks > 1 else 0.0


class EpisodeReader:
    """Reads the episode log. Every method taking an id raises ``NotFoundError`` for an unknown one.

    Args:
        url: Redis URL.
        page_size: entries per ``XRANGE`` round trip when iterating.
    """

    def __init__(self, url: str, page_size: int = 500) -> None:
        self._r = connect(url, socket_timeout=10.0)
        self.page_size = page_size

    def close(self) -> None:
        self._r.close()

    def __enter__(self) -> EpisodeReader:
        return self

    def __exit__(self, *_: object) -> None:
        self.close()

    def list_episodes(self, newest_first: bool = False) -> list[str]:
        """Episode ids in start order (the ``dexmode:episodes`` sorted set)."""
        ids = self._r.zrange(schema.INDEX_KEY, 0, -1, desc=newest_first)
        return [i.decode() for i in ids]

    def exists(self, episode_id: str) -> bool:
        """Whether the episode has metadata or an index entry."""
        p = self._r.pipeline(transaction=False)
        p.exists(schema.meta_key(episode_id))
        p.zscore(schema.INDEX_KEY, episode_id)
        has_meta, score = p.execute()
        return bool(has_meta) or score is not None

    def _require(self, episode_id: str) -> None:
        if not self.exists(episode_id):
            raise NotFoundError(f"episode {episode_id!r} not found in the episode log")

    def metadata(self, episode_id: str) -> EpisodeMeta:
        """The metadata hash, typed."""
        raw = {k.decode(): v for k, v in self._r.hgetall(schema.meta_key(episode_id)).items()}
        if not raw:
            self._require(episode_id)
        s = {k: v.decode() for k, v in raw.items()}
        return EpisodeMeta(
            episode_id=s.get("episode_id", episode_id),
            task=s.get("task", ""),
            instruction=s.get("instruction", ""),
            mode=s.get("mode", ""),
            seed=int(s.get("seed", "0")),
            status=s.get("status", "unknown"),
            started_at=_float(raw.get("started_at")),
            ended_at=_float(raw.get("ended_at")),
            n_frames=int(s["n_frames"]) if "n_frames" in s else None,
            exported_at=_float(raw.get("exported_at")),
            extra=MappingProxyType({k: v for k, v in s.items() if k not in _KNOWN}),
        )

    def frame_count(self, episode_id: str) -> int:
        """Frames stored (``XLEN``)."""
        self._require(episode_id)
        return int(self._r.xlen(schema.frames_key(episode_id)))

    def frames(self, episode_id: str, start_step: int | None = None, end_step: int | None = None) -> Iterator[Frame]:
        """Frames in step order, fetched lazily ``page_size`` at a time; ``end_step`` is inclusive."""
        self._require(episode_id)
        lo = schema.entry_id(start_step) if start_step is not None else "-"
        hi = schema.entry_id(end_step) if end_step is not None else "+"
        return (Frame.from_msgpack(d) for _, d in self._entries(schema.frames_key(episode_id), lo, hi))

    def images(self, episode_id: str, camera: str | None = None) -> Iterator[ImageRecord]:
        """JPEG frames in (step, camera) order, optionally of one camera, fetched lazily."""
        self._require(episode_id)
        want = None
        if camera is not None:
            cam = emb.CAMERA_ALIASES.get(camera, camera)
            if cam not in schema.CAMERA_INDEX:
                raise ValidationError("camera", f"unknown camera {camera!r}; expected one of {list(emb.CAMERAS)}")
            want = schema.CAMERA_INDEX[cam]
        entries = self._entries(schema.images_key(episode_id))
        return (
            ImageRecord.from_msgpack(data)
            for eid, data in entries
            if want is None or schema.parse_entry_id(eid)[1] == want
        )

    def events(self, episode_id: str, kind: str | None = None) -> list[Event]:
        """Events in order, optionally of one kind."""
        self._require(episode_id)
        out = []
        for eid, data in self._entries(schema.events_key(episode_id)):
            ev = Event.from_msgpack(data, seq=schema.parse_entry_id(eid)[1])
            if kind is None or ev.kind == kind:
                out.append(ev)
        return out

    def summary(self, episode_id: str) -> EpisodeSummary:
        """Ticks, duration, events by kind, cameras, first/last step, without fetching every frame."""
        meta = self.metadata(episode_id)
        fk = schema.frames_key(episode_id)
        p = self._r.pipeline(transaction=False)
        p.xlen(fk)
        p.xrange(fk, count=1)
        p.xrevrange(fk, count=1)
        ticks, first, last = p.execute()
        f0 = Frame.from_msgpack(first[0][1][schema.FIELD]) if first else None
        f1 = Frame.from_msgpack(last[0][1][schema.FIELD]) if last else None
        flat = self._r.eval(_COUNT_BY_SEQ, 1, schema.images_key(episode_id))
        cams = {emb.CAMERAS[int(flat[i])]: int(flat[i + 1]) for i in range(0, len(flat), 2)}
        kinds = Counter(ev.kind for ev in self.events(episode_id))
        return EpisodeSummary(
            episode_id=episode_id,
            status=meta.status,
            ticks=int(ticks),
            first_step=f0.step if f0 else None,
            last_step=f1.step if f1 else None,
            sim_duration_s=(f1.sim_time - f0.sim_time) if f0 and f1 else 0.0,
            wall_duration_s=(f1.wall_time - f0.wall_time) if f0 and f1 else 0.0,
            events_by_kind=MappingProxyType(dict(sorted(kinds.items()))),
            cameras=MappingProxyType({c: cams[c] for c in emb.CAMERAS if c in cams}),
        )

    def mark_exported(self, episode_id: str, location: str = "") -> None:
        """Record that the episode was exported (``exported_at``, ``export_location``); data stays."""
        import time

        self._require(episode_id)
        self._r.hset(
            schema.meta_key(episode_id), mapping={"exported_at": repr(time.time()), "export_location": location}
        )

    def delete(self, episode_id: str) -> int:
        """Remove every key of the episode and its index entry, atomically; returns keys removed."""
        self._require(episode_id)
        p = self._r.pipeline(transaction=True)
        p.delete(*schema.episode_keys(episode_id))
        p.zrem(schema.INDEX_KEY, episode_id)
        removed, _ = p.execute()
        return int(removed)

    def _entries(self, key: str, lo: str = "-", hi: str = "+") -> Iterator[tuple[bytes, bytes]]:
        """``(entry_id, payload)`` pages of ``XRANGE``; each page starts just after the last id seen."""
        while True:
            page = self._r.xrange(key, min=lo, max=hi, count=self.page_size)
            for eid, fields in page:
                yield eid, fields[schema.FIELD]
            if len(page) < self.page_size:
                return
            lo = "(" + page[-1][0].decode()

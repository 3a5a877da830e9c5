"""Episode log on a real Redis: lossless round trips, idempotent retries, reader and delete semantics."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from services.common.episode_log import EpisodeReader, EpisodeWriter, Event, ImageRecord, WriterConfig, schema
from services.common.episode_log.ops import apply_ops
from services.common.episode_log.synthetic import random_frame, record_synthetic_episode
from services.common.errors import ConflictError, NotFoundError, ValidationError
from services.common.redis_conn import connect


@pytest.fixture
def cfg(tmp_path: Path) -> WriterConfig:
    return WriterConfig(spill_dir=tmp_path / "spill")


def _jpeg(step: int, camera: str) -> ImageRecord:
    return ImageRecord.from_rgb(camera, step, np.full((16, 16, 3), step % 255, np.uint8))


def test_ten_thousand_frames_read_back_bit_for_bit(redis_url: str, episode_id: str, cfg: WriterConfig) -> None:
    rng = np.random.default_rng(0)
    frames = [random_frame(i, rng, with_chunk=i % 7 != 0) for i in range(10_000)]
    with EpisodeWriter(redis_url, episode_id, task="pick", mode="teleop", seed=3, config=cfg) as w:
        for f in frames:
            w.append_frame(f)
    reader = EpisodeReader(redis_url, page_size=700)
    assert reader.frame_count(episode_id) == 10_000
    back = reader.frames(episode_id)
    assert iter(back) is back  # lazy: a generator over XRANGE pages
    n = 0
    for want, got in zip(frames, back, strict=True):
        assert got.to_msgpack() == want.to_msgpack(), f"frame {want.step} differs"
        n += 1
    assert n == 10_000
    assert [f.step for f in reader.frames(episode_id, start_step=9_990, end_step=9_994)] == list(range(9_990, 9_995))
    assert w.stats().pending == 0 and w.stats().duplicates == 0
    assert not (cfg.resolved_spill_dir() / episode_id).exists()  # nothing left to replay


def test_bad_records_raise_at_once_and_nothing_is_written(redis_url: str, episode_id: str, cfg: WriterConfig) -> None:
    rng = np.random.default_rng(0)
    w = EpisodeWriter(redis_url, episode_id, config=cfg)
    w.append_frame(random_frame(5, rng))
    with pytest.raises(ValidationError, match="expected a Frame"):
        w.append_frame({"step": 6})  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match="strictly increase: 5 after 5"):
        w.append_frame(random_frame(5, rng))
    with pytest.raises(ValidationError, match="strictly increase"):
        w.append_frame(random_frame(4, rng))
    w.append_image(_jpeg(2, "wrist_left"))
    with pytest.raises(ValidationError, match="camera"):
        w.append_image(_jpeg(2, "head_right"))  # camera index 1 after 2 within one step
    w.append_event(Event("start", 3))
    with pytest.raises(ValidationError, match="must not decrease"):
        w.append_event(Event("fault", 2))
    with pytest.raises(ValidationError, match="mode"):
        EpisodeWriter(redis_url, episode_id + "x", mode="dance", config=cfg)
    w.close()
    with pytest.raises(ConflictError, match="closed"):
        w.append_frame(random_frame(9, rng))
    reader = EpisodeReader(redis_url)
    assert [f.step for f in reader.frames(episode_id)] == [5]
    assert [(i.step, i.camera) for i in reader.images(episode_id)] == [(2, "wrist_left")]
    assert [e.kind for e in reader.events(episode_id)] == ["start"]


def test_retried_writes_do_not_duplicate(redis_url: str, episode_id: str, cfg: WriterConfig) -> None:
    rng = np.random.default_rng(0)
    frames = [random_frame(i, rng) for i in range(200)]
    with EpisodeWriter(redis_url, episode_id, config=cfg) as first:
        for f in frames[:120]:
            first.append_frame(f)
    with EpisodeWriter(redis_url, episode_id, config=cfg) as again:  # a restarted writer replays everything
        for f in frames:
            again.append_frame(f)
    assert again.stats().duplicates == 120 and again.stats().rejected == 0
    back = list(EpisodeReader(redis_url).frames(episode_id))
    assert [f.step for f in back] == list(range(200))
    assert all(a.equals(b) for a, b in zip(frames, back, strict=True))
    # The raw op path: the same pipeline sent twice settles twice and stores once.
    client = connect(redis_url)
    ops = [("x", schema.events_key(episode_id), schema.entry_id(7, k), b"\x80") for k in range(3)]
    assert apply_ops(client, ops).duplicates == 0
    res = apply_ops(client, ops)
    assert (res.done, res.duplicates, res.rejected, res.error) == (3, 3, [], None)
    assert client.xlen(schema.events_key(episode_id)) == 3
    # An id below the top that was never written cannot be placed in order: rejected, not silently dropped.
    gap = apply_ops(client, [("x", schema.events_key(episode_id), schema.entry_id(2), b"\x80")])
    assert gap.done == 1 and len(gap.rejected) == 1
    client.close()


def test_queue_overflow_spills_from_the_caller_and_keeps_order(redis_url: str, episode_id: str, tmp_path: Path) -> None:
    cfg = WriterConfig(spill_dir=tmp_path, queue_size=8, batch_size=4)
    rng = np.random.default_rng(0)
    frames = [random_frame(i, rng) for i in range(3_000)]
    with EpisodeWriter(redis_url, episode_id, config=cfg) as w:
        for f in frames:
            w.append_frame(f)
            if f.step % 500 == 0:
                w.append_event(Event("chunk_received", f.step))
    back = list(EpisodeReader(redis_url).frames(episode_id))
    assert [f.step for f in back] == list(range(3_000))
    assert [e.step for e in EpisodeReader(redis_url).events(episode_id)] == list(range(0, 3_000, 500))


def test_reader_metadata_summary_events_images(redis_url: str, episode_id: str, cfg: WriterConfig) -> None:
    out = record_synthetic_episode(redis_url, episode_id, ticks=500, config=cfg)
    assert (out.frames, out.events, out.images) == (500, 14, 15)
    r = EpisodeReader(redis_url)
    assert episode_id in r.list_episodes() and r.list_episodes(newest_first=True)[0] == episode_id
    meta = r.metadata(episode_id)
    assert (meta.task, meta.mode, meta.status, meta.n_frames) == ("synthetic_pick", "autonomous", "complete", 500)
    assert meta.started_at is not None and meta.ended_at is not None and meta.ended_at >= meta.started_at
    s = r.summary(episode_id)
    assert (s.ticks, s.first_step, s.last_step) == (500, 0, 499)
    assert s.duration_s == pytest.approx(10.0)
    assert dict(s.cameras) == {"head_left": 5, "wrist_left": 5, "wrist_right": 5}
    assert dict(s.events_by_kind) == {
        "chunk_received": 10,
        "copilot_engage": 1,
        "copilot_release": 1,
        "start": 1,
        "stop": 1,
    }
    ev = r.events(episode_id, kind="chunk_received")
    assert [e.step for e in ev] == list(range(5, 500, 50)) and ev[0].payload["horizon"] == 50
    imgs = list(r.images(episode_id, camera="wrist_right"))
    assert [i.step for i in imgs] == [0, 100, 200, 300, 400] and imgs[0].rgb().shape == (224, 224, 3)
    frames = list(r.frames(episode_id))
    assert np.isnan(frames[0].vla_action).all() and frames[0].hand_source == ("hold", "hold")
    assert frames[220].hand_source == ("vla", "copilot") and frames[220].trigger == 1.0
    r.mark_exported(episode_id, "/data/export/ep")
    assert r.metadata(episode_id).exported_at is not None
    assert r.metadata(episode_id).extra["export_location"] == "/data/export/ep"


def test_unknown_episode_is_not_found_and_delete_removes_everything(
    redis_url: str, episode_id: str, cfg: WriterConfig
) -> None:
    r = EpisodeReader(redis_url)
    calls = [r.metadata, r.frame_count, r.frames, r.images, r.events, r.summary, r.mark_exported, r.delete]
    for call in calls:
        with pytest.raises(NotFoundError, match="not found"):
            call("no-such-episode")
    record_synthetic_episode(redis_url, episode_id, ticks=50, image_every=10, config=cfg)
    client = connect(redis_url)
    assert all(client.exists(k) for k in schema.episode_keys(episode_id))
    assert r.delete(episode_id) == 4
    assert not any(client.exists(k) for k in schema.episode_keys(episode_id))
    assert episode_id not in r.list_episodes()
    with pytest.raises(NotFoundError):
        r.delete(episode_id)
    client.close()


def test_update_metadata_and_abort_status(redis_url: str, episode_id: str, cfg: WriterConfig) -> None:
    with pytest.raises(RuntimeError), EpisodeWriter(redis_url, episode_id, config=cfg) as w:
        w.update_metadata(success=1, score=0.25, note="ok")
        with pytest.raises(ValidationError):
            w.update_metadata(bad=[1, 2])  # type: ignore[arg-type]
        raise RuntimeError("episode crashed")
    meta = EpisodeReader(redis_url).metadata(episode_id)
    assert meta.status == "aborted" and meta.extra["success"] == "1" and float(meta.extra["score"]) == 0.25


def test_hand_packed_xadd_is_exactly_what_redis_py_would_send(redis_url: str) -> None:
    from services.common.episode_log.ops import _args, _resp

    client = connect(redis_url)
    conn = client.connection_pool.get_connection()
    try:
        for op in [("x", "dexmode:episode:e:frames", "12-0", b"\x00\r\n\xff" * 100), ("x", "k", "1-3", b"")]:
            assert _resp(conn, op) == b"".join(conn.pack_command(*_args(op)))
    finally:
        client.connection_pool.release(conn)
        client.close()

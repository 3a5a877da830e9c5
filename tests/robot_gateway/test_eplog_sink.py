"""The production sink against real Redis: the loop only queues, the sink's thread encodes, nothing is lost."""

from __future__ import annotations

import numpy as np

from services.common import embodiment as emb
from services.common.episode_log.reader import EpisodeReader
from services.robot_gateway.config import EpisodeSpec
from services.robot_gateway.eplog import RedisSink
from services.robot_gateway.sinks import TickRecord


def _tick(step: int, state: np.ndarray | None = None) -> TickRecord:
    q = np.full(emb.STATE_DIM, 0.01 * step, np.float32) if state is None else state
    command = np.zeros(emb.ACTION_DIM, np.float32)
    command[: emb.STATE_DIM] = q
    z63 = np.zeros(emb.STATE_DIM, np.float32)
    return TickRecord(
        step, 0.02 * step, 1e9 + step, q, z63, np.zeros(emb.FORCE_DIM, np.float32),
        np.zeros(emb.TACTILE_DIM, np.float32), command, np.full(emb.ACTION_DIM, np.nan, np.float32),
        ("vla", "copilot"), "vla", 1.0, "ok",
    )  # fmt: skip


def test_back_pressure_keeps_every_record_in_order_and_a_bad_one_is_counted(redis_url: str, episode_id: str) -> None:
    sink = RedisSink(redis_url, episode_id, EpisodeSpec("idle", "x"), max_pending=4)
    sink.event("start", 0, {"spec": {}})
    bad = np.full(emb.STATE_DIM, np.nan, np.float32)
    for step in range(300):
        sink.frame(_tick(step, bad if step == 150 else None))
        if step % 50 == 0:
            sink.image(step, "head_left", np.full((32, 32, 3), step % 255, np.uint8), 0.02 * step)
    sink.event("stop", 300, {"status": "completed", "success": True})
    sink.close()
    assert sink.errors == 1  # the NaN frame, refused by name on the sink's thread; the robot never saw it
    with EpisodeReader(redis_url) as reader:
        steps = [f.step for f in reader.frames(episode_id)]
        assert steps == [s for s in range(300) if s != 150]
        assert [i.step for i in reader.images(episode_id)] == list(range(0, 300, 50))
        assert [e.kind for e in reader.events(episode_id)] == ["start", "stop"]
        assert reader.metadata(episode_id).extra["success"] == "1"

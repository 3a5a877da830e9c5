"""Real-time chunking: the new chunk starts on the previous chunk's tail (engine, model and gRPC, tiny preset)."""

from __future__ import annotations

import asyncio

import grpc
import numpy as np
import pytest

from services.common import embodiment as emb
from services.common.clients.vla import VlaClient
from services.common.errors import ValidationError
from services.common.vla_values import synthetic_observation
from services.vla_server.engine import VlaEngine
from services.vla_server.rtc import ChunkPrefix, parse_prefix
from services.vla_server.server import ServerThread
from tests.vla_server.conftest import make_engine

H = emb.ACTION_HORIZON


def _tail(k: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-0.5, 0.5, (k, emb.ACTION_DIM)).astype(np.float32)


def test_weights_are_one_over_the_delay_then_ramp_to_zero_over_the_tail() -> None:
    w = ChunkPrefix(_tail(6), delay=2).weights(10)
    np.testing.assert_allclose(w, [1, 1, 4 / 5, 3 / 5, 2 / 5, 1 / 5, 0, 0, 0, 0])
    assert ChunkPrefix(_tail(3), delay=3).weights(5).tolist() == [1, 1, 1, 0, 0]


@pytest.mark.parametrize(
    ("tail", "delay", "field"),
    [
        (None, 3, "expected_delay_steps"),
        (np.zeros((4, 63), np.float32), 0, "previous_tail"),
        (np.zeros((H + 1, emb.ACTION_DIM), np.float32), 0, "previous_tail"),
        (np.full((4, emb.ACTION_DIM), np.nan, np.float32), 0, "previous_tail"),
        (np.zeros((4, emb.ACTION_DIM), np.float32), 5, "expected_delay_steps"),
        (np.zeros((4, emb.ACTION_DIM), np.float32), -1, "expected_delay_steps"),
    ],
)
def test_bad_prefixes_name_the_field(tail: np.ndarray | None, delay: int, field: str) -> None:
    with pytest.raises(ValidationError, match=field):
        parse_prefix(tail, delay, H)


def test_the_chunk_equals_the_tail_over_the_delay_and_others_in_its_batch_are_untouched() -> None:
    engine = make_engine(max_batch=8, max_queue_delay_ms=50.0)
    obs = [synthetic_observation(i) for i in range(3)]
    alone = [engine.infer_blocking(o, seed=40 + i).actions for i, o in enumerate(obs)]
    tail, delay = _tail(20, seed=1), 6
    prefix = ChunkPrefix(tail, delay)

    async def burst():  # type: ignore[no-untyped-def]
        async with engine:
            return await asyncio.gather(
                engine.submit(obs[0], seed=40, prefix=prefix),
                engine.submit(obs[1], seed=41),
                engine.submit(obs[2], seed=42),
            )

    results = asyncio.run(burst())
    assert max(r.timing.batch_size for r in results) > 1
    rtc = results[0].chunk.actions
    np.testing.assert_allclose(rtc[:delay], tail[:delay], rtol=0, atol=1e-5)
    # past the delay the chunk is pulled toward the tail, then free: closer to it than the unconstrained chunk
    free = alone[0]
    err_rtc = np.abs(rtc[delay:20] - tail[delay:20]).mean()
    assert err_rtc < np.abs(free[delay:20] - tail[delay:20]).mean()
    assert not np.allclose(rtc[20:], tail[-1])
    for r, ref in zip(results[1:], alone[1:], strict=True):  # weight 0: the same answer as without RTC
        np.testing.assert_allclose(r.chunk.actions, ref, rtol=0, atol=1e-5)


def test_rtc_over_grpc_and_bad_tails_are_invalid_argument(engine: VlaEngine, server: ServerThread) -> None:
    tail = _tail(12, seed=2)
    with VlaClient(f"127.0.0.1:{server.port}", timeout=10.0, token="") as client:
        chunk = client.infer(synthetic_observation(5), seed=3, previous_tail=tail, expected_delay_steps=4)
        np.testing.assert_allclose(chunk.actions[:4], tail[:4], rtol=0, atol=1e-5)
        for bad_tail, delay, field in ((tail[:, :10], 0, "previous_tail"), (tail, 13, "expected_delay_steps")):
            with pytest.raises(grpc.RpcError) as info:
                client.infer(synthetic_observation(5), seed=3, previous_tail=bad_tail, expected_delay_steps=delay)
            assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert field in info.value.details()

"""VlaEngine in-process: shapes, seeds, batching equals alone, deadlines, validation, backpressure."""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest

from services.common import embodiment as emb
from services.common.errors import UnavailableError, ValidationError
from services.common.types import Observation
from services.common.vla_values import synthetic_observation
from services.vla_server.engine import EngineConfig, VlaEngine
from tests.vla_server.conftest import make_engine


def _run(engine: VlaEngine, coro_fn):  # type: ignore[no-untyped-def]
    async def main():  # type: ignore[no-untyped-def]
        async with engine:
            return await coro_fn()

    return asyncio.run(main())


def test_infer_returns_float32_chunk_of_horizon(engine: VlaEngine) -> None:
    chunk = engine.infer_blocking(synthetic_observation(1), seed=3)
    assert chunk.actions.shape == (emb.ACTION_HORIZON, emb.ACTION_DIM)
    assert chunk.actions.dtype == np.float32
    assert np.isfinite(chunk.actions).all()
    assert chunk.checkpoint_id == "tiny-init-seed0"
    assert chunk.expert_counts.shape == (engine.model.config.mode.num_experts,)


def test_same_seed_same_chunk_other_seed_differs(engine: VlaEngine) -> None:
    obs = synthetic_observation(2)
    a = engine.infer_blocking(obs, seed=11).actions
    b = engine.infer_blocking(obs, seed=11).actions
    c = engine.infer_blocking(obs, seed=12).actions
    assert np.array_equal(a, b)
    assert not np.allclose(a, c)


def test_concurrent_requests_batch_and_equal_alone() -> None:
    engine = make_engine(max_batch=8, max_queue_delay_ms=50.0)
    obs = [synthetic_observation(i, prompt=f"task {i}") for i in range(6)]
    alone = [engine.infer_blocking(o, seed=100 + i).actions for i, o in enumerate(obs)]
    calls_before = engine.model_calls

    async def burst():  # type: ignore[no-untyped-def]
        return await asyncio.gather(*[engine.submit(o, seed=100 + i) for i, o in enumerate(obs)])

    results = _run(engine, burst)
    assert engine.model_calls - calls_before < len(obs)
    assert max(r.timing.batch_size for r in results) > 1
    for r, ref in zip(results, alone, strict=True):
        # Same noise and inputs: equal up to float32 round-off of batched vs single matmuls.
        np.testing.assert_allclose(r.chunk.actions, ref, rtol=0, atol=1e-5)


def test_max_batch_caps_a_batch() -> None:
    engine = make_engine(max_batch=2, max_queue_delay_ms=50.0)

    async def burst():  # type: ignore[no-untyped-def]
        return await asyncio.gather(*[engine.submit(synthetic_observation(i), seed=i) for i in range(5)])

    results = _run(engine, burst)
    assert max(r.timing.batch_size for r in results) == 2
    assert engine.model_calls == 3


def test_different_num_steps_are_separate_model_calls() -> None:
    engine = make_engine(max_batch=8, max_queue_delay_ms=50.0)

    async def burst():  # type: ignore[no-untyped-def]
        return await asyncio.gather(
            *[engine.submit(synthetic_observation(i), seed=i, num_steps=5 if i % 2 else 10) for i in range(4)]
        )

    results = _run(engine, burst)
    assert engine.model_calls == 2
    assert [r.timing.batch_size for r in results] == [2, 2, 2, 2]


def test_expired_deadline_is_dropped_before_compute() -> None:
    engine = make_engine(max_batch=8, max_queue_delay_ms=200.0)

    async def late():  # type: ignore[no-untyped-def]
        with pytest.raises(TimeoutError, match="deadline"):
            await engine.submit(synthetic_observation(0), seed=0, deadline=time.monotonic() + 0.05)
        with pytest.raises(TimeoutError, match="already passed"):
            await engine.submit(synthetic_observation(0), seed=0, deadline=time.monotonic() - 1)

    _run(engine, late)
    assert engine.model_calls == 0


def test_validation_errors_name_the_field(engine: VlaEngine) -> None:
    obs = synthetic_observation(0)
    no_wrist = {k: v for k, v in obs.images.items() if k != "wrist_left"}
    small = dict(obs.images, head_left=np.zeros((100, 120, 3), np.uint8))
    cases = {
        "images[wrist_left]": Observation(no_wrist, obs.prompt, obs.state, obs.force, obs.tactile),
        "images[head_left]": Observation(small, obs.prompt, obs.state, obs.force, obs.tactile),
        "observation.prompt": Observation(obs.images, "   ", obs.state, obs.force, obs.tactile),
    }
    for field, bad in cases.items():
        with pytest.raises(ValidationError, match=field.replace("[", r"\[").replace("]", r"\]")):
            engine.infer_blocking(bad, seed=0)
    with pytest.raises(ValidationError, match="characters exceeds"):
        engine.infer_blocking(Observation(obs.images, "x" * 513, obs.state, obs.force, obs.tactile))
    with pytest.raises(ValidationError, match="num_steps"):
        engine.infer_blocking(obs, num_steps=-1)


def test_resize_policy_pad_accepts_other_sizes() -> None:
    engine = VlaEngine.load("tiny", config=EngineConfig(resize="pad", warmup=False))
    obs = synthetic_observation(0, image_size=96)
    assert engine.infer_blocking(obs, seed=1).actions.shape == (emb.ACTION_HORIZON, emb.ACTION_DIM)


def test_not_started_and_full_queue_are_unavailable() -> None:
    engine = make_engine(max_batch=1, max_queue_delay_ms=0.0, max_queue=1)

    async def not_started():  # type: ignore[no-untyped-def]
        with pytest.raises(UnavailableError):
            await engine.submit(synthetic_observation(0))

    asyncio.run(not_started())

    async def flood():  # type: ignore[no-untyped-def]
        tasks = [asyncio.ensure_future(engine.submit(synthetic_observation(i), seed=i)) for i in range(6)]
        return await asyncio.gather(*tasks, return_exceptions=True)

    results = _run(engine, flood)
    assert any(isinstance(r, UnavailableError) for r in results)
    assert any(not isinstance(r, BaseException) for r in results)


def test_stop_finishes_queued_requests() -> None:
    engine = make_engine(max_batch=8, max_queue_delay_ms=100.0)

    async def main():  # type: ignore[no-untyped-def]
        await engine.start()
        pending = [asyncio.ensure_future(engine.submit(synthetic_observation(i), seed=i)) for i in range(3)]
        await asyncio.sleep(0.01)
        await engine.stop()
        return [p.result() for p in pending]

    assert len(asyncio.run(main())) == 3
    assert engine.model_calls == 1


def test_metadata_describes_the_embodiment(engine: VlaEngine) -> None:
    md = engine.metadata()
    assert md.action_names == emb.ACTION_NAMES and md.horizon == emb.ACTION_HORIZON
    assert md.cameras == emb.VLA_CAMERAS and (md.image_height, md.image_width) == (224, 224)
    assert set(md.ablations) == {"no_force", "no_tactile", "no_copilot"}


def test_checkpoint_norm_stats_wrap_the_model(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from services.vla_server.model import save_checkpoint
    from services.vla_server.normalize import NormStats

    base = make_engine(warmup=False)
    rng = np.random.default_rng(0)
    data = {
        "state": rng.normal(0.3, 0.2, (64, emb.STATE_DIM)),
        "force": rng.normal(2.0, 3.0, (64, emb.FORCE_DIM)),
        "tactile": rng.normal(-1.0, 0.5, (64, emb.TACTILE_DIM)),
        "actions": rng.normal(0.1, 0.4, (64, emb.ACTION_DIM)),
    }
    stats = NormStats.fit(data)
    ckpt = save_checkpoint(base.model, tmp_path / "demo-ckpt", extra={"norm_stats": stats.to_json()})
    served = VlaEngine.load(checkpoint=str(ckpt), config=EngineConfig(warmup=False))
    from services.vla_server.model.checkpoint import checkpoint_id

    assert served.checkpoint_id == f"demo-ckpt-{checkpoint_id(ckpt)}"
    assert served.norm is not None and base.norm is None

    obs = synthetic_observation(4)
    pre = Observation(
        obs.images,
        obs.prompt,
        stats.normalize("state", obs.state),
        stats.normalize("force", obs.force),
        stats.normalize("tactile", obs.tactile),
    )
    expected = stats.unnormalize("actions", base.infer_blocking(pre, seed=9).actions)
    np.testing.assert_allclose(served.infer_blocking(obs, seed=9).actions, expected, rtol=0, atol=1e-5)


def test_a_diverging_request_fails_alone_and_its_batch_mates_are_served() -> None:
    engine = make_engine(max_batch=4, max_queue_delay_ms=50.0)
    good = synthetic_observation(0)
    # Finite but absurd joint values make the untrained model's output overflow to Inf/NaN.
    bad = Observation(good.images, good.prompt, np.full(emb.STATE_DIM, 3e38, np.float32), good.force, good.tactile)

    async def burst():  # type: ignore[no-untyped-def]
        reqs = [engine.submit(good, seed=1), engine.submit(bad, seed=2), engine.submit(good, seed=3)]
        return await asyncio.gather(*reqs, return_exceptions=True)

    ok1, failed, ok3 = _run(engine, burst)
    assert isinstance(failed, ValidationError) and "non-finite" in str(failed)
    assert ok1.chunk.actions.shape == ok3.chunk.actions.shape == (50, 64)
    assert ok1.timing.batch_size == 3 and engine.model_calls == 1


def test_cuda_graphs_asked_for_on_cpu_serve_the_eager_chunks(monkeypatch) -> None:
    """``DEXMODE_VLA_ENGINE__CUDA_GRAPHS=1`` on a CPU server: the eager loop runs, answers unchanged."""
    from services.vla_server.server import VlaServerConfig

    monkeypatch.setenv("DEXMODE_VLA_ENGINE__CUDA_GRAPHS", "1")
    config = VlaServerConfig.load(engine={"warmup": False}).engine
    assert config.cuda_graphs and not config.compile
    graphs = VlaEngine.load("tiny", config=config)
    plain = VlaEngine.load("tiny", config=EngineConfig(warmup=False))
    assert graphs.sampler.mode == "eager"
    obs = synthetic_observation(3)
    np.testing.assert_array_equal(graphs.infer_blocking(obs, seed=5).actions, plain.infer_blocking(obs, seed=5).actions)

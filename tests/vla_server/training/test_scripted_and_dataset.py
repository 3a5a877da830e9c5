"""Scripted tabletop demos (real MuJoCo) and the demo-checkpoint dataset built from them.

The pick itself (IK, keyframes, pedal) is tested in ``tests/sim/test_tasks.py``.
"""

import numpy as np
import pytest
import torch

from services.common import embodiment as emb
from services.vla_server.normalize import NormStats, load_norm_stats
from services.vla_server.training import scripted


@pytest.fixture(scope="module")
def sim():
    from sim.simulator import Simulator

    s = Simulator("tabletop")
    yield s
    s.close()


def test_scripted_pick_lifts_the_object_and_raises_the_trigger_after_closing(sim):
    demo = scripted.record_demo(seed=1000, seconds=6.0, image_every=100, image_size=64, sim=sim)
    assert demo.success, f"lifted only {demo.lifted_m:.3f} m"
    trig = demo.action[:, emb.TRIGGER]
    first_up = int(np.argmax(trig > 0.5))
    assert first_up > 0 and np.all(trig[first_up:] == 1.0) and np.all(trig[:first_up] < 0.5)
    # the hand is closing while the trigger is still down, so c rises only once the grasp is made
    right = demo.action[:, emb.RIGHT_HAND]
    assert np.abs(right[first_up] - right[-1]).max() < 0.2
    assert sorted(demo.images) == [0, 100, 200] and demo.images[0]["head_left"].shape == (64, 64, 3)
    assert demo.instruction.startswith("pick up the ")


def test_dataset_masks_the_copilot_hand_and_normalises(sim):
    from services.vla_server.model import get_preset
    from services.vla_server.training.demo_checkpoint import build_dataset

    demo = scripted.record_demo(seed=1001, seconds=5.0, image_every=50, image_size=64, sim=sim)
    stats = NormStats.fit({"state": demo.state, "force": demo.force, "tactile": demo.tactile, "actions": demo.action})
    cfg = get_preset("tiny")
    ds = build_dataset([demo], cfg, stats)
    n = len(demo.images)
    assert ds.actions.shape == (n, cfg.action_horizon, emb.ACTION_DIM)
    assert ds.images.shape[:2] == (n, len(emb.VLA_CAMERAS))
    raw_trigger = ds.actions[..., emb.TRIGGER] * 0.5 + 0.5
    copilot = raw_trigger > 0.5
    assert copilot.any()
    assert torch.all(ds.hand_mask[..., emb.RIGHT_HAND][copilot] == 0)
    assert torch.all(ds.hand_mask[..., emb.LEFT_HAND] == 1) and torch.all(ds.hand_mask[..., emb.ARM] == 1)
    back = stats.unnormalize("actions", ds.actions[0].numpy())
    assert np.allclose(back, demo.action[np.minimum(np.arange(cfg.action_horizon), len(demo.action) - 1)], atol=1e-5)


def test_norm_stats_round_trip_and_validation(tmp_path):
    rng = np.random.default_rng(0)
    data = {k: rng.normal(size=(100, d)) for k, d in (("state", 63), ("force", 14), ("tactile", 60), ("actions", 64))}
    stats = NormStats.fit(data)
    assert stats.mean["actions"][emb.TRIGGER] == 0.5 and stats.std["actions"][emb.TRIGGER] == 0.5
    x = data["state"][0].astype(np.float32)
    assert np.allclose(stats.unnormalize("state", stats.normalize("state", x)), x, atol=1e-5)
    back = NormStats.from_json(stats.to_json())
    assert all(np.array_equal(back.std[k], stats.std[k]) for k in stats.std)
    bad = stats.to_json()
    bad["std"]["force"] = [0.0] * 14
    with pytest.raises(ValueError, match="norm_stats.force"):
        NormStats.from_json(bad)
    assert np.array_equal(load_norm_stats(None).std["state"], np.ones(63, np.float32))
    assert np.array_equal(load_norm_stats(str(tmp_path)).mean["actions"], np.zeros(64, np.float32))

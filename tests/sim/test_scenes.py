"""Smoke test over every registered scene and camera."""

from __future__ import annotations

import numpy as np
import pytest

from sim.scenes import SCENES, get_scene
from sim.simulator import Simulator


@pytest.mark.parametrize("name", sorted(SCENES))
def test_every_scene_resets_steps_and_renders_every_camera(name: str) -> None:
    sim = Simulator(name)
    s0 = sim.reset(1)
    sim.step(s0.qpos, 20)
    assert np.isfinite(sim.data.qpos).all()
    assert sim.time == pytest.approx(20 * sim.timestep)
    frames = sim.render(sim.cameras, 48, 64)
    assert set(frames) == set(sim.cameras) and sim.cameras
    for img in frames.values():
        assert img.shape == (48, 64, 3) and img.dtype == np.uint8 and img.std() > 3
    if SCENES[name].obj is not None:
        assert not sim.dropped()
        assert abs(sim.rotation("z+")) < 0.5
    sim.close()


def test_unknown_scene_suggests() -> None:
    with pytest.raises(KeyError, match="inhand/apple"):
        get_scene("inhand/aple")

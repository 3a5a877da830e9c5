"""The numpy fast path serves the same deltas as the torch policies it is copied from."""

from __future__ import annotations

import numpy as np
import pytest
from torch import nn

from services.common.types import HandObservation
from services.copilot_server.engine import CopilotEngine, Skill
from services.copilot_server.fastpath import NumpyMLP


@pytest.mark.parametrize("skill", ["rotate", "hold"])
def test_fast_path_equals_torch_on_the_shipped_skills(skill):
    fast = CopilotEngine.from_checkpoints(names=[skill])
    assert fast.skills[skill].fast is not None
    torch_only = CopilotEngine({skill: Skill(fast.skills[skill].config, fast.skills[skill].policy, fast_path=False)})
    rng = np.random.default_rng(0)
    streams = fast.open_stream(), torch_only.open_stream()
    for k in range(60):
        obs = HandObservation("right", rng.uniform(0, 1, 22), rng.uniform(0, 1, 22), rng.normal(0, 2, 30),
                              skill, "z+", k)  # fmt: skip
        a, b = fast.step(streams[0], obs), torch_only.step(streams[1], obs)
        np.testing.assert_allclose(a.delta, b.delta, atol=1e-5)
        np.testing.assert_allclose(fast.act(obs).delta, torch_only.act(obs).delta, atol=1e-5)


def test_an_unknown_layer_is_refused():
    with pytest.raises(TypeError, match="unsupported layer Softplus"):
        NumpyMLP(nn.Sequential(nn.Linear(3, 3), nn.Softplus()))

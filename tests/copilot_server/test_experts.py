"""Per-object experts behind a router: the mixture's routing semantics (composed skills: ``training/``)."""

from __future__ import annotations

import pytest
import torch

from services.copilot_server.experts import ExpertMixture
from services.copilot_server.policy import StudentPolicy


def _students(k: int, obs_dim: int = 20) -> list[StudentPolicy]:
    torch.manual_seed(0)
    return [StudentPolicy(obs_dim, 4, 3, (8,), (8,)).eval() for _ in range(k)]


def test_each_row_gets_the_action_of_the_expert_its_route_names() -> None:
    experts = _students(3)
    mix = ExpertMixture(experts, ["a", "b", "c"], (16,)).eval()
    obs = torch.randn(64, 20) * 3
    with torch.no_grad():
        route = mix.route(obs)
        out = mix(obs)
        by_hand = torch.stack([experts[int(k)](o[None])[0] for k, o in zip(route, obs, strict=True)])
        single = torch.cat([mix(o[None]) for o in obs])  # the serving path (one row, one expert)
    assert len(set(route.tolist())) > 1, "the random router should spread these inputs over experts"
    torch.testing.assert_close(out, by_hand)
    torch.testing.assert_close(single, out)


def test_a_mixture_needs_matching_experts() -> None:
    with pytest.raises(ValueError, match="≥ 2 experts"):
        ExpertMixture(_students(1), ["a"])
    with pytest.raises(ValueError, match="obs_dim"):
        ExpertMixture([*_students(1, 20), *_students(1, 21)], ["a", "b"])

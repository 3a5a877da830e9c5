"""Preset registry, did-you-mean, overrides, paper parameter counts vs published pi0, the CLI."""

from __future__ import annotations

import json

import pytest
import torch
from typer.testing import CliRunner

from services.common.names import UnknownNameError
from services.vla_server.model import ModelConfig, build_model, get_preset
from services.vla_server.model.cli import app, param_counts
from services.vla_server.model.config import preset_names


@pytest.mark.parametrize("name", preset_names())
def test_every_preset_builds_on_meta(name):
    cfg = get_preset(name)
    assert cfg.name == name and cfg.action_dim == 64 and cfg.state_dim == 63
    with torch.device("meta"):
        model = build_model(cfg)
    assert model.config is cfg


def test_unknown_preset_suggests_closest():
    with pytest.raises(UnknownNameError, match="did you mean 'paper'"):
        get_preset("papr")


def test_overrides_and_roundtrip_dict():
    cfg = get_preset("tiny", no_force=True)
    assert cfg.no_force and not get_preset("tiny").no_force  # fresh config per call
    assert ModelConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


def test_shared_attention_requires_matching_heads():
    cfg = get_preset("tiny")
    import dataclasses

    with pytest.raises(ValueError, match="share one attention"):
        dataclasses.replace(cfg, expert=dataclasses.replace(cfg.expert, head_dim=8))


def test_paper_counts_match_published_pi0():
    c = param_counts("paper")["components"]
    backbone = c["vision"] + c["vlm"] + c["expert"] + c["projections"]
    assert abs(backbone - 3.3e9) / 3.3e9 < 0.02  # pi0: ~3.3B
    w, mlp, hd, depth = 1024, 4096, 256, 18  # Gemma-300M (openpi gemma_300m), by hand
    per_layer = w * 8 * hd + 2 * w * hd + 8 * hd * w + 3 * w * mlp + 2 * w
    assert c["expert"] == depth * per_layer + w
    so400m = 27 * (4 * (1152 * 1152 + 1152) + 2 * 1152 * 4304 + 4304 + 1152 + 4 * 1152)
    assert c["vision"] == so400m + 14 * 14 * 3 * 1152 + 1152 + 256 * 1152 + 2 * 1152 + 1152 * 2048 + 2048


def test_cli_info_json():
    result = CliRunner().invoke(app, ["info", "--preset", "tiny", "--json"])
    assert result.exit_code == 0, result.output
    doc = json.loads(result.output)
    assert set(doc["components"]) == {"vision", "vlm", "expert", "mode", "projections"}
    assert doc["total"] == sum(doc["components"].values())
    assert doc["total"] == sum(p.numel() for p in build_model("tiny").parameters())


def test_cli_unknown_preset_exits_2():
    result = CliRunner().invoke(app, ["info", "--preset", "tinny"])
    assert result.exit_code == 2


def _velocity_rank(name: str, n: int = 160) -> int:
    """Rank of the first action token's velocity over ``n`` noisy chunks at one observation and time."""
    from services.vla_server.model.observation import ModelInputs

    torch.manual_seed(0)
    cfg = get_preset(name)
    model = build_model(cfg).eval()
    s, k = cfg.vision.image_size, cfg.max_token_len
    one = {"images": torch.randn(1, 3, 3, s, s), "image_masks": torch.ones(1, 3, dtype=torch.bool),
           "tokens": torch.randint(0, 200, (1, k)), "token_mask": torch.ones(1, k, dtype=torch.bool),
           "state": torch.randn(1, 63), "force": torch.randn(1, 14), "tactile": torch.randn(1, 60)}  # fmt: skip
    inputs = ModelInputs(**{key: x.expand(n, *x.shape[1:]) for key, x in one.items()})
    with torch.no_grad():
        v, _ = model.forward_velocity(inputs, torch.randn(n, cfg.action_horizon, cfg.action_dim), torch.full((n,), 0.5))
    first = v[:, 0] - v[:, 0].mean(dim=0)
    return int(torch.linalg.matrix_rank(first, rtol=1e-4))


def test_a_narrow_action_expert_cannot_fit_the_flow_target_and_training_says_so():
    """tiny's 32-wide expert gives a rank-32 velocity for a 64-dim target (why its demo never fit); mini is full."""
    from services.vla_server.model.config import check_capacity

    assert _velocity_rank("tiny") == get_preset("tiny").expert.width == 32
    assert _velocity_rank("mini") == 64
    assert "width 32 is below the action's 64 dims" in check_capacity(get_preset("tiny"))
    assert all(check_capacity(get_preset(n)) is None for n in ("mini", "small", "paper"))

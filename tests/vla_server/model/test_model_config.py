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

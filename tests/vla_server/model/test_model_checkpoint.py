"""safetensors + JSON checkpoints: bit-exact round trip."""

from __future__ import annotations

import torch

from services.vla_server.model import build_model, load_checkpoint, save_checkpoint
from services.vla_server.model.checkpoint import checkpoint_id, read_config


def test_round_trip_is_bit_exact(tmp_path, tiny_model, make_inputs, make_noise):
    save_checkpoint(tiny_model, tmp_path / "ckpt")
    loaded = load_checkpoint(tmp_path / "ckpt")
    assert loaded.config == tiny_model.config and not loaded.training
    a, b = tiny_model.state_dict(), loaded.state_dict()
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and torch.equal(a[k], b[k]), k
    inputs, noise = make_inputs(tiny_model.config), make_noise(tiny_model.config)
    assert torch.equal(tiny_model.sample_actions(inputs, noise=noise), loaded.sample_actions(inputs, noise=noise))
    assert len(checkpoint_id(tmp_path / "ckpt")) == 12


def test_ablation_and_dtype_survive(tmp_path):
    model = build_model("tiny", no_tactile=True, dtype=torch.bfloat16)
    save_checkpoint(model, tmp_path)
    assert read_config(tmp_path).no_tactile
    loaded = load_checkpoint(tmp_path)
    assert loaded.dtype == torch.bfloat16
    assert all(torch.equal(v, loaded.state_dict()[k]) for k, v in model.state_dict().items())

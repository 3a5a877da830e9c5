"""Importer for LeRobot's PI0 state-dict layout: explicit key map, padded projections, one clear error."""

from __future__ import annotations

import pytest
import torch

from services.common.errors import NotFoundError
from services.vla_server.model import ModelInputs, get_preset
from services.vla_server.model.lerobot_import import (
    WeightImportError,
    import_lerobot_pi0,
    lerobot_key_map,
)
from services.vla_server.model.pi0 import ModeVLA

P = "model.paligemma_with_expert."
V = P + "paligemma.model.vision_tower.vision_model."
L = P + "paligemma.model.language_model."
X = P + "gemma_expert.model."


GEMMA_PARTS = (
    "input_layernorm",
    "post_attention_layernorm",
    "self_attn.q_proj",
    "self_attn.k_proj",
    "self_attn.v_proj",
    "self_attn.o_proj",
    "mlp.gate_proj",
    "mlp.up_proj",
    "mlp.down_proj",
)


def published_keys(cfg) -> set[str]:
    """LeRobot's key names, spelled out by hand (independent of the importer's map)."""
    keys = {V + "embeddings.patch_embedding.weight", V + "embeddings.patch_embedding.bias"}
    keys |= {V + "embeddings.position_embedding.weight", V + "post_layernorm.weight", V + "post_layernorm.bias"}
    for i in range(cfg.vision.depth):
        for n in ("layer_norm1", "layer_norm2", "self_attn.q_proj", "self_attn.k_proj", "self_attn.v_proj",
                  "self_attn.out_proj", "mlp.fc1", "mlp.fc2"):  # fmt: skip
            keys |= {f"{V}encoder.layers.{i}.{n}.weight", f"{V}encoder.layers.{i}.{n}.bias"}
    keys |= {
        P + "paligemma.model.multi_modal_projector.linear.weight",
        P + "paligemma.model.multi_modal_projector.linear.bias",
    }
    keys |= {L + "embed_tokens.weight", L + "norm.weight", X + "norm.weight"}
    for base, depth in ((L, cfg.vlm.depth), (X, cfg.expert.depth)):
        for i in range(depth):
            for n in GEMMA_PARTS:
                keys.add(f"{base}layers.{i}.{n}.weight")
    for n in ("state_proj", "action_in_proj", "action_out_proj", "action_time_mlp_in", "action_time_mlp_out"):
        keys |= {f"model.{n}.weight", f"model.{n}.bias"}
    return keys


def synthetic_state_dict(cfg, width: int = 32, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random tensors in the published layout, with pi0's 32-wide padded state/action projections."""
    g = torch.Generator().manual_seed(seed)
    with torch.device("meta"):
        shapes = {k: v.shape for k, v in ModeVLA(cfg).state_dict().items()}
    sd = {theirs: torch.randn(shapes[ours], generator=g) * 0.1 for ours, theirs in lerobot_key_map(cfg).items()}
    ew = cfg.expert.width
    sd["model.state_proj.weight"] = torch.randn(ew, width, generator=g) * 0.1
    sd["model.action_in_proj.weight"] = torch.randn(ew, width, generator=g) * 0.1
    sd["model.action_out_proj.weight"] = torch.randn(width, ew, generator=g) * 0.1
    sd["model.action_out_proj.bias"] = torch.randn(width, generator=g) * 0.1
    sd[P + "paligemma.lm_head.weight"] = sd[L + "embed_tokens.weight"]
    sd[P + "gemma_expert.lm_head.weight"] = torch.zeros(cfg.vocab_size, ew)
    return sd


def test_key_map_spells_the_published_names():
    cfg = get_preset("tiny")
    assert set(lerobot_key_map(cfg).values()) == published_keys(cfg)


def test_imports_synthetic_published_state_dict(make_inputs, make_noise):
    cfg = get_preset("tiny")
    sd = synthetic_state_dict(cfg)
    model, report = import_lerobot_pi0(sd, cfg)
    ours = model.state_dict()
    key_map = lerobot_key_map(cfg)
    for o, t in key_map.items():
        if o.split(".")[0] not in ("state_proj", "action_in_proj", "action_out_proj"):
            assert torch.equal(ours[o], sd[t]), o
    # padded projections: 32 published columns/rows land in our first 32 dims
    assert torch.equal(ours["state_proj.weight"][:, :32], sd["model.state_proj.weight"])
    assert (ours["state_proj.weight"][:, 32:] == 0).all()
    assert torch.equal(ours["action_in_proj.weight"][:, :32], sd["model.action_in_proj.weight"])
    assert (ours["action_in_proj.weight"][:, 32:] == 0).all()
    assert torch.equal(ours["action_out_proj.weight"][:32], sd["model.action_out_proj.weight"])
    assert torch.equal(ours["action_out_proj.bias"][:32], sd["model.action_out_proj.bias"])
    assert report.mapped == len(key_map) and len(report.ignored) == 2
    assert report.fresh and all(k.startswith("mode.") for k in report.fresh)
    # MoDE starts from scratch, so the imported model equals its backbone
    backbone = ModeVLA(get_preset("tiny", no_force=True, no_tactile=True)).eval()
    backbone.load_state_dict(ours, strict=False)
    inputs: ModelInputs = make_inputs(cfg)
    noise = make_noise(cfg)
    assert torch.equal(model.eval().sample_actions(inputs, noise=noise), backbone.sample_actions(inputs, noise=noise))


def test_wider_published_projections_are_cut_to_ours():
    cfg = get_preset("tiny")
    model, _ = import_lerobot_pi0(synthetic_state_dict(cfg, width=64), cfg)
    assert model.state_dict()["state_proj.weight"].shape[1] == 63


def test_broken_state_dict_names_every_bad_key():
    cfg = get_preset("tiny")
    sd = synthetic_state_dict(cfg)
    gone = [L + "layers.1.mlp.up_proj.weight", X + "norm.weight"]
    for k in gone:
        del sd[k]
    sd["model.paligemma_with_expert.some_new_thing.weight"] = torch.zeros(1)
    sd[V + "encoder.layers.0.mlp.fc1.weight"] = torch.zeros(3, 3)
    with pytest.raises(WeightImportError) as err:
        import_lerobot_pi0(sd, cfg)
    msg = str(err.value)
    for k in [*gone, "model.paligemma_with_expert.some_new_thing.weight", V + "encoder.layers.0.mlp.fc1.weight"]:
        assert k in msg
    assert err.value.missing == sorted(gone) and len(err.value.unexpected) == 1 and len(err.value.mismatched) == 1


def test_cli_import_lerobot(tmp_path):
    from safetensors.torch import save_file
    from typer.testing import CliRunner

    from services.vla_server.model import load_checkpoint
    from services.vla_server.model.cli import app

    cfg = get_preset("tiny")
    sd = synthetic_state_dict(cfg)
    sd[P + "gemma_expert.lm_head.weight"] = sd[P + "gemma_expert.lm_head.weight"].clone()
    save_file({k: v.contiguous().clone() for k, v in sd.items()}, str(tmp_path / "model.safetensors"))
    res = CliRunner().invoke(
        app, ["import-lerobot", str(tmp_path / "model.safetensors"), str(tmp_path / "ck"), "--preset", "tiny"]
    )
    assert res.exit_code == 0, res.output
    model = load_checkpoint(tmp_path / "ck")
    assert torch.equal(model.state_dict()["embed_tokens.weight"], sd[L + "embed_tokens.weight"])


def _hub_dir(tmp_path, cfg, shards: int = 2, tokenizer: bool = True):
    """A source in the Hub layout: sharded safetensors, model.safetensors.index.json, config.json, tokenizer."""
    import json

    from safetensors.torch import save_file

    sd = {k: v.contiguous().clone() for k, v in synthetic_state_dict(cfg).items()}
    names = sorted(sd)
    src = tmp_path / "hub"
    src.mkdir()
    weight_map = {}
    for i in range(shards):
        part = names[i::shards]
        fname = f"model-{i + 1:05d}-of-{shards:05d}.safetensors"
        save_file({k: sd[k] for k in part}, str(src / fname))
        weight_map |= dict.fromkeys(part, fname)
    (src / "model.safetensors.index.json").write_text(json.dumps({"metadata": {}, "weight_map": weight_map}))
    (src / "config.json").write_text(json.dumps({"type": "pi0"}))
    if tokenizer:
        (src / "tokenizer.model").write_bytes(b"not a real sentencepiece model, only carried")
    return src, sd


def test_hub_layout_imports_every_shard_copies_and_records_the_tokenizer(tmp_path):
    import json

    from typer.testing import CliRunner

    from services.vla_server.loading import tokenizer_path
    from services.vla_server.model import load_checkpoint
    from services.vla_server.model.cli import app

    cfg = get_preset("tiny")
    src, sd = _hub_dir(tmp_path, cfg)
    res = CliRunner().invoke(app, ["import-lerobot", str(src), str(tmp_path / "ck"), "--preset", "tiny"])
    assert res.exit_code == 0, res.output
    assert "tokenizer: sentencepiece (tokenizer.model)" in res.output
    model = load_checkpoint(tmp_path / "ck")
    assert torch.equal(model.state_dict()["embed_tokens.weight"], sd[L + "embed_tokens.weight"])
    assert (tmp_path / "ck" / "tokenizer.model").read_bytes() == (src / "tokenizer.model").read_bytes()
    record = json.loads((tmp_path / "ck" / "config.json").read_text())["extra"]["tokenizer"]
    assert record["kind"] == "sentencepiece" and len(record["sha256"]) == 64
    assert tokenizer_path(str(tmp_path / "ck")) == str(tmp_path / "ck" / "tokenizer.model")
    (tmp_path / "ck" / "tokenizer.model").unlink()  # a checkpoint whose tokenizer went missing: an error, no fallback
    with pytest.raises(NotFoundError, match="trained with tokenizer 'tokenizer.model'"):
        tokenizer_path(str(tmp_path / "ck"))


def test_a_missing_shard_or_a_preset_needing_a_tokenizer_is_a_one_line_error(tmp_path):
    from typer.testing import CliRunner

    from services.vla_server.model.cli import app

    src, _ = _hub_dir(tmp_path, get_preset("tiny"), tokenizer=False)
    ok = CliRunner().invoke(app, ["import-lerobot", str(src), str(tmp_path / "byte"), "--preset", "tiny"])
    assert ok.exit_code == 0 and "tokenizer: byte" in ok.output  # tiny's own vocabulary: the byte tokenizer
    needs = CliRunner().invoke(app, ["import-lerobot", str(src), str(tmp_path / "x"), "--preset", "paper"])
    assert needs.exit_code == 1 and "pass --tokenizer" in needs.output and needs.output.count("\n") == 1
    next(src.glob("model-00002-*.safetensors")).unlink()
    gone = CliRunner().invoke(app, ["import-lerobot", str(src), str(tmp_path / "y"), "--preset", "tiny"])
    assert gone.exit_code == 1 and "shards named by model.safetensors.index.json are missing" in gone.output

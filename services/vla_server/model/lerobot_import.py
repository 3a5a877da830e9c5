"""Import published pi0 weights in LeRobot's ``PI0Policy`` state-dict layout (openpi's PyTorch port).

One explicit key map, ours ← theirs; every tensor's shape is checked; any problem raises ONE
:class:`WeightImportError` that names every missing, unexpected and mis-shaped key. MoDE starts from
scratch (its experts' output layers are zero, so the imported model equals the published pi0).

pi0 pads state and actions to 32 dims (``max_state_dim``/``max_action_dim``); ours are 63/64:
- input projections (``state_proj``, ``action_in_proj``): published column j → our input dim j for
  j < min(theirs, ours); our extra columns are zero (the published features are unchanged); published
  columns beyond ours are dropped (they only ever multiplied zero padding).
- ``action_out_proj``: published row j → our action dim j for j < min; our extra rows keep their fresh
  init (those dims are learned in fine-tuning). The embodiments differ, so the 32 published slots carry no
  joint semantics here; the map only gives a well-defined start.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import torch
from torch import Tensor

from services.common.errors import DexmodeError
from services.vla_server.model.config import ModelConfig

if TYPE_CHECKING:
    from services.vla_server.model.pi0 import ModeVLA

PFX = "model.paligemma_with_expert."
VISION = PFX + "paligemma.model.vision_tower.vision_model."
PROJECTOR = PFX + "paligemma.model.multi_modal_projector.linear."
LANGUAGE = PFX + "paligemma.model.language_model."
EXPERT = PFX + "gemma_expert.model."

IGNORED_KEYS: frozenset[str] = frozenset(
    {
        PFX + "paligemma.lm_head.weight",  # tied to embed_tokens; pi0 never decodes text
        PFX + "gemma_expert.lm_head.weight",  # the expert's unused LM head
    }
)

PADDED_INPUT = ("state_proj.weight", "action_in_proj.weight")
PADDED_OUTPUT = ("action_out_proj.weight", "action_out_proj.bias")

_SIGLIP_LAYER = {
    "norm1": "layer_norm1",
    "norm2": "layer_norm2",
    "q_proj": "self_attn.q_proj",
    "k_proj": "self_attn.k_proj",
    "v_proj": "self_attn.v_proj",
    "o_proj": "self_attn.out_proj",
    "fc1": "mlp.fc1",
    "fc2": "mlp.fc2",
}
_GEMMA_LAYER = {
    "input_norm": "input_layernorm",
    "post_norm": "post_attention_layernorm",
    "q_proj": "self_attn.q_proj",
    "k_proj": "self_attn.k_proj",
    "v_proj": "self_attn.v_proj",
    "o_proj": "self_attn.o_proj",
    "gate_proj": "mlp.gate_proj",
    "up_proj": "mlp.up_proj",
    "down_proj": "mlp.down_proj",
}


class WeightImportError(DexmodeError, ValueError):
    """The published state dict does not fit the config; lists every offending key."""

    def __init__(self, missing: list[str], unexpected: list[str], mismatched: list[str]) -> None:
        self.missing, self.unexpected, self.mismatched = missing, unexpected, mismatched
        lines = [f"cannot import pi0 weights: {len(missing)} missing, {len(unexpected)} unexpected, "]
        lines[0] += f"{len(mismatched)} mis-shaped keys"
        lines += [f"  missing:    {k}" for k in missing]
        lines += [f"  unexpected: {k}" for k in unexpected]
        lines += [f"  shape:      {k}" for k in mismatched]
        super().__init__("\n".join(lines))


@dataclass
class ImportReport:
    """What the import did: mapped keys, ignored published keys, padding decisions, fresh MoDE keys."""

    mapped: int = 0
    ignored: list[str] = field(default_factory=list)
    padding: dict[str, str] = field(default_factory=dict)
    fresh: list[str] = field(default_factory=list)


def lerobot_key_map(cfg: ModelConfig) -> dict[str, str]:
    """Our parameter name → LeRobot's, for every backbone parameter of ``cfg``."""
    m: dict[str, str] = {
        "vision.patch_embed.weight": VISION + "embeddings.patch_embedding.weight",
        "vision.patch_embed.bias": VISION + "embeddings.patch_embedding.bias",
        "vision.pos_embed.weight": VISION + "embeddings.position_embedding.weight",
        "vision.norm.weight": VISION + "post_layernorm.weight",
        "vision.norm.bias": VISION + "post_layernorm.bias",
        "vision.proj.weight": PROJECTOR + "weight",
        "vision.proj.bias": PROJECTOR + "bias",
        "embed_tokens.weight": LANGUAGE + "embed_tokens.weight",
        "backbone.vlm.norm.weight": LANGUAGE + "norm.weight",
        "backbone.expert.norm.weight": EXPERT + "norm.weight",
    }
    for i in range(cfg.vision.depth):
        for ours, theirs in _SIGLIP_LAYER.items():
            for p in ("weight", "bias"):
                m[f"vision.layers.{i}.{ours}.{p}"] = f"{VISION}encoder.layers.{i}.{theirs}.{p}"
    for stack, base, gcfg in (("vlm", LANGUAGE, cfg.vlm), ("expert", EXPERT, cfg.expert)):
        for i in range(gcfg.depth):
            for ours, theirs in _GEMMA_LAYER.items():
                m[f"backbone.{stack}.layers.{i}.{ours}.weight"] = f"{base}layers.{i}.{theirs}.weight"
    for name in ("state_proj", "action_in_proj", "action_out_proj", "action_time_mlp_in", "action_time_mlp_out"):
        for p in ("weight", "bias"):
            m[f"{name}.{p}"] = f"model.{name}.{p}"
    return m


def _shape_ok(ours: str, want: torch.Size, got: torch.Size) -> bool:
    if ours in PADDED_INPUT:
        return len(got) == 2 and got[0] == want[0]  # [width, padded_in]
    if ours == "action_out_proj.weight":
        return len(got) == 2 and got[1] == want[1]  # [padded_out, width]
    if ours == "action_out_proj.bias":
        return len(got) == 1
    return tuple(got) == tuple(want)


def check_state_dict(state_dict: Mapping[str, Tensor], cfg: ModelConfig) -> dict[str, str]:
    """Validate keys and shapes against ``cfg``; returns the key map or raises one WeightImportError."""
    from services.vla_server.model.pi0 import ModeVLA

    key_map = lerobot_key_map(cfg)
    with torch.device("meta"):
        shapes = {k: v.shape for k, v in ModeVLA(cfg).state_dict().items()}
    expected = set(key_map.values())
    missing = sorted(expected - set(state_dict))
    unexpected = sorted(set(state_dict) - expected - IGNORED_KEYS)
    mismatched = sorted(
        f"{theirs}: ours {list(shapes[ours])}, published {list(state_dict[theirs].shape)}"
        for ours, theirs in key_map.items()
        if theirs in state_dict and not _shape_ok(ours, shapes[ours], state_dict[theirs].shape)
    )
    if missing or unexpected or mismatched:
        raise WeightImportError(missing, unexpected, mismatched)
    return key_map


def import_lerobot_pi0(state_dict: Mapping[str, Tensor], cfg: ModelConfig) -> tuple[ModeVLA, ImportReport]:
    """A :class:`ModeVLA` for ``cfg`` with the published backbone loaded and MoDE freshly initialised."""
    from services.vla_server.model.pi0 import ModeVLA

    key_map = check_state_dict(state_dict, cfg)
    model = ModeVLA(cfg)
    params = model.state_dict()
    report = ImportReport(ignored=sorted(IGNORED_KEYS & set(state_dict)))
    with torch.no_grad():
        for ours, theirs in key_map.items():
            src, dst = state_dict[theirs].to(params[ours].dtype), params[ours]
            if ours in PADDED_INPUT:
                n = min(src.shape[1], dst.shape[1])
                dst.zero_()
                dst[:, :n] = src[:, :n]
                report.padding[ours] = f"published in-dims 0..{src.shape[1] - 1} → ours 0..{n - 1}; rest zero"
            elif ours in PADDED_OUTPUT:
                n = min(src.shape[0], dst.shape[0])
                dst[:n] = src[:n]
                report.padding[ours] = f"published out-dims 0..{src.shape[0] - 1} → ours 0..{n - 1}; rest fresh"
            else:
                dst.copy_(src)
            report.mapped += 1
    report.fresh = sorted(k for k in params if k not in key_map)
    return model, report

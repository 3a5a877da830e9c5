"""MoDE-VLA configuration: frozen dataclasses and the one preset registry (DESIGN §6).

    cfg = get_preset("tiny")
    cfg = dataclasses.replace(get_preset("paper"), no_tactile=True)

Widths follow openpi's ``gemma.get_config`` and SigLIP So400m/14; the action/state layout is
``services.common.embodiment`` (63-dim state, 64-dim action, 14 force, 60 tactile).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from services.common import embodiment as emb
from services.common.names import lookup


@dataclass(frozen=True)
class VisionConfig:
    """SigLIP ViT: patch embedding, learned position embeddings, no pooling head."""

    width: int = 1152
    depth: int = 27
    mlp_dim: int = 4304
    num_heads: int = 16
    patch_size: int = 14
    image_size: int = 224

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2


@dataclass(frozen=True)
class GemmaConfig:
    """One Gemma decoder stack (the VLM or the action expert)."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int = 8
    num_kv_heads: int = 1
    head_dim: int = 256


@dataclass(frozen=True)
class MoDEConfig:
    """The Mixture-of-Dexterous-Experts pathway (paper §MoDE); it runs at the VLM width."""

    num_experts: int = 8
    top_k: int = 1
    expert_mlp_dim: int = 1024
    num_heads: int = 8
    head_dim: int = 256
    capacity_factor: float = 1.25
    """Training capacity per expert and per sample: ceil(cf * tokens_per_sample / E)."""
    eval_capacity_factor: float | None = None
    """None = no token is ever dropped in eval, so a request's routing never depends on capacity."""
    router_jitter: float = 0.01
    """Multiplicative input jitter U(1-eps, 1+eps) on the router input, training only (Switch)."""
    load_balance_weight: float = 0.01
    z_loss_weight: float = 1e-3


@dataclass(frozen=True)
class ModelConfig:
    """Everything that defines a MoDE-VLA network. Frozen; derive variants with ``dataclasses.replace``."""

    name: str
    vision: VisionConfig
    vlm: GemmaConfig
    expert: GemmaConfig
    mode: MoDEConfig = field(default_factory=MoDEConfig)
    vocab_size: int = 257_152
    max_token_len: int = 48
    num_views: int = 3
    action_horizon: int = emb.ACTION_HORIZON
    state_dim: int = emb.STATE_DIM
    action_dim: int = emb.ACTION_DIM
    force_dim: int = emb.FORCE_DIM
    tactile_dim: int = emb.TACTILE_DIM
    time_min_period: float = 4e-3
    time_max_period: float = 4.0
    time_beta_alpha: float = 1.5
    time_beta_beta: float = 1.0
    time_scale: float = 0.999
    time_offset: float = 0.001
    rope_theta: float = 10_000.0
    no_force: bool = False
    """Ablation: no force tokens, no W_f, no arm-side MoDE correction."""
    no_tactile: bool = False
    """Ablation: no tactile tokens, no W_g, no hand-side MoDE correction."""
    no_copilot: bool = False
    """Ablation: the trigger is not trained (and is output as 0); hands are imitated everywhere."""

    def __post_init__(self) -> None:
        if (self.vlm.num_heads, self.vlm.head_dim, self.vlm.num_kv_heads) != (
            self.expert.num_heads,
            self.expert.head_dim,
            self.expert.num_kv_heads,
        ):
            raise ValueError("VLM and expert share one attention: heads, head_dim and kv heads must match")
        if self.mode.top_k != 1:
            raise ValueError("MoDE routing is top-1 (paper); top_k must be 1")
        if self.vision.image_size % self.vision.patch_size:
            raise ValueError("image_size must be a multiple of patch_size")

    @property
    def use_force(self) -> bool:
        return not self.no_force

    @property
    def use_tactile(self) -> bool:
        return not self.no_tactile

    @property
    def use_mode(self) -> bool:
        return self.use_force or self.use_tactile

    @property
    def prefix_len(self) -> int:
        return self.num_views * self.vision.num_patches + self.max_token_len

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        d = dict(d)
        d["vision"] = VisionConfig(**d["vision"])
        d["vlm"] = GemmaConfig(**d["vlm"])
        d["expert"] = GemmaConfig(**d["expert"])
        d["mode"] = MoDEConfig(**d["mode"])
        return cls(**d)


# --- presets -----------------------------------------------------------------------------------

_PRESETS: dict[str, Callable[[], ModelConfig]] = {}


def register_preset(fn: Callable[[], ModelConfig]) -> Callable[[], ModelConfig]:
    """Register a preset factory under its function name (a fresh config per call)."""
    _PRESETS[fn.__name__] = fn
    return fn


@register_preset
def paper() -> ModelConfig:
    """pi0 (So400m/14 + Gemma-2B + Gemma-300M) + MoDE, E = 8, top-1, H = 50, 3 views of 224²."""
    return ModelConfig(
        name="paper",
        vision=VisionConfig(width=1152, depth=27, mlp_dim=4304, num_heads=16, patch_size=14, image_size=224),
        vlm=GemmaConfig(width=2048, depth=18, mlp_dim=16_384, num_heads=8, num_kv_heads=1, head_dim=256),
        expert=GemmaConfig(width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256),
        mode=MoDEConfig(num_experts=8, expert_mlp_dim=1024, num_heads=8, head_dim=256),
    )


@register_preset
def small() -> ModelConfig:
    """A few-million-parameter model for CPU training runs and the embedded demo on a laptop."""
    return ModelConfig(
        name="small",
        vision=VisionConfig(width=192, depth=4, mlp_dim=768, num_heads=4, patch_size=16, image_size=112),
        vlm=GemmaConfig(width=256, depth=4, mlp_dim=1024, num_heads=4, num_kv_heads=1, head_dim=64),
        expert=GemmaConfig(width=128, depth=4, mlp_dim=512, num_heads=4, num_kv_heads=1, head_dim=64),
        mode=MoDEConfig(num_experts=8, expert_mlp_dim=256, num_heads=4, head_dim=64),
        vocab_size=259,
        max_token_len=32,
    )


@register_preset
def mini() -> ModelConfig:
    """The smallest preset that can fit its demonstrations on a CPU: the demo checkpoint and the Table II runs.

    Its action expert is wider (128) than the action (64 dims). ``tiny``'s 32-wide expert projects every
    noisy action into 32 dims and back, so its velocity has rank <= 32 and the flow loss cannot fall
    below about half the noise's variance (``check_capacity``).
    """
    return ModelConfig(
        name="mini",
        vision=VisionConfig(width=64, depth=2, mlp_dim=128, num_heads=2, patch_size=8, image_size=96),
        vlm=GemmaConfig(width=128, depth=2, mlp_dim=256, num_heads=2, num_kv_heads=1, head_dim=32),
        expert=GemmaConfig(width=128, depth=2, mlp_dim=256, num_heads=2, num_kv_heads=1, head_dim=32),
        mode=MoDEConfig(num_experts=8, expert_mlp_dim=64, num_heads=2, head_dim=32),
        vocab_size=259,
        max_token_len=16,
    )


@register_preset
def tiny() -> ModelConfig:
    """CPU tests: forward + 10-step sample well under a second."""
    return ModelConfig(
        name="tiny",
        vision=VisionConfig(width=32, depth=2, mlp_dim=64, num_heads=2, patch_size=8, image_size=96),
        vlm=GemmaConfig(width=64, depth=2, mlp_dim=256, num_heads=2, num_kv_heads=1, head_dim=16),
        expert=GemmaConfig(width=32, depth=2, mlp_dim=64, num_heads=2, num_kv_heads=1, head_dim=16),
        mode=MoDEConfig(num_experts=8, expert_mlp_dim=32, num_heads=2, head_dim=16),
        vocab_size=259,
        max_token_len=16,
    )


def check_capacity(cfg: ModelConfig) -> str | None:
    """Why this config cannot fit a flow-matching target, or None.

    The velocity is ``action_out_proj`` of the expert's width-``w`` stream, so its rank is at most ``w``. The
    target ``ε − a`` carries independent noise in every one of the ``action_dim`` dims, and a rank-``w``
    prediction leaves at least ``(action_dim − w) / action_dim`` of its variance unexplained.
    """
    w, a = cfg.expert.width, cfg.action_dim
    if w >= a:
        return None
    return (
        f"preset {cfg.name!r}: the action expert's width {w} is below the action's {a} dims, so the predicted "
        f"velocity has rank <= {w} and the flow loss cannot fall below about {(a - w) / a:.2f}; train a wider "
        "preset (mini, small, paper)"
    )


def preset_names() -> list[str]:
    return sorted(_PRESETS)


def get_preset(name: str, **overrides: Any) -> ModelConfig:
    """A fresh config for a named preset; a typo gets the closest names in the error.

    ``overrides`` replace top-level fields, e.g. ``get_preset("tiny", no_force=True)``.

    Raises:
        UnknownNameError: no preset has that name.
    """
    cfg = lookup(_PRESETS, name, "model preset", cutoff=0.3)()
    return dataclasses.replace(cfg, **overrides) if overrides else cfg

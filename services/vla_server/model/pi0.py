"""MoDE-VLA: the pi0 backbone (SigLIP + Gemma VLM + Gemma action expert) with the MoDE pathway.

Flow-matching convention (pi0/openpi): t = 1 is noise, t = 0 is data;
``x_t = t·ε + (1 − t)·x0``, the network predicts ``v ≈ ε − x0``, and sampling integrates t = 1 → 0
with N Euler steps ``x ← x − v/N``. The prefix (images + prompt) runs once per inference; its per-layer
K/V and MoDE's prefix K/V are cached and reused by every denoising step.

Sequence layout (block-causal): ``[prefix | state | actions]`` with ``ar = [0…0 | 1 | 1 0…0]``; prefix tokens
see only the prefix, the state token sees prefix + itself, action tokens see everything. The state token
sees neither the noise nor the time, so inference runs it once with the prefix (``prefill``) and its K/V
join the static cache; each denoising step then runs only the H action tokens, which see every cached key:
no mask at all unless the prefix has padding (:class:`~services.vla_server.model.gemma.BlockCausal`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float, Int
from torch import Tensor, nn

from services.common import embodiment as emb
from services.vla_server.model.config import ModelConfig
from services.vla_server.model.gemma import (
    BlockCausal,
    KVCache,
    MixtureTransformer,
    all_true,
    make_attn_mask,
    mask_bias,
)
from services.vla_server.model.mode import MoDE, MoDEContext, RouterStats
from services.vla_server.model.observation import ModelInputs
from services.vla_server.model.siglip import SiglipVision


def posemb_sincos(t: Float[Tensor, " b"], dim: int, min_period: float, max_period: float) -> Float[Tensor, "b dim"]:
    """pi0's time embedding: periods log-spaced from ``min_period`` to ``max_period``; ``[sin ‖ cos]``."""
    fraction = torch.linspace(0.0, 1.0, dim // 2, dtype=torch.float64, device=t.device)
    period = min_period * (max_period / min_period) ** fraction
    x = t.double()[:, None] * (2.0 * math.pi / period)[None]
    return torch.cat([x.sin(), x.cos()], dim=-1).float()


@dataclass
class PrefixCache:
    """What one inference computes once: the backbone's K/V of prefix + state, MoDE's context, the layout.

    Attributes:
        kv: the static cache, prefix and state committed, room for the H action tokens after them.
        layout: the action tokens' attention (one block seeing every key; biases only if the prefix pads).
        positions: ``[b, H]`` RoPE positions of the action tokens.
        mode: MoDE's per-inference context (None without MoDE).
    """

    kv: KVCache
    layout: BlockCausal
    positions: Tensor
    mode: MoDEContext | None


class ModeVLA(nn.Module):
    """pi0 + MoDE. ``compute_loss`` for training; ``sample_actions`` (and ``…_with_counts``) for inference."""

    dense_attention: bool = False
    """Use openpi's dense ``[b, q, k]`` mask in :meth:`forward_velocity` (the reference path; slower)."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        cfg, ew = config, config.expert.width
        self.vision = SiglipVision(cfg.vision, out_dim=cfg.vlm.width)
        self.embed_tokens = nn.Embedding(cfg.vocab_size, cfg.vlm.width)
        self.backbone = MixtureTransformer(cfg.vlm, cfg.expert, cfg.rope_theta)
        self.state_proj = nn.Linear(cfg.state_dim, ew)
        self.action_in_proj = nn.Linear(cfg.action_dim, ew)
        self.action_time_mlp_in = nn.Linear(2 * ew, ew)
        self.action_time_mlp_out = nn.Linear(ew, ew)
        self.action_out_proj = nn.Linear(ew, cfg.action_dim)
        self.mode = MoDE(cfg) if cfg.use_mode else None

    @property
    def dtype(self) -> torch.dtype:
        return self.action_in_proj.weight.dtype

    # --- embeddings ------------------------------------------------------------------------------

    def embed_prefix(self, inputs: ModelInputs) -> tuple[Tensor, Bool[Tensor, "b s"], Bool[Tensor, "b s"]]:
        """Image tokens (per view) then language tokens (×√width); all bidirectional (ar = 0)."""
        b, nv = inputs.images.shape[:2]
        img = self.vision(inputs.images.flatten(0, 1).to(self.dtype))
        img = img.reshape(b, nv * img.shape[1], img.shape[2])
        img_pad = inputs.image_masks[:, :, None].expand(b, nv, img.shape[1] // nv).reshape(b, -1)
        lang = self.embed_tokens(inputs.tokens) * math.sqrt(self.config.vlm.width)
        embs = torch.cat([img, lang.to(img.dtype)], dim=1)
        pad = torch.cat([img_pad, inputs.token_mask], dim=1)
        return embs, pad, torch.zeros_like(pad)

    def embed_state(self, state: Float[Tensor, "b ds"]) -> Float[Tensor, "b 1 we"]:
        """pi0's state token (the suffix's first block)."""
        return self.state_proj(state.to(self.dtype))[:, None]

    def embed_actions(self, x_t: Float[Tensor, "b h da"], t: Float[Tensor, " b"]) -> Float[Tensor, "b h we"]:
        """H action tokens fused with the time embedding by a swish MLP (the suffix's second block)."""
        b, h, _ = x_t.shape
        ew = self.config.expert.width
        time_emb = posemb_sincos(t, ew, self.config.time_min_period, self.config.time_max_period).to(self.dtype)
        act = self.action_in_proj(x_t.to(self.dtype))
        fused = torch.cat([act, time_emb[:, None].expand(b, h, ew)], dim=-1)
        return self.action_time_mlp_out(F.silu(self.action_time_mlp_in(fused)))

    def embed_suffix(
        self, state: Float[Tensor, "b ds"], x_t: Float[Tensor, "b h da"], t: Float[Tensor, " b"]
    ) -> tuple[Tensor, Bool[Tensor, "b s"], Bool[Tensor, "b s"]]:
        """``[state | actions]`` with openpi's pad and ar flags (the dense-mask reference path)."""
        b, h, _ = x_t.shape
        embs = torch.cat([self.embed_state(state), self.embed_actions(x_t, t)], dim=1)
        pad = torch.ones(b, h + 1, dtype=torch.bool, device=x_t.device)
        ar = torch.zeros_like(pad)
        ar[:, :2] = True  # state starts a block, the first action starts the next
        return embs, pad, ar

    # --- the velocity field ----------------------------------------------------------------------

    def _mode_context(self, z_prefix: Tensor, pad: Tensor, inputs: ModelInputs) -> MoDEContext | None:
        if self.mode is None:
            return None
        return self.mode.prepare(z_prefix, pad, inputs.force, inputs.tactile)

    def _head(
        self, suffix_out: Tensor, mode_ctx: MoDEContext | None
    ) -> tuple[Float[Tensor, "b h a"], RouterStats | None]:
        """``v = action_out_proj(Z_suffix) + MoDE correction`` (see ``mode.py`` for the reading)."""
        z = suffix_out[:, -self.config.action_horizon :]
        v = self.action_out_proj(z).float()
        if mode_ctx is None or self.mode is None:
            return v, None
        corr, stats = self.mode(mode_ctx, z)
        return v + corr.float(), stats

    def forward_velocity(
        self, inputs: ModelInputs, x_t: Float[Tensor, "b h a"], t: Float[Tensor, " b"]
    ) -> tuple[Float[Tensor, "b h a"], RouterStats | None]:
        """The uncached velocity: one joint pass over ``[prefix | state | actions]`` (training and tests).

        With ``dense_attention`` set on the model the pass uses openpi's dense block-causal mask (the
        reference the block layout is tested against); otherwise three blocks of key-prefix attention.
        """
        p_emb, p_pad, p_ar = self.embed_prefix(inputs)
        s_emb, s_pad, s_ar = self.embed_suffix(inputs.state, x_t, t)
        pad, ar = torch.cat([p_pad, s_pad], dim=1), torch.cat([p_ar, s_ar], dim=1)
        positions = torch.cumsum(pad.long(), dim=1) - 1
        if self.dense_attention:
            layout: BlockCausal | Tensor = make_attn_mask(pad, ar)
        else:
            layout = BlockCausal.over((p_pad.shape[1], 1, x_t.shape[1]), pad, self.dtype)
        out = self.backbone(p_emb, s_emb, layout, positions)
        assert out.prefix is not None and out.suffix is not None
        return self._head(out.suffix, self._mode_context(out.prefix, p_pad, inputs))

    def prefill(self, inputs: ModelInputs, padded: bool | None = None) -> PrefixCache:
        """Run the prefix, then the state token, once: their K/V into a static cache, plus MoDE's context.

        Args:
            inputs: the observations.
            padded: whether any prefix token is padding; None reads it from the masks (one device sync).
                A captured CUDA graph passes what the caller found before capture.
        """
        p_emb, p_pad, _ = self.embed_prefix(inputs)
        b, sp = p_pad.shape
        h = self.config.action_horizon
        if padded is None:
            padded = not all_true(p_pad)
        bias = mask_bias(torch.cat([p_pad, p_pad.new_ones(b, 1 + h)], dim=1), self.dtype) if padded else None

        def keys(n: int) -> Tensor | None:
            return None if bias is None else bias[:, :n]

        kv = KVCache.empty(self.config.vlm, b, sp + 1 + h, self.dtype, p_emb.device)
        positions = torch.cumsum(p_pad.long(), dim=1) - 1
        out = self.backbone(p_emb, None, BlockCausal((sp,), keys(sp)), positions, kv, need_output=self.mode is not None)
        kv.advance(sp)
        n_valid = p_pad.long().sum(dim=1, keepdim=True)  # the state token's position
        self.backbone(None, self.embed_state(inputs.state), BlockCausal((1,), keys(sp + 1)), n_valid, kv, False)
        kv.advance(1)
        ctx = self._mode_context(out.prefix, p_pad, inputs) if out.prefix is not None else None
        actions_at = n_valid + 1 + torch.arange(h, device=p_pad.device)[None]
        return PrefixCache(kv=kv, layout=BlockCausal((h,), bias), positions=actions_at, mode=ctx)

    def denoise_step(
        self, inputs: ModelInputs, cache: PrefixCache, x_t: Tensor, t: Tensor
    ) -> tuple[Float[Tensor, "b h a"], RouterStats | None]:
        """The cached velocity: only the H action tokens run, attending to the cached prefix and state."""
        out = self.backbone(None, self.embed_actions(x_t, t), cache.layout, cache.positions, cache=cache.kv)
        assert out.suffix is not None
        return self._head(out.suffix, cache.mode)

    # --- training --------------------------------------------------------------------------------

    def sample_time(self, b: int, device: torch.device | str) -> Float[Tensor, " b"]:
        """``t ~ Beta(1.5, 1)·0.999 + 0.001`` (more mass near t = 1, the noisy end)."""
        c = self.config
        beta = torch.distributions.Beta(torch.tensor(c.time_beta_alpha), torch.tensor(c.time_beta_beta))
        return (beta.sample((b,)) * c.time_scale + c.time_offset).to(device)

    def compute_loss(
        self,
        batch: ModelInputs,
        actions: Float[Tensor, "b h a"],
        hand_mask: Tensor | None = None,
        *,
        noise: Tensor | None = None,
        time: Tensor | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """Flow-matching MSE (masked) + MoE load-balance and z losses.

        Args:
            batch: the observations.
            actions: ``[b, H, 64]`` target chunk x0.
            hand_mask: loss weight per action element, ``[b, H, 64]`` or ``[b, 64]``; 0 drops an element
                (the hand IMCopilot controlled is not imitated). Ignored under ``no_copilot``.
            noise, time: fix ε ``[b, H, 64]`` and t ``[b]`` (tests); sampled when None.
        """
        b = actions.shape[0]
        actions = actions.float()
        eps = torch.randn_like(actions) if noise is None else noise.float()
        t = self.sample_time(b, actions.device) if time is None else time.float()
        x_t = t[:, None, None] * eps + (1.0 - t[:, None, None]) * actions
        target = eps - actions
        v, stats = self.forward_velocity(batch, x_t, t)
        w = self.loss_weights(actions, hand_mask)
        fm = ((v - target).square() * w).sum() / w.sum().clamp_min(1.0)
        metrics = {"fm_loss": fm.detach()}
        loss = fm
        if stats is not None:
            lb, z = stats.load_balance_loss(), stats.z_loss()
            loss = loss + self.config.mode.load_balance_weight * lb + self.config.mode.z_loss_weight * z
            metrics |= {
                "lb_loss": lb.detach(),
                "z_loss": z.detach(),
                "dropped_frac": (~stats.kept).float().mean().detach(),
                "expert_frac": stats.counts.float().sum(0).div(stats.counts.sum()).detach(),
            }
        metrics["loss"] = loss.detach()
        return loss, metrics

    def loss_weights(self, actions: Tensor, hand_mask: Tensor | None) -> Float[Tensor, "b h a"]:
        w = torch.ones_like(actions)
        if self.config.no_copilot:
            w[..., emb.TRIGGER] = 0.0  # the trigger is not learned; hands are imitated everywhere
            return w
        if hand_mask is not None:
            m = hand_mask.to(w.dtype)
            w = w * (m[:, None, :] if m.ndim == 2 else m)
        return w

    # --- inference -------------------------------------------------------------------------------

    def sample_actions(
        self,
        inputs: ModelInputs,
        noise: Float[Tensor, "b h a"] | None = None,
        num_steps: int = 10,
        use_cache: bool = True,
        prefix: Float[Tensor, "b h a"] | None = None,
        prefix_weight: Float[Tensor, "b h"] | None = None,
    ) -> Float[Tensor, "b h a"]:
        """Integrate t = 1 → 0 with ``num_steps`` Euler steps; ``[b, H, 64]`` float32.

        The arguments are those of :meth:`sample_actions_with_counts`, which also returns the expert counts.
        """
        actions, _ = self.sample_actions_with_counts(inputs, noise, num_steps, use_cache, prefix, prefix_weight)
        return actions

    @torch.no_grad()
    def sample_actions_with_counts(
        self,
        inputs: ModelInputs,
        noise: Float[Tensor, "b h a"] | None = None,
        num_steps: int = 10,
        use_cache: bool = True,
        prefix: Float[Tensor, "b h a"] | None = None,
        prefix_weight: Float[Tensor, "b h"] | None = None,
    ) -> tuple[Float[Tensor, "b h a"], Int[Tensor, "b e"]]:
        """Integrate t = 1 → 0 with ``num_steps`` Euler steps: actions ``[b, H, 64]`` float32 and expert counts.

        The counts ``[b, E]`` are each request's expert tokens summed over the denoising steps (zeros
        without MoDE). Each request's result depends only on its own inputs and noise (no cross-batch op
        in eval), so a batched call equals the single calls. ``use_cache=False`` recomputes the prefix
        every step (the reference path for tests and benchmarks).

        Real-time chunking by inpainting: with ``prefix`` (actions the robot will still execute, in model
        units) and ``prefix_weight`` ``w ∈ [0, 1]`` per step, after every Euler step the sample is pulled
        toward the prefix's point on the same noise path, ``x ← w·(t·ε + (1 − t)·prefix) + (1 − w)·x``. At
        t = 0 the steps with ``w = 1`` equal the prefix exactly and the rest is denoised around them;
        ``w = 0`` (the default) leaves a request untouched, bit for bit.
        """
        cfg = self.config
        shape = (inputs.batch_size, cfg.action_horizon, cfg.action_dim)
        x = torch.randn(shape, device=inputs.state.device) if noise is None else noise.float().clone()
        if (prefix is None) != (prefix_weight is None):
            raise ValueError("prefix and prefix_weight go together")
        if use_cache:  # the eager path decides the layout here; a CUDA graph decides it before capture
            inputs = inputs.trim_padding()
        return self.integrate(inputs, x, num_steps, use_cache=use_cache, prefix=prefix, prefix_weight=prefix_weight)

    def integrate(
        self,
        inputs: ModelInputs,
        x: Float[Tensor, "b h a"],
        num_steps: int,
        *,
        use_cache: bool = True,
        prefix: Float[Tensor, "b h a"] | None = None,
        prefix_weight: Float[Tensor, "b h"] | None = None,
        padded: bool | None = None,
        denoise: Callable[..., tuple[Tensor, RouterStats | None]] | None = None,
    ) -> tuple[Float[Tensor, "b h a"], Int[Tensor, "b e"]]:
        """The sampling loop proper, from noise ``x`` (float32, left unchanged); see :meth:`sample_actions_with_counts`.

        With ``padded`` given (and no host-synchronising ``denoise``) it reads nothing back from the device,
        so a CUDA graph can capture it whole. ``denoise`` replaces :meth:`denoise_step` (a compiled one).
        """
        cfg = self.config
        b = x.shape[0]
        inpaint = None
        if prefix is not None and prefix_weight is not None:
            inpaint = (x.clone(), prefix.float(), prefix_weight.float()[..., None])
        counts = torch.zeros(b, cfg.mode.num_experts, dtype=torch.int64, device=x.device)
        cache = self.prefill(inputs, padded) if use_cache else None
        step = denoise or self.denoise_step
        dt = -1.0 / num_steps
        for k in range(num_steps):
            t = torch.full((b,), 1.0 + k * dt, device=x.device)
            if cache is not None:
                v, stats = step(inputs, cache, x, t)
            else:
                v, stats = self.forward_velocity(inputs, x, t)
            x = x + dt * v
            if inpaint is not None:
                eps, target, w = inpaint
                t_next = 0.0 if k == num_steps - 1 else 1.0 + (k + 1) * dt
                x = w * (t_next * eps + (1.0 - t_next) * target) + (1.0 - w) * x
            if stats is not None:
                counts += stats.counts
        if cfg.no_copilot:
            x[..., emb.TRIGGER] = 0.0
        return x, counts

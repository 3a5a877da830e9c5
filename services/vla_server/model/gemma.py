"""Gemma blocks and pi0's mixture of two transformers sharing one attention per layer.

Conventions (openpi ``gemma.py``): RMSNorm scales by ``(1 + w)`` with ``w`` initialised to 0; RoPE with
θ = 10,000 on the split-halves convention; grouped-query attention (1 KV head); GeGLU MLP with tanh GELU.
The VLM runs over the prefix, the action expert over the suffix; in every layer the queries, keys and
values of both streams are concatenated along the sequence and go through ONE attention, then each
stream continues with its own output projection and MLP.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import cast

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float, Int
from torch import Tensor, nn

from services.vla_server.model.config import GemmaConfig

KVCache = list[tuple[Tensor, Tensor]]
"""Per layer ``(k, v)``, each ``[b, kv_heads, s, head_dim]``, after RoPE."""


class RMSNorm(nn.Module):
    """Gemma RMSNorm: ``x / rms(x) * (1 + w)``, computed in float32."""

    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.zeros(dim))

    def forward(self, x: Float[Tensor, "*b d"]) -> Float[Tensor, "*b d"]:
        xf = x.float()
        y = xf * torch.rsqrt(xf.square().mean(-1, keepdim=True) + self.eps)
        return (y * (1.0 + self.weight.float())).to(x.dtype)


def rope_tables(positions: Int[Tensor, "b s"], head_dim: int, theta: float) -> tuple[Tensor, Tensor]:
    """``cos, sin`` of the RoPE angles, ``[b, 1, s, head_dim / 2]`` float32; shared by every layer."""
    half = head_dim // 2
    inv_freq = theta ** (-2.0 * torch.arange(half, device=positions.device, dtype=torch.float32) / head_dim)
    angles = positions[:, None, :, None].float() * inv_freq
    return angles.cos(), angles.sin()


def apply_rope(
    x: Float[Tensor, "b h s d"],
    positions: Int[Tensor, "b s"],
    theta: float,
    tables: tuple[Tensor, Tensor] | None = None,
) -> Float[Tensor, "b h s d"]:
    """Rotary embedding; the first and second halves of ``d`` are the two rotated coordinates."""
    cos, sin = tables if tables is not None else rope_tables(positions, x.shape[-1], theta)
    x1, x2 = x.float().chunk(2, dim=-1)
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1).to(x.dtype)


def mask_bias(mask: Bool[Tensor, "*b q k"], dtype: torch.dtype) -> Float[Tensor, "*b q k"]:
    """Additive attention bias: 0 where visible, the dtype's lowest value where not (faster than bool)."""
    return torch.zeros(mask.shape, dtype=dtype, device=mask.device).masked_fill_(~mask, torch.finfo(dtype).min)


def attention(
    q: Float[Tensor, "b h q d"],
    k: Float[Tensor, "b kv k d"],
    v: Float[Tensor, "b kv k d"],
    bias: Float[Tensor, "b q k"],
) -> Float[Tensor, "b q hd"]:
    """Scaled dot-product attention with GQA; ``bias`` from :func:`mask_bias` (every row sees a key)."""
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias[:, None], enable_gqa=k.shape[1] != q.shape[1])
    return out.transpose(1, 2).flatten(2)


class GemmaBlock(nn.Module):
    """One decoder layer's weights; the attention itself is computed by :class:`MixtureTransformer`."""

    def __init__(self, cfg: GemmaConfig) -> None:
        super().__init__()
        self.cfg = cfg
        w, hd = cfg.width, cfg.head_dim
        self.input_norm = RMSNorm(w)
        self.q_proj = nn.Linear(w, cfg.num_heads * hd, bias=False)
        self.k_proj = nn.Linear(w, cfg.num_kv_heads * hd, bias=False)
        self.v_proj = nn.Linear(w, cfg.num_kv_heads * hd, bias=False)
        self.o_proj = nn.Linear(cfg.num_heads * hd, w, bias=False)
        self.post_norm = RMSNorm(w)
        self.gate_proj = nn.Linear(w, cfg.mlp_dim, bias=False)
        self.up_proj = nn.Linear(w, cfg.mlp_dim, bias=False)
        self.down_proj = nn.Linear(cfg.mlp_dim, w, bias=False)

    def qkv(self, x: Float[Tensor, "b s w"]) -> tuple[Tensor, Tensor, Tensor]:
        """``q [b, heads, s, hd]``, ``k, v [b, kv_heads, s, hd]`` (before RoPE)."""
        h = self.input_norm(x)
        b, s, _ = x.shape
        hd = self.cfg.head_dim
        q = self.q_proj(h).view(b, s, -1, hd).transpose(1, 2)
        k = self.k_proj(h).view(b, s, -1, hd).transpose(1, 2)
        v = self.v_proj(h).view(b, s, -1, hd).transpose(1, 2)
        return q, k, v

    def finish(self, x: Float[Tensor, "b s w"], attn: Float[Tensor, "b s hd"]) -> Float[Tensor, "b s w"]:
        """Output projection + residual, then the GeGLU MLP + residual."""
        x = x + self.o_proj(attn.to(x.dtype))
        h = self.post_norm(x)
        return x + self.down_proj(F.gelu(self.gate_proj(h), approximate="tanh") * self.up_proj(h))


class GemmaStack(nn.Module):
    """A stack of Gemma layers plus the final norm (no embedding: inputs arrive embedded)."""

    def __init__(self, cfg: GemmaConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.layers = nn.ModuleList([GemmaBlock(cfg) for _ in range(cfg.depth)])
        self.norm = RMSNorm(cfg.width)


@dataclass
class MixtureOutput:
    """Final-normed outputs per stream (None where the stream was absent) and the KV cache if asked."""

    prefix: Tensor | None
    suffix: Tensor | None
    cache: KVCache | None


class MixtureTransformer(nn.Module):
    """VLM (prefix) + action expert (suffix) with one shared attention per layer (pi0)."""

    def __init__(self, vlm: GemmaConfig, expert: GemmaConfig, rope_theta: float = 10_000.0) -> None:
        super().__init__()
        if vlm.depth != expert.depth:
            raise ValueError("the VLM and the expert must have the same depth (one shared attention per layer)")
        self.vlm = GemmaStack(vlm)
        self.expert = GemmaStack(expert)
        self.rope_theta = rope_theta

    def forward(
        self,
        prefix: Float[Tensor, "b sp wp"] | None,
        suffix: Float[Tensor, "b ss ws"] | None,
        mask: Bool[Tensor, "b q k"],
        positions: Int[Tensor, "b q"],
        cache: KVCache | None = None,
        return_cache: bool = False,
        need_output: bool = True,
    ) -> MixtureOutput:
        """Run the present streams through every layer.

        Args:
            prefix, suffix: embedded tokens of each stream; either may be None.
            mask: queries are the present streams in order; keys are ``cache`` (if any) then the queries.
            positions: RoPE positions of the query tokens.
            cache: per-layer K/V of tokens already processed (the prefix), reused read-only.
            return_cache: return this call's per-layer K/V (used to cache the prefix).
            need_output: with ``return_cache``, False skips the last layer's attention/MLP and the final norm,
                whose output only MoDE reads (pi0 itself needs just the prefix K/V).
        """
        streams = [(s, x) for s, x in ((self.vlm, prefix), (self.expert, suffix)) if x is not None]
        lengths = [x.shape[1] for _, x in streams]
        xs = [x for _, x in streams]
        new_cache: KVCache = []
        tables = rope_tables(positions, self.vlm.cfg.head_dim, self.rope_theta)
        bias = mask_bias(mask, xs[0].dtype)
        for i in range(self.vlm.cfg.depth):
            blocks = [cast(GemmaBlock, stack.layers[i]) for stack, _ in streams]
            parts = [blk.qkv(x) for blk, x in zip(blocks, xs, strict=True)]
            q = torch.cat([p[0] for p in parts], dim=2)
            k = torch.cat([p[1] for p in parts], dim=2)
            v = torch.cat([p[2] for p in parts], dim=2)
            q = apply_rope(q, positions, self.rope_theta, tables)
            k = apply_rope(k, positions, self.rope_theta, tables)
            if return_cache:
                new_cache.append((k, v))
                if not need_output and i == self.vlm.cfg.depth - 1:
                    return MixtureOutput(prefix=None, suffix=None, cache=new_cache)
            if cache is not None:
                k = torch.cat([cache[i][0], k], dim=2)
                v = torch.cat([cache[i][1], v], dim=2)
            out = attention(q, k, v, bias)
            chunks = out.split(lengths, dim=1)
            xs = [blk.finish(x, a) for blk, x, a in zip(blocks, xs, chunks, strict=True)]
        outs = iter([stack.norm(x) for (stack, _), x in zip(streams, xs, strict=True)])
        return MixtureOutput(
            prefix=next(outs) if prefix is not None else None,
            suffix=next(outs) if suffix is not None else None,
            cache=new_cache if return_cache else None,
        )


def make_attn_mask(pad: Bool[Tensor, "b s"], ar: Bool[Tensor, "b s"]) -> Bool[Tensor, "b s s"]:
    """Block-causal mask (openpi ``make_attn_mask``): token i sees j iff cumsum(ar)[j] <= cumsum(ar)[i].

    ``ar[j] = True`` starts a new block that earlier tokens cannot see. Padding is never seen; a padded
    query sees itself only, so no softmax row is empty (its output is discarded).
    """
    cum = torch.cumsum(ar.long(), dim=1)
    att = cum[:, None, :] <= cum[:, :, None]
    valid = pad[:, None, :] & pad[:, :, None]
    eye = torch.eye(pad.shape[1], dtype=torch.bool, device=pad.device)
    return (att & valid) | eye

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


class KVCache:
    """Static per-layer K/V buffers ``[b, kv_heads, capacity, head_dim]`` (after RoPE), written in place.

    ``length`` tokens are committed. A pass over the cache writes its queries' K/V at ``length`` and attends
    over ``[:length + queries]``; the caller commits them with :meth:`advance` (the prefix, the state token)
    or leaves them to be overwritten by the next pass (each denoising step's actions). The buffers never
    move or grow, so a captured CUDA graph replays on the same memory and no step copies the prefix.
    """

    def __init__(self, k: list[Tensor], v: list[Tensor]) -> None:
        self.k, self.v, self.length = k, v, 0

    @classmethod
    def empty(cls, cfg: GemmaConfig, batch: int, capacity: int, dtype: torch.dtype, device: torch.device) -> KVCache:
        shape = (batch, cfg.num_kv_heads, capacity, cfg.head_dim)
        k = [torch.empty(shape, dtype=dtype, device=device) for _ in range(cfg.depth)]
        return cls(k, [torch.empty_like(t) for t in k])

    @property
    def capacity(self) -> int:
        return self.k[0].shape[2]

    def write(self, layer: int, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        """Put one pass's K/V at ``length``; the keys and values it attends over (committed + its own)."""
        end = self.length + k.shape[2]
        if end > self.capacity:
            raise ValueError(f"KV cache overflow: {end} tokens > capacity {self.capacity}")
        self.k[layer][:, :, self.length : end] = k
        self.v[layer][:, :, self.length : end] = v
        return self.k[layer][:, :, :end], self.v[layer][:, :, :end]

    def advance(self, n: int) -> None:
        """Commit the last pass's ``n`` tokens: later passes see them and write after them."""
        self.length += n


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


def all_true(mask: Tensor) -> bool:
    """Whether every element is True (one device sync); False on the meta device, which holds no values."""
    return mask.device.type != "meta" and bool(mask.all())


@dataclass(frozen=True)
class BlockCausal:
    """pi0's attention layout without a dense mask: query blocks, each seeing every key up to its own end.

    The queries are ``blocks`` consecutive runs (e.g. ``(prefix, state, actions)``); the keys are the cache's,
    then the queries' own. Block ``j`` sees the cache and blocks ``0..j``, minus the padded keys. Each block
    is one SDPA call over a key prefix, so with no padding there is no mask at all and SDPA may pick its
    flash kernel; with padding the mask is one ``[b, 1, 1, k]`` row of key biases, broadcast.

    Attributes:
        blocks: query tokens per block, in sequence order.
        key_bias: ``[b, k]`` additive bias over all keys (cache first), or None when every key is real.
    """

    blocks: tuple[int, ...]
    key_bias: Float[Tensor, "b k"] | None = None

    @staticmethod
    def over(blocks: tuple[int, ...], key_valid: Bool[Tensor, "b k"] | None, dtype: torch.dtype) -> BlockCausal:
        """The layout with ``key_valid`` (None = all real) as biases; an all-real mask becomes no mask.

        Deciding "all real" reads one value back from the device: call it once per inference, not inside a
        captured CUDA graph (pass None there when the caller knows there is no padding).
        """
        if key_valid is None or all_true(key_valid):
            return BlockCausal(blocks)
        return BlockCausal(blocks, mask_bias(key_valid, dtype))


AttentionLayout = BlockCausal | Bool[Tensor, "b q k"]
"""A :class:`BlockCausal` layout (the fast path) or a dense ``[b, q, k]`` visibility mask (any pattern)."""


def attention(
    q: Float[Tensor, "b h q d"],
    k: Float[Tensor, "b kv k d"],
    v: Float[Tensor, "b kv k d"],
    layout: AttentionLayout,
) -> Float[Tensor, "b q hd"]:
    """Scaled dot-product attention with GQA over a block-causal layout or a dense mask (every row sees a key)."""
    gqa = k.shape[1] != q.shape[1]
    if not isinstance(layout, BlockCausal):
        bias = mask_bias(layout, q.dtype)[:, None]
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias, enable_gqa=gqa)
        return out.transpose(1, 2).flatten(2)
    if sum(layout.blocks) != q.shape[2]:
        raise ValueError(f"layout blocks {layout.blocks} do not cover {q.shape[2]} queries")
    outs, start, cached = [], 0, k.shape[2] - q.shape[2]
    for n in layout.blocks:
        end = cached + start + n
        keys = None if layout.key_bias is None else layout.key_bias[:, None, None, :end].to(q.dtype)
        qb = q[:, :, start : start + n]
        outs.append(F.scaled_dot_product_attention(qb, k[:, :, :end], v[:, :, :end], attn_mask=keys, enable_gqa=gqa))
        start += n
    out = outs[0] if len(outs) == 1 else torch.cat(outs, dim=2)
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
    """Final-normed outputs per stream (None where the stream was absent or not asked for)."""

    prefix: Tensor | None
    suffix: Tensor | None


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
        layout: AttentionLayout,
        positions: Int[Tensor, "b q"],
        cache: KVCache | None = None,
        need_output: bool = True,
    ) -> MixtureOutput:
        """Run the present streams through every layer.

        Args:
            prefix, suffix: embedded tokens of each stream; either may be None.
            layout: who sees whom; queries are the present streams in order, keys are the cache's committed
                tokens (if any) then the queries.
            positions: RoPE positions of the query tokens.
            cache: the static K/V cache; this pass writes its K/V at ``cache.length`` (uncommitted).
            need_output: False skips the last layer's attention/MLP and the final norm once its K/V are in
                ``cache``: a pass that only fills the cache (pi0's prefix, the state token) needs no output.
        """
        streams = [(s, x) for s, x in ((self.vlm, prefix), (self.expert, suffix)) if x is not None]
        lengths = [x.shape[1] for _, x in streams]
        xs = [x for _, x in streams]
        tables = rope_tables(positions, self.vlm.cfg.head_dim, self.rope_theta)
        last = self.vlm.cfg.depth - 1
        for i in range(self.vlm.cfg.depth):
            blocks = [cast(GemmaBlock, stack.layers[i]) for stack, _ in streams]
            parts = [blk.qkv(x) for blk, x in zip(blocks, xs, strict=True)]
            q = torch.cat([p[0] for p in parts], dim=2) if len(parts) > 1 else parts[0][0]
            k = torch.cat([p[1] for p in parts], dim=2) if len(parts) > 1 else parts[0][1]
            v = torch.cat([p[2] for p in parts], dim=2) if len(parts) > 1 else parts[0][2]
            q = apply_rope(q, positions, self.rope_theta, tables)
            k = apply_rope(k, positions, self.rope_theta, tables)
            if cache is not None:
                k, v = cache.write(i, k, v)
                if not need_output and i == last:
                    return MixtureOutput(prefix=None, suffix=None)
            out = attention(q, k, v, layout)
            chunks = out.split(lengths, dim=1)
            xs = [blk.finish(x, a) for blk, x, a in zip(blocks, xs, chunks, strict=True)]
        outs = iter([stack.norm(x) for (stack, _), x in zip(streams, xs, strict=True)])
        return MixtureOutput(
            prefix=next(outs) if prefix is not None else None,
            suffix=next(outs) if suffix is not None else None,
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

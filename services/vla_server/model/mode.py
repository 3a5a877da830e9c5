"""Mixture-of-Dexterous-Experts (paper §MoDE): force/tactile tokens, one attention layer, a sparse MoE.

Reading of the residual equation ``v = [W1(Z_f + Z_suffix) ‖ W2(Z_g + Z_suffix)]``:
by linearity ``W1(Z_f + Z_suffix) = W1 Z_f + W1 Z_suffix``. The ``W Z_suffix`` terms are the backbone's
velocity head, i.e. pi0's ``action_out_proj`` (its arm/body/trigger rows play W1's suffix part, its hand rows
W2's), so the model computes

    v = action_out_proj(Z_suffix) + route([W1 Z_f ‖ W2 Z_g])

with W1 → arm + body + trigger dims and W2 → hand dims (``services.common.embodiment`` slices). Z_suffix
feeds MoDE's attention through ``suffix_proj`` where the expert width differs from the VLM width. The
experts' output layers start at zero, so at initialisation Z_f = Z_g = 0 and MoDE-VLA *is* its backbone,
while W1/W2 are random so gradients reach the experts from step one.

Routing is top-1 with static-shape scatter dispatch ``[b, E, C, d]`` (compile/CUDA-graph friendly).
Capacity groups are per sample, so one request's routing never depends on another's; in eval the
capacity is the whole group (no token is dropped) unless ``eval_capacity_factor`` says otherwise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float
from torch import Tensor, nn

from services.common import embodiment as emb
from services.vla_server.model.config import MoDEConfig, ModelConfig
from services.vla_server.model.gemma import RMSNorm, mask_bias

ARM_SIDE_DIMS: tuple[int, ...] = (
    *range(emb.ARM.start, emb.ARM.stop),
    *range(emb.BODY.start, emb.BODY.stop),
    emb.TRIGGER,
)
"""W1's output dims: arm + body + trigger (20)."""
HAND_SIDE_DIMS: tuple[int, ...] = tuple(range(emb.HAND.start, emb.HAND.stop))
"""W2's output dims: both hands (44)."""


def sinusoidal_table(n: int, dim: int, base: float = 10_000.0) -> Float[Tensor, "n dim"]:
    """Transformer sinusoidal encodings for steps h = 1..n: ``[sin(h ω_i) ‖ cos(h ω_i)]``."""
    steps = torch.arange(1, n + 1, dtype=torch.float64)[:, None]
    omega = base ** (-torch.arange(dim // 2, dtype=torch.float64) * 2.0 / dim)
    table = torch.cat([torch.sin(steps * omega), torch.cos(steps * omega)], dim=1)
    return F.pad(table, (0, dim - table.shape[1])).float()


def one_hot(index: Tensor, n: int) -> Tensor:
    """``F.one_hot`` without its host-side range check (keeps routing CUDA-graph capturable)."""
    return (index[..., None] == torch.arange(n, device=index.device)).long()


@dataclass
class RouterStats:
    """What the router did on one call.

    Attributes:
        logits: ``[b, n, E]`` float32 router logits.
        probs: ``[b, n, E]`` softmax of the logits.
        expert: ``[b, n]`` the chosen expert per token (top-1).
        kept: ``[b, n]`` False where the token overflowed its expert's capacity (output 0).
        counts: ``[b, E]`` tokens routed to each expert per sample (before capacity).
    """

    logits: Tensor
    probs: Tensor
    expert: Tensor
    kept: Tensor
    counts: Tensor

    def load_balance_loss(self) -> Tensor:
        """Switch loss ``E · Σ_e f_e P_e`` (f: fraction routed, P: mean prob), 1.0 when perfectly balanced."""
        num_experts = self.probs.shape[-1]
        frac = one_hot(self.expert, num_experts).float().mean(dim=(0, 1))
        prob = self.probs.mean(dim=(0, 1))
        return num_experts * (frac * prob).sum()

    def z_loss(self) -> Tensor:
        """Router z-loss ``mean(logsumexp(logits)²)`` (ST-MoE)."""
        return torch.logsumexp(self.logits, dim=-1).square().mean()


class SparseMoE(nn.Module):
    """Token-level top-1 MoE with E GELU-MLP experts (weights stacked for batched einsum)."""

    def __init__(self, dim: int, cfg: MoDEConfig) -> None:
        super().__init__()
        self.cfg = cfg
        e, m = cfg.num_experts, cfg.expert_mlp_dim
        self.router = nn.Linear(dim, e, bias=False)
        bound_in = 1.0 / math.sqrt(dim)
        self.w_in = nn.Parameter(torch.empty(e, dim, m).uniform_(-bound_in, bound_in))
        self.b_in = nn.Parameter(torch.zeros(e, m))
        self.w_out = nn.Parameter(torch.zeros(e, m, dim))  # zero-init: the MoE starts as the zero map
        self.b_out = nn.Parameter(torch.zeros(e, dim))

    def capacity(self, tokens_per_sample: int) -> int:
        cf = self.cfg.capacity_factor if self.training else self.cfg.eval_capacity_factor
        if cf is None:
            return tokens_per_sample
        return max(1, min(tokens_per_sample, math.ceil(cf * tokens_per_sample / self.cfg.num_experts)))

    def forward(self, x: Float[Tensor, "b n d"]) -> tuple[Float[Tensor, "b n d"], RouterStats]:
        b, n, d = x.shape
        e = self.cfg.num_experts
        cap = self.capacity(n)
        r_in = x
        if self.training and self.cfg.router_jitter > 0:
            eps = self.cfg.router_jitter
            r_in = x * torch.empty_like(x).uniform_(1.0 - eps, 1.0 + eps)
        logits = self.router(r_in).float()
        probs = logits.softmax(dim=-1)
        gate, expert = probs.max(dim=-1)  # top-1
        onehot = one_hot(expert, e)  # b n e
        # position of each token in its expert's queue, in token order, per sample
        slot_in_expert = ((onehot.cumsum(dim=1) - 1) * onehot).sum(-1)
        kept = slot_in_expert < cap
        eager_cpu = x.device.type == "cpu" and not torch.compiler.is_compiling()
        experts = self._loop if eager_cpu else self._dispatch  # compiled: static shapes, no recompiles
        y = experts(x, expert, slot_in_expert, kept, cap) * (gate * kept).to(x.dtype)[..., None]
        stats = RouterStats(logits=logits, probs=probs, expert=expert, kept=kept, counts=onehot.sum(dim=1))
        return y, stats

    def _expert_mlp(self, h: Tensor, e: int | slice) -> Tensor:
        return F.gelu(h @ self.w_in[e] + self.b_in[e], approximate="tanh") @ self.w_out[e] + self.b_out[e]

    def _dispatch(self, x: Tensor, expert: Tensor, slot_in_expert: Tensor, kept: Tensor, cap: int) -> Tensor:
        """Static shapes (GPU, CUDA graphs): scatter tokens into ``[b, E, C, d]``, batched experts, gather."""
        b, n, d = x.shape
        e = self.cfg.num_experts
        slot = torch.where(kept, expert * cap + slot_in_expert, torch.full_like(expert, e * cap))  # e*cap = bin
        index = slot[..., None].expand(b, n, d)
        buf = x.new_zeros(b, e * cap + 1, d).scatter(1, index, x)
        h = buf[:, : e * cap].view(b, e, cap, d)
        h = F.gelu(torch.einsum("becd,edm->becm", h, self.w_in) + self.b_in[:, None], approximate="tanh")
        out = torch.einsum("becm,emd->becd", h, self.w_out) + self.b_out[:, None]
        out = torch.cat([out.reshape(b, e * cap, d), out.new_zeros(b, 1, d)], dim=1)
        return out.gather(1, index)

    def _loop(self, x: Tensor, expert: Tensor, slot_in_expert: Tensor, kept: Tensor, cap: int) -> Tensor:
        """Exact top-1 compute (CPU, where a host sync is free): tokens sorted by expert, one MLP per group."""
        e = self.cfg.num_experts
        flat = x.reshape(-1, x.shape[-1])
        sel = torch.where(kept, expert, e).reshape(-1)  # dropped tokens form group e (output 0)
        order = torch.argsort(sel, stable=True)
        sizes = torch.bincount(sel, minlength=e + 1).tolist()
        groups = flat[order].split(sizes)
        outs = [self._expert_mlp(g, i) if i < e and len(g) else torch.zeros_like(g) for i, g in enumerate(groups)]
        y = torch.empty_like(flat).index_copy_(0, order, torch.cat(outs))
        return y.view_as(x)


@dataclass
class MoDEContext:
    """What MoDE computes once per inference.

    The sensor queries and the prefix/sensor keys do not change across denoising steps, so their part of
    the attention is reduced once to softmax statistics (running max ``m``, sum ``l``, unnormalised output
    ``o``, float32); each step only attends to the H new suffix keys and merges (exact, as in split-K
    "flash decoding").
    """

    tokens: Tensor
    q: Tensor
    m: Tensor
    l: Tensor  # noqa: E741
    o: Tensor


def softmax_parts(q: Tensor, k: Tensor, v: Tensor, bias: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """``(max, sum, unnormalised output)`` of softmax attention of ``q`` over ``k, v`` (float32)."""
    s = torch.matmul(q.float(), k.float().transpose(-1, -2)) * q.shape[-1] ** -0.5
    if bias is not None:
        s = s + bias
    m = s.amax(dim=-1, keepdim=True)
    p = torch.exp(s - m)
    return m, p.sum(dim=-1, keepdim=True), torch.matmul(p, v.float())


class MoDE(nn.Module):
    """Force/tactile tokens → one attention over ``[Z_prefix ‖ Z_suffix ‖ Z̃_f ‖ Z̃_g]`` → MoE → W1/W2."""

    step_pe: Tensor
    perm: Tensor

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        mc = cfg.mode
        d = cfg.vlm.width
        self.horizon = cfg.action_horizon
        self.num_heads, self.head_dim = mc.num_heads, mc.head_dim
        self.force_proj = nn.Linear(cfg.force_dim, d) if cfg.use_force else None  # W_f, b_f
        self.tactile_proj = nn.Linear(cfg.tactile_dim, d) if cfg.use_tactile else None  # W_g, b_g
        self.suffix_proj = nn.Linear(cfg.expert.width, d) if cfg.expert.width != d else nn.Identity()
        self.attn_norm = RMSNorm(d)
        inner = mc.num_heads * mc.head_dim
        self.q_proj = nn.Linear(d, inner, bias=False)
        self.k_proj = nn.Linear(d, inner, bias=False)
        self.v_proj = nn.Linear(d, inner, bias=False)
        self.o_proj = nn.Linear(inner, d, bias=False)
        self.moe_norm = RMSNorm(d)
        self.moe = SparseMoE(d, mc)
        self.arm_head = nn.Linear(d, len(ARM_SIDE_DIMS), bias=False) if cfg.use_force else None  # W1
        self.hand_head = nn.Linear(d, len(HAND_SIDE_DIMS), bias=False) if cfg.use_tactile else None  # W2
        self.make_buffers()

    def make_buffers(self, device: torch.device | str | None = None) -> None:
        """(Re)build the non-persistent tables, e.g. after loading weights onto a meta-built model."""
        self.register_buffer("step_pe", sinusoidal_table(self.horizon, self.cfg.vlm.width), persistent=False)
        # v[..., i] = cat([arm_side, hand_side])[..., perm[i]]
        order = list(ARM_SIDE_DIMS) + list(HAND_SIDE_DIMS)
        perm = torch.tensor([order.index(i) for i in range(self.cfg.action_dim)])
        self.register_buffer("perm", perm, persistent=False)
        if device is not None:
            self.step_pe, self.perm = self.step_pe.to(device), self.perm.to(device)

    @property
    def num_streams(self) -> int:
        return int(self.force_proj is not None) + int(self.tactile_proj is not None)

    def _heads(self, x: Tensor) -> Tensor:
        return x.view(x.shape[0], x.shape[1], self.num_heads, self.head_dim).transpose(1, 2)

    def prepare(
        self,
        z_prefix: Float[Tensor, "b sp d"],
        prefix_mask: Bool[Tensor, "b sp"],
        force: Float[Tensor, "b nf"],
        tactile: Float[Tensor, "b ng"],
    ) -> MoDEContext:
        """Once per inference: prefix K/V and the replicated, step-encoded sensor tokens (and their Q/K/V)."""
        toks = []
        dtype = z_prefix.dtype
        if self.force_proj is not None:
            toks.append(self.force_proj(force.to(dtype))[:, None] + self.step_pe.to(dtype))  # Z̃_f: b H d
        if self.tactile_proj is not None:
            toks.append(self.tactile_proj(tactile.to(dtype))[:, None] + self.step_pe.to(dtype))  # Z̃_g: b H d
        tokens = torch.cat(toks, dim=1)
        hp, ht = self.attn_norm(z_prefix), self.attn_norm(tokens)
        q = self._heads(self.q_proj(ht))
        k = torch.cat([self._heads(self.k_proj(hp)), self._heads(self.k_proj(ht))], dim=2)
        v = torch.cat([self._heads(self.v_proj(hp)), self._heads(self.v_proj(ht))], dim=2)
        key_mask = torch.cat([prefix_mask, prefix_mask.new_ones(tokens.shape[:2])], dim=1)
        bias = mask_bias(key_mask[:, None, None, :], torch.float32)  # every sensor token sees every valid key
        m, l, o = softmax_parts(q, k, v, bias)  # noqa: E741
        return MoDEContext(tokens=tokens, q=q, m=m, l=l, o=o)

    def forward(
        self, ctx: MoDEContext, z_suffix: Float[Tensor, "b h ws"]
    ) -> tuple[Float[Tensor, "b h a"], RouterStats]:
        """Per denoising step: the MoDE velocity correction (zero at init) and the router stats."""
        b, h, _ = z_suffix.shape
        hs = self.attn_norm(self.suffix_proj(z_suffix.to(ctx.tokens.dtype)))
        m2, l2, o2 = softmax_parts(ctx.q, self._heads(self.k_proj(hs)), self._heads(self.v_proj(hs)))
        m = torch.maximum(ctx.m, m2)
        a1, a2 = torch.exp(ctx.m - m), torch.exp(m2 - m)
        a = ((ctx.o * a1 + o2 * a2) / (ctx.l * a1 + l2 * a2)).to(ctx.tokens.dtype)  # softmax over all keys
        x = ctx.tokens + self.o_proj(a.transpose(1, 2).flatten(2))
        z, stats = self.moe(self.moe_norm(x))
        parts, i = [], 0
        for head, width in ((self.arm_head, len(ARM_SIDE_DIMS)), (self.hand_head, len(HAND_SIDE_DIMS))):
            if head is None:
                parts.append(z.new_zeros(b, h, width))
            else:
                parts.append(head(z[:, i * h : (i + 1) * h]))  # Z_f → W1, Z_g → W2
                i += 1
        return torch.cat(parts, dim=-1)[..., self.perm], stats

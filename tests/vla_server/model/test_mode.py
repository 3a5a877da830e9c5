"""MoDE: top-1 scatter routing, capacity, aux losses by hand, sensor tokens."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from services.vla_server.model.config import MoDEConfig
from services.vla_server.model.mode import SparseMoE, sinusoidal_table


def _moe(e=4, d=6, m=5, cf=1.0, seed=0) -> SparseMoE:
    torch.manual_seed(seed)
    moe = SparseMoE(d, MoDEConfig(num_experts=e, expert_mlp_dim=m, capacity_factor=cf, router_jitter=0.0))
    with torch.no_grad():
        moe.w_out.normal_()
        moe.b_out.normal_()
    return moe


def _expert(moe: SparseMoE, e: int, x: torch.Tensor) -> torch.Tensor:
    h = F.gelu(x @ moe.w_in[e] + moe.b_in[e], approximate="tanh")
    return h @ moe.w_out[e] + moe.b_out[e]


def test_exactly_top1_each_token_gets_its_argmax_expert_times_gate():
    moe = _moe().eval()
    x = torch.randn(3, 10, 6)
    y, st = moe(x)
    probs = (x @ moe.router.weight.T).softmax(-1)
    assert torch.equal(st.expert, probs.argmax(-1))
    assert st.kept.all()  # eval: no capacity drop
    for b in range(3):
        for n in range(10):
            e = int(st.expert[b, n])
            torch.testing.assert_close(y[b, n], probs[b, n, e] * _expert(moe, e, x[b, n]))
    assert torch.equal(st.counts, F.one_hot(st.expert, 4).sum(1))
    assert (st.counts.sum(1) == 10).all()


def test_training_capacity_drops_overflow_in_token_order_per_sample():
    moe = _moe(e=4, cf=1.0).train()  # capacity = ceil(1.0 * 8 / 4) = 2 per expert per sample
    assert moe.capacity(8) == 2
    with torch.no_grad():
        moe.router.weight.zero_()
        moe.router.weight[0, 0] = 10.0  # feature 0 large -> expert 0
    x = torch.randn(2, 8, 6).abs() * 0.1
    x[0, :, 0] = 1.0  # every token of sample 0 wants expert 0
    y, st = moe(x)
    assert (st.expert[0] == 0).all()
    assert st.kept[0].tolist() == [True, True] + [False] * 6  # first two in order keep their slot
    assert (y[0, 2:] == 0).all() and (y[0, :2] != 0).any()
    # sample 1 is routed independently of sample 0's overflow
    y1, st1 = moe(x[1:])
    torch.testing.assert_close(y[1:], y1)
    assert torch.equal(st.kept[1:], st1.kept)


def test_eval_never_drops_and_eval_capacity_factor_is_honoured():
    moe = _moe(e=4).eval()
    assert moe.capacity(100) == 100
    capped = SparseMoE(6, MoDEConfig(num_experts=4, expert_mlp_dim=5, eval_capacity_factor=1.0)).eval()
    assert capped.capacity(100) == 25


def test_aux_losses_hand_computed():
    moe = _moe(e=2, d=2).eval()
    with torch.no_grad():
        moe.router.weight.copy_(torch.eye(2))  # logits = x
    x = torch.tensor([[[2.0, 0.0], [0.0, 1.0], [1.0, 0.0], [3.0, 3.0]]])  # argmax: 0, 1, 0, 0 (tie -> 0)
    _, st = moe(x)
    p = [[math.exp(2) / (math.exp(2) + 1), 1 / (math.exp(2) + 1)],
         [1 / (1 + math.e), math.e / (1 + math.e)],
         [math.e / (1 + math.e), 1 / (1 + math.e)],
         [0.5, 0.5]]  # fmt: skip
    frac = [3 / 4, 1 / 4]
    mean_p = [sum(r[e] for r in p) / 4 for e in range(2)]
    lb = 2 * sum(f * q for f, q in zip(frac, mean_p, strict=True))
    lse = [math.log(math.exp(2) + 1), math.log(1 + math.e), math.log(math.e + 1), 3 + math.log(2)]
    z = sum(v * v for v in lse) / 4
    assert st.expert.tolist() == [[0, 1, 0, 0]]
    assert abs(st.load_balance_loss().item() - lb) < 1e-6
    assert abs(st.z_loss().item() - z) < 1e-5
    assert st.counts.tolist() == [[3, 1]]


def test_balanced_router_has_unit_load_balance_loss():
    moe = _moe(e=2, d=2).eval()
    with torch.no_grad():
        moe.router.weight.zero_()  # uniform probs; all argmax -> 0, f = [1, 0], P = [.5, .5]
    _, st = moe(torch.randn(1, 4, 2))
    assert abs(st.load_balance_loss().item() - 1.0) < 1e-6


def test_router_jitter_only_in_training():
    torch.manual_seed(0)
    moe = SparseMoE(6, MoDEConfig(num_experts=4, expert_mlp_dim=5, router_jitter=0.5))
    x = torch.randn(1, 16, 6)
    moe.eval()
    assert torch.equal(moe(x)[1].logits, moe(x)[1].logits)
    moe.train()
    assert not torch.equal(moe(x)[1].logits, moe(x)[1].logits)


def test_zero_initialised_moe_outputs_zero():
    moe = SparseMoE(6, MoDEConfig(num_experts=4, expert_mlp_dim=5))
    y, _ = moe(torch.randn(2, 7, 6))
    assert torch.equal(y, torch.zeros_like(y))


def test_sinusoidal_step_table():
    pe = sinusoidal_table(5, 8)
    h, i = 3, 1  # step 3 (1-based -> row 2), frequency index 1
    omega = 10_000 ** (-2 * i / 8)
    assert abs(pe[h - 1, i].item() - math.sin(h * omega)) < 1e-6
    assert abs(pe[h - 1, 4 + i].item() - math.cos(h * omega)) < 1e-6
    assert len({tuple(r.tolist()) for r in pe}) == 5  # every step distinct


def test_sensor_tokens_are_replicated_with_step_encoding(tiny_model, make_inputs):
    inputs = make_inputs(tiny_model.config)
    ctx = tiny_model.prefill(inputs).mode
    h = tiny_model.config.action_horizon
    z_f = tiny_model.mode.force_proj(inputs.force)
    torch.testing.assert_close(ctx.tokens[:, :h], z_f[:, None] + tiny_model.mode.step_pe)
    z_g = tiny_model.mode.tactile_proj(inputs.tactile)
    torch.testing.assert_close(ctx.tokens[:, h:], z_g[:, None] + tiny_model.mode.step_pe)


def test_dispatch_and_loop_paths_agree():
    """The static-shape scatter path (GPU) and the per-expert loop (CPU) compute the same thing."""
    for train in (False, True):
        moe = _moe(e=4, cf=1.0).train(train)
        x = torch.randn(3, 12, 6)
        _, st = moe(x)
        onehot = F.one_hot(st.expert, 4)
        slot = ((onehot.cumsum(1) - 1) * onehot).sum(-1)
        cap = moe.capacity(12)
        a = moe._dispatch(x, st.expert, slot, st.kept, cap)
        b = moe._loop(x, st.expert, slot, st.kept, cap)
        torch.testing.assert_close(a, b)
        assert (a[~st.kept] == 0).all()


def test_split_attention_equals_full_attention(tiny_model, make_inputs):
    """The once-per-inference softmax statistics merged with the per-step suffix part = plain attention."""
    mode, cfg = tiny_model.mode, tiny_model.config
    inputs = make_inputs(cfg)
    p_emb, p_pad, p_ar = tiny_model.embed_prefix(inputs)
    from services.vla_server.model.gemma import make_attn_mask

    out = tiny_model.backbone(p_emb, None, make_attn_mask(p_pad, p_ar), torch.cumsum(p_pad.long(), 1) - 1)
    ctx = mode.prepare(out.prefix, p_pad, inputs.force, inputs.tactile)
    z = torch.randn(2, cfg.action_horizon, cfg.expert.width)
    got, _ = mode(ctx, z)
    # reference: one SDPA over [Z_prefix || Z_suffix || Z_f || Z_g] keys, sensor-token queries
    hp, hs, ht = mode.attn_norm(out.prefix), mode.attn_norm(mode.suffix_proj(z)), mode.attn_norm(ctx.tokens)
    keys = torch.cat([hp, hs, ht], dim=1)
    mask = torch.cat([p_pad, torch.ones(2, hs.shape[1] + ht.shape[1], dtype=torch.bool)], dim=1)
    a = F.scaled_dot_product_attention(
        mode._heads(mode.q_proj(ht)), mode._heads(mode.k_proj(keys)), mode._heads(mode.v_proj(keys)),
        attn_mask=mask[:, None, None, :],
    ).transpose(1, 2).flatten(2)  # fmt: skip
    x = ctx.tokens + mode.o_proj(a)
    z_moe, _ = mode.moe(mode.moe_norm(x))
    h = cfg.action_horizon
    ref = torch.cat([mode.arm_head(z_moe[:, :h]), mode.hand_head(z_moe[:, h:])], dim=-1)[..., mode.perm]
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)

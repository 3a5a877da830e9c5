"""Gemma pieces and the block-causal mask semantics of [prefix | state | actions]."""

from __future__ import annotations

import dataclasses
import math

import torch

from services.vla_server.model.gemma import RMSNorm, apply_rope, make_attn_mask


def test_rmsnorm_scales_by_one_plus_weight():
    norm = RMSNorm(4)
    with torch.no_grad():
        norm.weight.copy_(torch.tensor([0.0, 1.0, -0.5, 2.0]))
    x = torch.tensor([[1.0, 2.0, 3.0, 4.0]])
    rms = math.sqrt((1 + 4 + 9 + 16) / 4 + 1e-6)
    torch.testing.assert_close(norm(x), x / rms * torch.tensor([1.0, 2.0, 0.5, 3.0]))


def test_rope_by_hand_and_relative():
    x = torch.randn(1, 1, 3, 8)
    pos = torch.tensor([[0, 1, 5]])
    out = apply_rope(x, pos, 10_000.0)
    torch.testing.assert_close(out[:, :, 0], x[:, :, 0])  # position 0 is the identity
    i, p = 1, 5  # frequency index 1 at position 5: angle = 5 / 10000^(2/8)
    ang = p / 10_000 ** (2 * i / 8)
    x1, x2 = x[0, 0, 2, i], x[0, 0, 2, 4 + i]
    assert abs(out[0, 0, 2, i].item() - (x1 * math.cos(ang) - x2 * math.sin(ang)).item()) < 1e-5
    assert abs(out[0, 0, 2, 4 + i].item() - (x2 * math.cos(ang) + x1 * math.sin(ang)).item()) < 1e-5
    q, k = torch.randn(1, 1, 1, 8), torch.randn(1, 1, 1, 8)

    def dot(m: int, n: int) -> float:
        return (apply_rope(q, torch.tensor([[m]]), 1e4) * apply_rope(k, torch.tensor([[n]]), 1e4)).sum().item()

    assert abs(dot(3, 1) - dot(10, 8)) < 1e-4  # depends only on m - n


def test_block_causal_mask_semantics():
    # prefix: 3 tokens (last one padding), state, 2 actions
    pad = torch.tensor([[True, True, False, True, True, True]])
    ar = torch.tensor([[False, False, False, True, True, False]])
    m = make_attn_mask(pad, ar)[0]
    prefix, state, actions = [0, 1], 3, [4, 5]
    for i in prefix:
        assert m[i, prefix].all() and not m[i, [state, *actions]].any()  # prefix never sees the suffix
    assert m[state, prefix].all() and m[state, state] and not m[state, actions].any()  # state: no actions
    for i in actions:
        assert m[i, [*prefix, state, *actions]].all()  # actions see everything valid
    assert not m[[0, 1, 3, 4, 5], 2].any()  # padding is invisible
    assert m[2].tolist() == [False, False, True, False, False, False]  # a padded query sees itself only


def test_positions_are_cumsum_of_valid_tokens():
    pad = torch.tensor([[True, False, True, True]])
    assert (torch.cumsum(pad.long(), 1) - 1).tolist() == [[0, 0, 1, 2]]


def test_prefix_and_state_do_not_depend_on_actions(tiny_model, make_inputs, make_noise):
    cfg = tiny_model.config
    inputs = make_inputs(cfg)
    p_emb, p_pad, p_ar = tiny_model.embed_prefix(inputs)
    outs = []
    for seed in (1, 2):
        s_emb, s_pad, s_ar = tiny_model.embed_suffix(inputs.state, make_noise(cfg, seed=seed), torch.tensor([0.5, 0.5]))
        pad, ar = torch.cat([p_pad, s_pad], 1), torch.cat([p_ar, s_ar], 1)
        out = tiny_model.backbone(p_emb, s_emb, make_attn_mask(pad, ar), torch.cumsum(pad.long(), 1) - 1)
        outs.append(out)
    torch.testing.assert_close(outs[0].prefix, outs[1].prefix, atol=1e-6, rtol=0)
    torch.testing.assert_close(outs[0].suffix[:, 0], outs[1].suffix[:, 0], atol=1e-6, rtol=0)  # state token
    assert not torch.allclose(outs[0].suffix[:, 1:], outs[1].suffix[:, 1:])


def test_prefix_sees_images_and_language_bidirectionally(tiny_model, make_inputs):
    inputs = make_inputs(tiny_model.config)
    p_emb, p_pad, p_ar = tiny_model.embed_prefix(inputs)
    mask = make_attn_mask(p_pad, p_ar)
    pos = torch.cumsum(p_pad.long(), 1) - 1
    base = tiny_model.backbone(p_emb, None, mask, pos).prefix
    tokens = inputs.tokens.clone()
    tokens[:, 1] = (tokens[:, 1] + 1) % tiny_model.config.vocab_size
    e2, _, _ = tiny_model.embed_prefix(dataclasses.replace(inputs, tokens=tokens))
    after = tiny_model.backbone(e2, None, mask, pos).prefix
    assert not torch.allclose(base[:, 0], after[:, 0])  # an image token sees a later language token

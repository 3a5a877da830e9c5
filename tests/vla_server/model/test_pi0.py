"""The model: shapes, cached == uncached, flow-matching math, zero-init, ablations, batching, overfit."""

from __future__ import annotations

import dataclasses
import time

import pytest
import torch
from jaxtyping import TypeCheckError

from services.common import embodiment as emb
from services.vla_server.model import ModeVLA, build_model, get_preset


def test_runtime_shape_checks_are_on(tiny_model, make_inputs):
    """Only the jaxtyping/beartype hook raises TypeCheckError; torch's own shape errors do not count."""
    from services.vla_server.model.gemma import apply_rope
    from services.vla_server.model.pi0 import posemb_sincos

    with pytest.raises(TypeCheckError):
        posemb_sincos(torch.zeros(2, 3), 8, 4e-3, 4.0)  # t must be [b]
    with pytest.raises(TypeCheckError):
        apply_rope(torch.zeros(2, 3, 4), torch.zeros(2, 4, dtype=torch.long), 10_000.0)  # rank 3, not 4
    inputs = make_inputs(tiny_model.config)
    with pytest.raises(TypeCheckError):
        tiny_model.embed_suffix(inputs.state, torch.zeros(2, 5), torch.zeros(2))  # x_t must be b h a
    with pytest.raises(TypeCheckError):
        tiny_model.sample_actions(inputs, noise=torch.zeros(2, 5))  # noise must be b h a


def test_sample_shapes_and_dtype(tiny_model, make_inputs, make_noise):
    cfg = tiny_model.config
    inputs = make_inputs(cfg, b=3)
    actions, counts = tiny_model.sample_actions_with_counts(inputs, noise=make_noise(cfg, b=3))
    assert actions.shape == (3, cfg.action_horizon, emb.ACTION_DIM) and actions.dtype == torch.float32
    assert counts.shape == (3, cfg.mode.num_experts)
    # 10 steps x (H force + H tactile) tokens, each routed to exactly one expert
    assert (counts.sum(1) == 10 * 2 * cfg.action_horizon).all()


def test_cached_sampling_equals_uncached(tiny_model, make_inputs, make_noise):
    cfg = tiny_model.config
    inputs, noise = make_inputs(cfg), make_noise(cfg)
    cached = tiny_model.sample_actions(inputs, noise=noise, num_steps=10)
    uncached = tiny_model.sample_actions(inputs, noise=noise, num_steps=10, use_cache=False)
    assert (cached - uncached).abs().max().item() < 1e-5


def test_denoise_step_equals_joint_forward(tiny_model, make_inputs, make_noise):
    cfg = tiny_model.config
    inputs, x = make_inputs(cfg), make_noise(cfg)
    t = torch.tensor([0.7, 0.2])
    with torch.no_grad():
        v_joint, _ = tiny_model.forward_velocity(inputs, x, t)
        v_cached, _ = tiny_model.denoise_step(inputs, tiny_model.prefill(inputs), x, t)
    torch.testing.assert_close(v_cached, v_joint, atol=1e-5, rtol=0)


def test_batched_equals_single(tiny_model, make_inputs, make_noise):
    cfg = tiny_model.config
    inputs, noise = make_inputs(cfg, b=3), make_noise(cfg, b=3)
    batched, counts = tiny_model.sample_actions_with_counts(inputs, noise=noise)
    for i in range(3):
        single, c = tiny_model.sample_actions_with_counts(inputs[i], noise=noise[i : i + 1])
        torch.testing.assert_close(batched[i : i + 1], single, atol=1e-5, rtol=0)
        assert torch.equal(counts[i : i + 1], c)


def test_flow_matching_target_by_hand(tiny_model, make_inputs, make_noise):
    cfg = tiny_model.config
    inputs = make_inputs(cfg)
    x0, eps = make_noise(cfg, seed=5), make_noise(cfg, seed=6)
    t = torch.tensor([0.25, 0.9])
    loss, metrics = tiny_model.compute_loss(inputs, x0, noise=eps, time=t)
    x_t = torch.stack([0.25 * eps[0] + 0.75 * x0[0], 0.9 * eps[1] + 0.1 * x0[1]])
    v, _ = tiny_model.forward_velocity(inputs, x_t, t)
    by_hand = ((v - (eps - x0)) ** 2).mean()
    torch.testing.assert_close(metrics["fm_loss"], by_hand.detach())
    mc = cfg.mode
    total = by_hand + mc.load_balance_weight * metrics["lb_loss"] + mc.z_loss_weight * metrics["z_loss"]
    torch.testing.assert_close(loss.detach(), total.detach())


def test_time_distribution(tiny_model):
    torch.manual_seed(0)
    t = tiny_model.sample_time(200_000, "cpu")
    assert t.min() >= 0.001 and t.max() <= 1.0
    u = (t - 0.001) / 0.999  # ~ Beta(1.5, 1): CDF x^1.5, mean 0.6
    assert abs(u.mean().item() - 0.6) < 0.005
    for x in (0.1, 0.3, 0.5, 0.8):
        assert abs((u <= x).float().mean().item() - x**1.5) < 0.005


def test_zero_init_equals_backbone(make_inputs, make_noise):
    torch.manual_seed(0)
    model = build_model("tiny").eval()  # fresh init: expert outputs are zero
    backbone = ModeVLA(dataclasses.replace(model.config, no_force=True, no_tactile=True)).eval()
    missing = backbone.load_state_dict(model.state_dict(), strict=False)
    assert not missing.missing_keys and all(k.startswith("mode.") for k in missing.unexpected_keys)
    cfg = model.config
    inputs, noise = make_inputs(cfg), make_noise(cfg)
    assert torch.equal(model.sample_actions(inputs, noise=noise), backbone.sample_actions(inputs, noise=noise))


def _grad_wrt(model, inputs, noise, name):
    x = getattr(inputs, name).clone().requires_grad_(True)
    inp = dataclasses.replace(inputs, **{name: x})
    v, _ = model.forward_velocity(inp, noise, torch.tensor([0.5, 0.5]))
    v.square().sum().backward()
    return x.grad


@pytest.mark.parametrize("flag,removed,kept", [("no_force", "force", "tactile"), ("no_tactile", "tactile", "force")])
def test_ablation_removes_exactly_its_input(flag, removed, kept, make_inputs, make_noise, randomize_mode):
    torch.manual_seed(0)
    model = randomize_mode(build_model("tiny", **{flag: True})).eval()
    cfg = model.config
    inputs, noise = make_inputs(cfg), make_noise(cfg)
    a = model.sample_actions(inputs, noise=noise)
    changed = dataclasses.replace(inputs, **{removed: getattr(inputs, removed) * 10 + 3})
    assert torch.equal(a, model.sample_actions(changed, noise=noise))
    assert _grad_wrt(model, inputs, noise, kept).abs().sum() > 0  # the other path is still live
    assert not any(removed[:5] in k for k in model.state_dict())  # no W_f / W_g weights either


def test_full_model_uses_both_sensors(tiny_model, make_inputs, make_noise):
    inputs, noise = make_inputs(tiny_model.config), make_noise(tiny_model.config)
    for name in ("force", "tactile"):
        assert _grad_wrt(tiny_model, inputs, noise, name).abs().sum() > 0


def test_routing_output_dims(tiny_model, make_inputs):
    """Force corrections reach only arm/body/trigger dims, tactile only the hands (W1 / W2)."""
    inputs = make_inputs(tiny_model.config)
    ctx = tiny_model.prefill(inputs).mode
    z = torch.randn(2, tiny_model.config.action_horizon, tiny_model.config.expert.width)
    corr, _ = tiny_model.mode(ctx, z)
    no_f = dataclasses.replace(tiny_model.config, no_force=True)
    m2 = ModeVLA(no_f).eval()
    m2.load_state_dict(tiny_model.state_dict(), strict=False)
    corr2, _ = m2.mode(m2.prefill(inputs).mode, z)
    assert corr2[..., emb.ARM].abs().sum() == 0 and corr2[..., emb.BODY].abs().sum() == 0
    assert corr2[..., emb.TRIGGER].abs().sum() == 0 and corr2[..., emb.HAND].abs().sum() > 0
    assert corr[..., emb.ARM].abs().sum() > 0


def test_hand_mask_drops_hand_targets(tiny_model, make_inputs, make_noise):
    cfg = tiny_model.config
    inputs, x0, eps = make_inputs(cfg), make_noise(cfg, seed=3), make_noise(cfg, seed=4)
    t = torch.tensor([0.5, 0.5])
    mask = torch.ones(2, emb.ACTION_DIM)
    mask[0, emb.LEFT_HAND] = 0  # sample 0: the left hand was IMCopilot's
    other = x0.clone()
    other[0, :, emb.LEFT_HAND] += 5.0
    l1 = tiny_model.compute_loss(inputs, x0, mask, noise=eps, time=t)[1]["fm_loss"]
    l2 = tiny_model.compute_loss(inputs, other, mask, noise=eps - 5.0 * (other != x0), time=t)[1]["fm_loss"]
    torch.testing.assert_close(l1, l2)  # x_t unchanged on masked dims, and their target is ignored
    l3 = tiny_model.compute_loss(inputs, x0, mask[:, None].expand(2, cfg.action_horizon, -1), noise=eps, time=t)
    torch.testing.assert_close(l1, l3[1]["fm_loss"])


def test_no_copilot_ignores_trigger_and_hand_mask(make_inputs, make_noise):
    torch.manual_seed(0)
    model = build_model("tiny", no_copilot=True).eval()
    cfg = model.config
    inputs, x0, eps = make_inputs(cfg), make_noise(cfg, seed=3), make_noise(cfg, seed=4)
    t = torch.tensor([0.5, 0.5])
    base = model.compute_loss(inputs, x0, noise=eps, time=t)[1]["fm_loss"]
    x1 = x0.clone()
    x1[..., emb.TRIGGER] = 1.0
    e1 = eps.clone()
    e1[..., emb.TRIGGER] -= x1[..., emb.TRIGGER] - x0[..., emb.TRIGGER]  # t = 0.5: same x_t, new target
    torch.testing.assert_close(base, model.compute_loss(inputs, x1, noise=e1, time=t)[1]["fm_loss"])
    hand_mask = torch.zeros(2, emb.ACTION_DIM)
    torch.testing.assert_close(base, model.compute_loss(inputs, x0, hand_mask, noise=eps, time=t)[1]["fm_loss"])
    assert (model.sample_actions(inputs, noise=make_noise(cfg))[..., emb.TRIGGER] == 0).all()


def test_masked_views_and_padding_are_invisible(tiny_model, make_inputs, make_noise):
    cfg = tiny_model.config
    inputs, noise = make_inputs(cfg), make_noise(cfg)
    masks = inputs.image_masks.clone()
    masks[:, 1] = False
    a = tiny_model.sample_actions(dataclasses.replace(inputs, image_masks=masks), noise=noise)
    images = inputs.images.clone()
    images[:, 1] = torch.randn_like(images[:, 1])
    tokens = torch.where(inputs.token_mask, inputs.tokens, torch.randint_like(inputs.tokens, cfg.vocab_size))
    b = tiny_model.sample_actions(
        dataclasses.replace(inputs, image_masks=masks, images=images, tokens=tokens), noise=noise
    )
    torch.testing.assert_close(a, b, atol=1e-6, rtol=0)


def test_tiny_is_fast(tiny_model, make_inputs, make_noise):
    cfg = tiny_model.config
    inputs, noise = make_inputs(cfg, b=1), make_noise(cfg, b=1)
    tiny_model.sample_actions(inputs, noise=noise)  # warm-up
    t0 = time.perf_counter()
    with torch.no_grad():
        tiny_model.forward_velocity(inputs, noise, torch.tensor([0.5]))
    tiny_model.sample_actions(inputs, noise=noise, num_steps=10)
    assert time.perf_counter() - t0 < 1.0


def test_tiny_overfits_fixed_batch(make_inputs):
    """The classic sanity check: a fixed batch of 8 (observations, actions, noise and t all fixed) is learned.

    H is shortened to 10 and the images to one 32² view so the 2-layer tiny model memorises the batch in
    ~300 steps within seconds; MoE aux losses stay on.
    """
    torch.manual_seed(0)
    base = get_preset("tiny")
    vision = dataclasses.replace(base.vision, image_size=32)
    model = build_model(base, action_horizon=10, num_views=1, vision=vision).train()
    cfg = model.config
    inputs = make_inputs(cfg, b=8, seed=11)
    g = torch.Generator().manual_seed(12)
    x0 = torch.rand(8, cfg.action_horizon, cfg.action_dim, generator=g) * 2 - 1
    eps = torch.randn(x0.shape, generator=g)
    t = model.sample_time(8, "cpu")
    steps = 300
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    losses = []
    for _ in range(steps):
        loss, metrics = model.compute_loss(inputs, x0, noise=eps, time=t)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        losses.append(metrics["fm_loss"].item())
    assert sum(losses[-20:]) / 20 < 0.05, losses[-20:]

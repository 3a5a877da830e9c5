"""Peer check against LeRobot's PI0 (marked ``peer``; runs only in its own environment).

Setup (LeRobot 0.6 needs Python 3.12 and torch < 2.12):

    python3.12 -m venv /tmp/peer && /tmp/peer/bin/pip install "torch<2.12" "lerobot[pi]==0.6.1" jaxtyping
    /tmp/peer/bin/python -m pytest -m peer tests/peer/test_lerobot_pi0.py -s -p no:cacheprovider
    /tmp/peer/bin/python tests/peer/test_lerobot_pi0.py            # same check, prints JSON figures

LeRobot's PI0 is built with random weights and no download: the tokenizer is bypassed (random token ids)
and the Gemma/SigLIP sizes are shrunk (VLM 256 wide, expert 128, depth 2, SigLIP 128 wide, depth 2,
8 heads). Its state dict is exported in the published layout (``model.`` prefix), loaded through our
importer, and both sample a chunk from the same noise: max |Δ| ≤ 1e-4 in fp32 (MoDE starts at zero, so
the full MoDE-VLA must agree too). Both are timed on the same config with one thread, in process CPU time;
the budget (ours ≤ 0.5× LeRobot) is checked on our backbone-only model, the same network as LeRobot's.
"""

from __future__ import annotations

import json
import statistics
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

pytestmark = pytest.mark.peer

VLM = dict(width=256, depth=2, mlp_dim=512, num_heads=8, num_kv_heads=1, head_dim=32)
EXPERT = dict(width=128, depth=2, mlp_dim=256, num_heads=8, num_kv_heads=1, head_dim=32)
VISION = dict(hidden_size=128, num_hidden_layers=2, num_attention_heads=8, intermediate_size=256, projection_dim=256)
STATE_W, ACTION_W, H, L, VIEWS = 64, 64, 50, 48, 3


def build_lerobot():
    """LeRobot's PI0Pytorch at the shrunk size (sizes patched where LeRobot hard-codes them)."""
    import torch
    from lerobot.policies.pi0 import modeling_pi0 as lm
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from transformers import SiglipVisionConfig

    lm.get_gemma_config = lambda v: lm.GemmaConfig(**(VLM if v == "gemma_2b" else EXPERT))
    cfg = PI0Config(max_state_dim=STATE_W, max_action_dim=ACTION_W, chunk_size=H, n_action_steps=H, dtype="float32")
    torch.manual_seed(0)
    original = SiglipVisionConfig.__setattr__

    def pinned(self, key, value):  # LeRobot sets 1152 / 4304 / 2048 while building: keep the shrunk sizes
        original(self, key, VISION.get(key, value))

    SiglipVisionConfig.__setattr__ = pinned  # type: ignore[method-assign]
    try:
        model = lm.PI0Pytorch(cfg).eval()
    finally:
        SiglipVisionConfig.__setattr__ = original  # type: ignore[method-assign]
    return model


def our_config():
    from services.vla_server.model.config import GemmaConfig, MoDEConfig, ModelConfig, VisionConfig

    return ModelConfig(
        name="peer",
        vision=VisionConfig(width=128, depth=2, mlp_dim=256, num_heads=8, patch_size=14, image_size=224),
        vlm=GemmaConfig(**VLM),
        expert=GemmaConfig(**EXPERT),
        mode=MoDEConfig(num_experts=8, expert_mlp_dim=256, num_heads=8, head_dim=32),
        vocab_size=257_152,
        max_token_len=L,
        num_views=VIEWS,
        action_horizon=H,
    )


def _time(fn, iters=5):
    """Median process CPU seconds per call (one thread; robust to a busy machine)."""
    fn()
    ts = []
    for _ in range(iters):
        t0 = time.process_time()
        fn()
        ts.append(time.process_time() - t0)
    return statistics.median(ts)


def run_peer(iters: int = 5) -> dict:
    import dataclasses

    import torch

    from services.vla_server.model import ModelInputs
    from services.vla_server.model.lerobot_import import import_lerobot_pi0
    from services.vla_server.model.pi0 import ModeVLA

    torch.set_num_threads(1)
    theirs = build_lerobot()
    published = {f"model.{k}": v.detach().clone() for k, v in theirs.state_dict().items()}
    cfg = our_config()
    ours, report = import_lerobot_pi0(published, cfg)
    ours.eval()
    backbone = ModeVLA(dataclasses.replace(cfg, no_force=True, no_tactile=True)).eval()
    backbone.load_state_dict(ours.state_dict(), strict=False)

    g = torch.Generator().manual_seed(1)
    b = 1
    images = torch.rand(b, VIEWS, 3, 224, 224, generator=g) * 2 - 1
    tokens = torch.randint(0, 257_152, (b, L), generator=g)
    token_mask = torch.zeros(b, L, dtype=torch.bool)
    token_mask[:, :20] = True
    state = torch.randn(b, 63, generator=g)
    noise = torch.randn(b, H, 64, generator=g)
    inputs = ModelInputs(
        images=images, image_masks=torch.ones(b, VIEWS, dtype=torch.bool), tokens=tokens, token_mask=token_mask,
        state=state, force=torch.randn(b, 14, generator=g), tactile=torch.randn(b, 60, generator=g),
    )  # fmt: skip
    state_pad = torch.cat([state, torch.zeros(b, STATE_W - 63)], dim=1)

    def lerobot_sample():
        with torch.no_grad():
            return theirs.sample_actions(
                [images[:, i] for i in range(VIEWS)], [torch.ones(b, dtype=torch.bool)] * VIEWS,
                tokens, token_mask, state_pad, noise=noise.clone(), num_steps=10,
            )  # fmt: skip

    a_theirs = lerobot_sample()[:, :, :64]
    a_ours = ours.sample_actions(inputs, noise=noise, num_steps=10)
    res = {
        "max_abs_diff": (a_ours - a_theirs).abs().max().item(),
        "lerobot_s_per_chunk": _time(lerobot_sample, iters),
        "ours_s_per_chunk": _time(lambda: ours.sample_actions(inputs, noise=noise), iters),
        "ours_backbone_s_per_chunk": _time(lambda: backbone.sample_actions(inputs, noise=noise), iters),
        "mapped": report.mapped,
        "ignored": report.ignored,
        "padding": report.padding,
    }
    res["ratio_ours_over_lerobot"] = res["ours_s_per_chunk"] / res["lerobot_s_per_chunk"]
    res["ratio_backbone_over_lerobot"] = res["ours_backbone_s_per_chunk"] / res["lerobot_s_per_chunk"]
    return res


def test_lerobot_pi0_agrees_and_is_faster():
    pytest.importorskip("lerobot")
    res = run_peer()
    print(json.dumps(res, indent=2))
    assert res["max_abs_diff"] <= 1e-4
    assert res["ratio_backbone_over_lerobot"] <= 0.5  # same network as LeRobot's (MoDE adds its own work)


if __name__ == "__main__":
    print(json.dumps(run_peer(), indent=2))

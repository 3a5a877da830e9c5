"""Tokenizers and preprocessing from services.common.types.Observation."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.common import embodiment as emb
from services.common.errors import ValidationError
from services.common.types import Observation
from services.vla_server.model import ByteTokenizer, ModelInputs, get_preset, make_tokenizer
from services.vla_server.model.observation import preprocess_image


def _obs(prompt="pick up the apple", cams=emb.VLA_CAMERAS, hw=(224, 224), seed=0) -> Observation:
    rng = np.random.default_rng(seed)
    return Observation(
        images={c: rng.integers(0, 256, (*hw, 3), dtype=np.uint8) for c in cams},
        prompt=prompt,
        state=rng.normal(size=emb.STATE_DIM),
        force=rng.normal(size=emb.FORCE_DIM),
        tactile=rng.normal(size=emb.TACTILE_DIM),
    )


def test_byte_tokenizer_pads_truncates_and_masks():
    tok = ByteTokenizer(max_len=8)
    ids, mask = tok(["ab", "a_very long prompt"])
    assert ids.shape == mask.shape == (2, 8) and ids.dtype == torch.int64
    assert ids[0].tolist() == [1, 3 + ord("a"), 3 + ord("b"), 3 + ord("\n"), 0, 0, 0, 0]
    assert mask[0].tolist() == [True] * 4 + [False] * 4
    assert mask[1].all() and ids[1, 2].item() == 3 + ord(" ")  # underscores become spaces, then truncation


def test_empty_prompt_is_rejected():
    with pytest.raises(ValidationError, match="prompt"):
        ByteTokenizer(8)(["   "])


def test_make_tokenizer_checks_vocab():
    assert isinstance(make_tokenizer(get_preset("tiny")), ByteTokenizer)


def test_from_observations_layout_and_missing_camera():
    cfg = get_preset("tiny")
    tok = make_tokenizer(cfg)
    obs = [_obs(), _obs(cams=("head_left", "wrist_right"), seed=1)]
    x = ModelInputs.from_observations(obs, tok, cfg)
    s = cfg.vision.image_size
    assert x.images.shape == (2, 3, 3, s, s) and x.images.min() >= -1 and x.images.max() <= 1
    assert x.image_masks.tolist() == [[True, True, True], [True, False, True]]
    assert (x.images[1, 1] == -1).all()
    torch.testing.assert_close(x.state[0], torch.tensor(obs[0].state))
    assert x.tokens.shape == (2, cfg.max_token_len)


def test_resize_policy_keeps_aspect_and_pads_black():
    frame = np.full((100, 200, 3), 255, np.uint8)
    img = preprocess_image(frame, 32)
    assert img.shape == (3, 32, 32)
    assert (img[:, 0] == -1).all() and (img[:, -1] == -1).all()  # padded rows (top/bottom) are black
    torch.testing.assert_close(img[:, 16], torch.ones(3, 32))  # the content band is white
    exact = np.random.default_rng(0).integers(0, 256, (32, 32, 3), dtype=np.uint8)
    torch.testing.assert_close(preprocess_image(exact, 32), torch.from_numpy(exact).permute(2, 0, 1) / 127.5 - 1)


def test_inputs_reject_wrong_shapes():
    cfg = get_preset("tiny")
    x = ModelInputs.from_observations([_obs()], make_tokenizer(cfg), cfg)
    import dataclasses

    with pytest.raises(Exception, match="(?i)state|shape|type"):
        dataclasses.replace(x, state=torch.zeros(1, 62))


def test_end_to_end_from_observations(tiny_model):
    cfg = tiny_model.config
    x = ModelInputs.from_observations([_obs(), _obs(seed=3)], make_tokenizer(cfg), cfg)
    a = tiny_model.sample_actions(x, noise=torch.zeros(2, cfg.action_horizon, 64))
    assert a.shape == (2, cfg.action_horizon, 64) and torch.isfinite(a).all()

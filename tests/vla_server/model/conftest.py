"""Shared factories for the MoDE-VLA tests; runtime shape checks (jaxtyping + beartype) are on here."""

from __future__ import annotations

import sys

import pytest
import torch
from jaxtyping import install_import_hook

torch.set_num_threads(1)

# Runtime shape checking of every annotated function/dataclass in the model package.
_already = "services.vla_server.model" in sys.modules
with install_import_hook("services.vla_server.model", "beartype.beartype"):
    import services.vla_server.model  # noqa: F401
    from services.vla_server.model import ModelConfig, ModelInputs, ModeVLA, build_model, get_preset

RUNTIME_CHECKED = not _already
"""True when the model package was first imported under the hook above, so its annotations are checked."""
if not RUNTIME_CHECKED:  # imported earlier (a plugin or another conftest): the shape checks would be silently off
    raise RuntimeError(
        "services.vla_server.model was imported before tests/vla_server/model/conftest.py installed the "
        "jaxtyping/beartype import hook, so runtime shape checks are off; import it lazily elsewhere"
    )


def make_inputs(cfg: ModelConfig, b: int = 2, seed: int = 0) -> ModelInputs:
    g = torch.Generator().manual_seed(seed)
    s, nv, lt = cfg.vision.image_size, cfg.num_views, cfg.max_token_len
    token_mask = torch.zeros(b, lt, dtype=torch.bool)
    for i in range(b):
        token_mask[i, : max(2, lt - 3 * i)] = True  # different prompt lengths per sample
    return ModelInputs(
        images=torch.rand(b, nv, 3, s, s, generator=g) * 2 - 1,
        image_masks=torch.ones(b, nv, dtype=torch.bool),
        tokens=torch.randint(0, cfg.vocab_size, (b, lt), generator=g) * token_mask,
        token_mask=token_mask,
        state=torch.randn(b, cfg.state_dim, generator=g),
        force=torch.randn(b, cfg.force_dim, generator=g),
        tactile=torch.randn(b, cfg.tactile_dim, generator=g),
    )


def make_noise(cfg: ModelConfig, b: int = 2, seed: int = 1) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, cfg.action_horizon, cfg.action_dim, generator=g)


def randomize_mode(model: ModeVLA, seed: int = 0) -> ModeVLA:
    """Give the zero-initialised expert output layers random values so MoDE actually contributes."""
    if model.mode is not None:
        g = torch.Generator().manual_seed(seed)
        with torch.no_grad():
            model.mode.moe.w_out.copy_(torch.randn(model.mode.moe.w_out.shape, generator=g) * 0.2)
            model.mode.moe.b_out.copy_(torch.randn(model.mode.moe.b_out.shape, generator=g) * 0.2)
    return model


@pytest.fixture
def tiny_cfg() -> ModelConfig:
    return get_preset("tiny")


@pytest.fixture
def tiny_model() -> ModeVLA:
    torch.manual_seed(0)
    return randomize_mode(build_model("tiny")).eval()


@pytest.fixture(name="make_inputs")
def _make_inputs_fixture():
    return make_inputs


@pytest.fixture(name="make_noise")
def _make_noise_fixture():
    return make_noise


@pytest.fixture(name="randomize_mode")
def _randomize_mode_fixture():
    return randomize_mode

"""The MoDE-VLA training recipe: ablations, the learning-rate schedule, augmentation, per-sample noise, the loss.

Augmentation (training only): colour jitter (openpi's), a random shift of each view by up to a few pixels
(DrQ's pad-and-crop), and Gaussian noise on the normalised state. The last two keep a small model on few
demonstrations from reading the scene off the exact pixels and the exact reset pose of each episode.

Randomness that touches a sample (flow noise ε, time t, the augmentations) comes from a generator seeded by
``(seed, step, sample index)``, so a batch's loss does not depend on how it is split across processes
(2 ranks × b equal 1 rank × 2b) nor on where a run was resumed.

The loss is the model's: flow matching on all 64 action dims (the trigger ``c`` is dim 63 of the flow
target, in [-1, 1] units), weighted by the loss mask (``ModeVLA.loss_weights``: the copilot's hand while
``c > 0.5``; under ``no_copilot`` the trigger is dropped and the hands are always imitated), plus the MoE
load-balancing and router z losses at the config's weights. The masked mean is normalised by the weight
summed over the *global* batch, so under DDP the averaged gradient is the one-process gradient.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor, nn

from services.common.names import lookup
from services.vla_server.training.lerobot_data import Sample

VAL_STEP = 2**31 - 1
"""The step seeding validation noise: fixed, so validation losses compare across a run."""


@dataclass(frozen=True)
class Ablation:
    """An ablation is model-config overrides (the flags of ``ModelConfig``)."""

    name: str
    overrides: dict[str, bool] = field(default_factory=dict)
    summary: str = ""


ABLATIONS: dict[str, Ablation] = {
    a.name: a
    for a in (
        Ablation("none", {}, "the full MoDE-VLA"),
        Ablation("no_force", {"no_force": True}, "no force tokens, no arm-side correction"),
        Ablation("no_tactile", {"no_tactile": True}, "no tactile tokens, no hand-side correction"),
        Ablation("no_copilot", {"no_copilot": True}, "the trigger is not learned; hands imitated everywhere"),
        Ablation("pi0", {"no_force": True, "no_tactile": True}, "the backbone alone: no MoDE pathway"),
    )
}


def get_ablation(name: str) -> Ablation:
    """The named ablation; a typo gets the closest names."""
    return lookup(ABLATIONS, name, "ablation")


@dataclass(frozen=True)
class Schedule:
    """Linear warm-up to ``peak_lr`` over ``warmup_steps``, then cosine decay to ``peak_lr·min_ratio`` at ``total``."""

    peak_lr: float
    warmup_steps: int
    total_steps: int
    min_ratio: float = 0.1

    def factor(self, step: int) -> float:
        """The lr multiplier of optimizer step ``step`` (0-based): ``(step+1)/warmup`` while warming up."""
        if step < self.warmup_steps:
            return (step + 1) / self.warmup_steps
        span = max(1, self.total_steps - self.warmup_steps)
        progress = min(1.0, (step - self.warmup_steps) / span)
        return self.min_ratio + (1.0 - self.min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))

    def lr(self, step: int) -> float:
        return self.peak_lr * self.factor(step)


def sample_rng(seed: int, step: int, index: int) -> np.random.Generator:
    return np.random.default_rng([seed, step, index])


def color_jitter(
    images: Float[Tensor, "v 3 s s"], rng: np.random.Generator, strength: tuple[float, float, float]
) -> Float[Tensor, "v 3 s s"]:
    """Brightness, contrast and saturation factors ``U(1-s, 1+s)`` per view on [0, 1] images (openpi's ranges)."""
    b, c, s = (torch.from_numpy(rng.uniform(1 - x, 1 + x, len(images))).float()[:, None, None, None] for x in strength)
    gray = (0.299 * images[:, 0] + 0.587 * images[:, 1] + 0.114 * images[:, 2])[:, None]
    x = (images * b).clamp(0, 1)
    x = ((x - gray.mean(dim=(2, 3), keepdim=True)) * c + gray.mean(dim=(2, 3), keepdim=True)).clamp(0, 1)
    gray = (0.299 * x[:, 0] + 0.587 * x[:, 1] + 0.114 * x[:, 2])[:, None]
    return (gray + (x - gray) * s).clamp(0, 1)


JITTER = (0.3, 0.4, 0.5)
"""Brightness, contrast, saturation strengths (openpi's ColorJitter)."""


def random_shift(images: Float[Tensor, "v c s s"], rng: np.random.Generator, pad: int) -> Float[Tensor, "v c s s"]:
    """Each view translated by its own integer ``(dy, dx)`` in ``[-pad, pad]``, edges replicated (DrQ)."""
    if pad <= 0:
        return images
    s = images.shape[-1]
    padded = nn.functional.pad(images, (pad, pad, pad, pad), mode="replicate")
    dy, dx = rng.integers(0, 2 * pad + 1, size=(2, len(images)))
    return torch.stack([padded[i, :, y : y + s, x : x + s] for i, (y, x) in enumerate(zip(dy, dx, strict=True))])


@dataclass(frozen=True)
class Augment:
    """What :func:`collate` does to a training sample (validation: ``Augment.none()``).

    Attributes:
        jitter: openpi's colour jitter.
        shift_px: each view shifted by up to this many pixels.
        state_noise: std of Gaussian noise added to the normalised state: one value, or one per dim (the
            trainer gives ``--state-noise`` in the state's own units divided by each dim's std).
    """

    jitter: bool = True
    shift_px: int = 0
    state_noise: float | np.ndarray = 0.0

    @classmethod
    def none(cls) -> Augment:
        return cls(jitter=False)


@dataclass(frozen=True)
class Batch:
    """A collated batch: model inputs, the target chunk (normalised), its mask, and the flow noise and time."""

    inputs: Any  # ModelInputs
    actions: Float[Tensor, "b h a"]
    mask: Float[Tensor, "b h a"]
    noise: Float[Tensor, "b h a"]
    time: Float[Tensor, " b"]

    def to(self, device: torch.device | str) -> Batch:
        return Batch(
            *(self.inputs.to(device), *(t.to(device) for t in (self.actions, self.mask, self.noise, self.time)))
        )


def collate(samples: Sequence[Sample], cfg: Any, seed: int, step: int, augment: Augment | bool) -> Batch:
    """Stack samples; draw each one's ε, t (``Beta(α, β)·scale + offset``) and augmentation from its own generator.

    ``augment``: an :class:`Augment`, or a bool for colour jitter alone.
    """
    from services.vla_server.model.observation import ModelInputs

    aug = augment if isinstance(augment, Augment) else Augment(jitter=bool(augment))
    images, noise, time, states = [], [], [], []
    for s in samples:
        rng = sample_rng(seed, step, s.index)
        noise.append(torch.from_numpy(rng.standard_normal(tuple(s.actions.shape), dtype=np.float32)))
        time.append(rng.beta(cfg.time_beta_alpha, cfg.time_beta_beta) * cfg.time_scale + cfg.time_offset)
        x = s.images.float() / 255.0
        x = color_jitter(x, rng, JITTER) if aug.jitter else x
        images.append(random_shift(x, rng, aug.shift_px) * 2.0 - 1.0)
        state = s.state
        if np.any(np.asarray(aug.state_noise) > 0):
            eps = torch.from_numpy(rng.standard_normal(tuple(state.shape), dtype=np.float32))
            state = state + torch.as_tensor(aug.state_noise, dtype=torch.float32) * eps
        states.append(state)
    inputs = ModelInputs(
        images=torch.stack(images),
        image_masks=torch.ones(len(samples), len(images[0]), dtype=torch.bool),
        tokens=torch.stack([s.tokens for s in samples]),
        token_mask=torch.stack([s.token_mask for s in samples]),
        state=torch.stack(states),
        force=torch.stack([s.force for s in samples]),
        tactile=torch.stack([s.tactile for s in samples]),
    )
    stack = lambda name: torch.stack([getattr(s, name) for s in samples])  # noqa: E731
    return Batch(inputs, stack("actions"), stack("loss_mask"), torch.stack(noise), torch.tensor(time).float())


class FlowLoss(nn.Module):
    """``ModeVLA.compute_loss`` with the masked mean over a given total weight (the module DDP wraps)."""

    def __init__(self, model: nn.Module, all_mean: Callable[[Tensor], Tensor] | None = None) -> None:
        super().__init__()
        self.model = model
        self.all_mean = all_mean or (lambda x: x)

    def weight_sum(self, batch: Batch) -> Tensor:
        return self.model.loss_weights(batch.actions, batch.mask).sum()  # type: ignore[operator]

    def forward(self, batch: Batch, weight_total: Tensor) -> tuple[Tensor, dict[str, Tensor]]:
        """Loss whose gradient, averaged over ranks, is the gradient of the global-batch loss."""
        model, t, eps, x0 = self.model, batch.time, batch.noise, batch.actions
        x_t = t[:, None, None] * eps + (1.0 - t[:, None, None]) * x0
        v, stats = model.forward_velocity(batch.inputs, x_t, t)  # type: ignore[operator]
        w = model.loss_weights(x0, batch.mask)  # type: ignore[operator]
        fm = ((v.float() - (eps - x0)).square() * w).sum() / weight_total.clamp_min(1.0)
        metrics = {"fm_loss": fm.detach()}
        loss = fm
        if stats is not None:
            mc = model.config.mode  # type: ignore[union-attr]
            lb, z = self.load_balance(stats), stats.z_loss()
            loss = loss + mc.load_balance_weight * lb + mc.z_loss_weight * z
            metrics |= {"lb_loss": lb.detach(), "z_loss": z.detach()}
        metrics["loss"] = loss.detach()
        return loss, metrics

    def load_balance(self, stats: Any) -> Tensor:
        """Switch ``E · Σ_e f_e P_e`` with the routed fractions ``f`` of the global batch (all ranks).

        ``f`` carries no gradient, so the rank-mean of ``E · Σ f_global · P_rank`` has the gradient of the
        global-batch loss; in one process this is ``RouterStats.load_balance_loss``.
        """
        e = stats.probs.shape[-1]
        frac = (stats.expert[..., None] == torch.arange(e, device=stats.expert.device)).float().mean(dim=(0, 1))
        return e * (self.all_mean(frac) * stats.probs.mean(dim=(0, 1))).sum()

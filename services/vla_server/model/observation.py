"""Batched model inputs and the preprocessing from :class:`services.common.types.Observation`.

Resize policy (explicit, as openpi's ``resize_with_pad``): a frame already at the preset's square size
passes untouched; any other frame is resized with its aspect ratio kept (bilinear, antialiased) and
padded, centred, with black. Pixels then map from [0, 255] to [-1, 1]. A camera the observation lacks
becomes an all -1 image with its mask False, so it is invisible to attention.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields, replace

import numpy as np
import torch
import torch.nn.functional as F
from jaxtyping import Bool, Float, Int
from torch import Tensor

from services.common import embodiment as emb
from services.common.errors import ValidationError
from services.common.types import Observation
from services.vla_server.model.config import ModelConfig
from services.vla_server.model.tokenizer import Tokenizer, encode_batch


@dataclass(frozen=True)
class ModelInputs:
    """One batch in embodiment layout.

    Attributes:
        images: ``[b, v, 3, S, S]`` float in [-1, 1], views in ``emb.VLA_CAMERAS`` order.
        image_masks: ``[b, v]`` True where the view is real.
        tokens: ``[b, l]`` int64 prompt tokens.
        token_mask: ``[b, l]`` True on real tokens.
        state: ``[b, 63]``; force: ``[b, 14]``; tactile: ``[b, 60]``.
    """

    images: Float[Tensor, "b v 3 s s"]
    image_masks: Bool[Tensor, "b v"]
    tokens: Int[Tensor, "b l"]
    token_mask: Bool[Tensor, "b l"]
    state: Float[Tensor, "b 63"]
    force: Float[Tensor, "b 14"]
    tactile: Float[Tensor, "b 60"]

    def __post_init__(self) -> None:
        b = self.state.shape[0]
        expect = {
            "images": (b, self.images.shape[1], 3, self.images.shape[3], self.images.shape[3]),
            "image_masks": (b, self.images.shape[1]),
            "tokens": (b, self.tokens.shape[1]),
            "token_mask": (b, self.tokens.shape[1]),
            "state": (b, emb.STATE_DIM),
            "force": (b, emb.FORCE_DIM),
            "tactile": (b, emb.TACTILE_DIM),
        }
        for name, shape in expect.items():
            got = tuple(getattr(self, name).shape)
            if got != shape:
                raise ValidationError(name, f"expected shape {list(shape)}, got {list(got)}")
        if self.image_masks.dtype != torch.bool or self.token_mask.dtype != torch.bool:
            raise ValidationError("masks", "image_masks and token_mask must be bool")

    @property
    def batch_size(self) -> int:
        return int(self.state.shape[0])

    def to(self, device: torch.device | str) -> ModelInputs:
        return replace(self, **{f.name: getattr(self, f.name).to(device) for f in fields(self)})

    def __getitem__(self, idx: int | slice) -> ModelInputs:
        """A sub-batch (an int keeps the batch axis)."""
        sl = slice(idx, idx + 1) if isinstance(idx, int) else idx
        return replace(self, **{f.name: getattr(self, f.name)[sl] for f in fields(self)})

    def trim_padding(self) -> ModelInputs:
        """Without the token columns that are padding in every row: the same model output, a shorter prefix.

        Prompts are padded to the model's token budget; a batch of short prompts (a robot's one instruction,
        say) then has no padded key left, so attention needs no mask and may use SDPA's flash kernel. Reads
        the mask back from the device once (a sync): call it before a captured CUDA graph, not inside.
        """
        if self.token_mask.device.type == "meta":  # no values to read (FLOP counting)
            return self
        keep = int(self.token_mask.any(dim=0).nonzero().max().item()) + 1 if bool(self.token_mask.any()) else 0
        if keep == self.token_mask.shape[1] or keep == 0:
            return self
        return replace(self, tokens=self.tokens[:, :keep], token_mask=self.token_mask[:, :keep])

    @staticmethod
    def cat(batches: Sequence[ModelInputs]) -> ModelInputs:
        """Concatenate batches along the batch axis (how a server batches requests)."""
        return ModelInputs(**{f.name: torch.cat([getattr(x, f.name) for x in batches]) for f in fields(ModelInputs)})

    @classmethod
    def from_observations(
        cls,
        observations: Sequence[Observation],
        tokenizer: Tokenizer,
        cfg: ModelConfig,
        device: torch.device | str = "cpu",
    ) -> ModelInputs:
        """Preprocess robot observations: cameras, prompt tokens, state/force/tactile."""
        if not observations:
            raise ValidationError("observations", "empty batch")
        size = cfg.vision.image_size
        cams = emb.VLA_CAMERAS[: cfg.num_views]
        images = torch.full((len(observations), len(cams), 3, size, size), -1.0)
        masks = torch.zeros(len(observations), len(cams), dtype=torch.bool)
        for i, obs in enumerate(observations):
            for j, cam in enumerate(cams):
                frame = obs.images.get(cam)
                if frame is not None:
                    images[i, j] = preprocess_image(frame, size)
                    masks[i, j] = True
        tokens, token_mask = encode_batch(tokenizer, [o.prompt for o in observations])

        def stack(name: str) -> Tensor:
            return torch.from_numpy(np.stack([np.asarray(getattr(o, name), np.float32) for o in observations]))

        return cls(
            images=images, image_masks=masks, tokens=tokens, token_mask=token_mask,
            state=stack("state"), force=stack("force"), tactile=stack("tactile"),
        ).to(device)  # fmt: skip


def preprocess_image(frame: np.ndarray, size: int) -> Float[Tensor, "3 s s"]:
    """``[H, W, 3]`` uint8 → ``[3, size, size]`` float in [-1, 1] (resize with pad when not square-sized)."""
    frame = np.ascontiguousarray(frame)
    if not frame.flags.writeable:  # a zero-copy view of received bytes; torch wants memory it may write
        frame = frame.copy()
    x = torch.from_numpy(frame).permute(2, 0, 1).float() / 255.0
    h, w = x.shape[1:]
    if (h, w) != (size, size):
        scale = min(size / h, size / w)
        nh, nw = max(1, round(h * scale)), max(1, round(w * scale))
        x = F.interpolate(x[None], size=(nh, nw), mode="bilinear", antialias=True, align_corners=False)[0]
        top, left = (size - nh) // 2, (size - nw) // 2
        x = F.pad(x, (left, size - nw - left, top, size - nh - top), value=0.0)
    return x.clamp(0.0, 1.0) * 2.0 - 1.0

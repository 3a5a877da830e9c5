"""SigLIP ViT (So400m/14 in the paper preset): patch 14, learned position embeddings, no pooling head.

Each image becomes ``(image_size / patch)²`` tokens, projected to the VLM width by PaliGemma's
``multi_modal_projector`` (here ``proj``). Image tokens enter the VLM unscaled (openpi); only
language embeddings get the √width factor.
"""

from __future__ import annotations

import torch.nn.functional as F
from jaxtyping import Float
from torch import Tensor, nn

from services.vla_server.model.config import VisionConfig


class SiglipBlock(nn.Module):
    """Pre-LayerNorm ViT block: multi-head attention (with biases) and a tanh-GELU MLP."""

    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.num_heads = cfg.num_heads
        w = cfg.width
        self.norm1 = nn.LayerNorm(w, eps=1e-6)
        self.q_proj = nn.Linear(w, w)
        self.k_proj = nn.Linear(w, w)
        self.v_proj = nn.Linear(w, w)
        self.o_proj = nn.Linear(w, w)
        self.norm2 = nn.LayerNorm(w, eps=1e-6)
        self.fc1 = nn.Linear(w, cfg.mlp_dim)
        self.fc2 = nn.Linear(cfg.mlp_dim, w)

    def forward(self, x: Float[Tensor, "n p w"]) -> Float[Tensor, "n p w"]:
        n, p, w = x.shape
        h = self.norm1(x)
        q, k, v = (m(h).view(n, p, self.num_heads, -1).transpose(1, 2) for m in (self.q_proj, self.k_proj, self.v_proj))
        a = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(n, p, w)
        x = x + self.o_proj(a)
        return x + self.fc2(F.gelu(self.fc1(self.norm2(x)), approximate="tanh"))


class SiglipVision(nn.Module):
    """Images ``[n, 3, S, S]`` in [-1, 1] → tokens ``[n, patches, out_dim]``."""

    def __init__(self, cfg: VisionConfig, out_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.patch_embed = nn.Conv2d(3, cfg.width, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.pos_embed = nn.Embedding(cfg.num_patches, cfg.width)
        self.layers = nn.ModuleList([SiglipBlock(cfg) for _ in range(cfg.depth)])
        self.norm = nn.LayerNorm(cfg.width, eps=1e-6)
        self.proj = nn.Linear(cfg.width, out_dim)

    def forward(self, images: Float[Tensor, "n 3 s s"]) -> Float[Tensor, "n p d"]:
        x = self.patch_embed(images.to(self.patch_embed.weight.dtype)).flatten(2).transpose(1, 2)
        x = x + self.pos_embed.weight[None]
        for layer in self.layers:
            x = layer(x)
        return self.proj(self.norm(x))

"""Patch embeddings of the aggregator: a plain conv embed, or a DINOv2 ViT with register tokens.

Both keep the official parameter names (``proj``; DINOv2's ``cls_token``, ``pos_embed``, ``register_tokens``,
``mask_token``, ``patch_embed.proj``, ``blocks.i.*``, ``norm``) so that StreamVGGT / VGGT checkpoints load by
name. The ViT is our own implementation of DINOv2's forward: nothing is downloaded, no torch.hub.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from .layers import Block

# name -> (width, depth, heads); only the variant VGGT/StreamVGGT ship is offered by the config.
DINOV2_VARIANTS = {"dinov2_vitl14_reg": (1024, 24, 16)}


class PatchEmbed(nn.Module):
    """Conv patch embed: (N, 3, H, W) -> (N, (H/p)(W/p), C). H and W must be multiples of the patch size."""

    def __init__(self, patch_size: int, embed_dim: int, in_chans: int = 3):
        super().__init__()
        self.patch_size = patch_size
        self.proj = nn.Conv2d(in_chans, embed_dim, kernel_size=patch_size, stride=patch_size)

    def forward(self, x: Tensor) -> Tensor:
        H, W = x.shape[-2:]
        if H % self.patch_size or W % self.patch_size:
            raise ValueError(f"image size {H}x{W} is not a multiple of the patch size {self.patch_size}")
        return self.proj(x).flatten(2).transpose(1, 2)


class DinoV2(nn.Module):
    """DINOv2 ViT with registers; returns the final-norm patch tokens (N, (H/p)(W/p), C).

    ``pos_embed`` (1, 1 + g*g, C) is learnt on a g x g grid for ``img_size``; other grids get it bicubically
    resampled (antialiased), like VGGT's configuration of DINOv2 (no interpolation offset).
    LayerScale starts at 1.0 and LayerNorms use eps 1e-6, as VGGT builds it.
    ``grad_checkpointing``: recompute each block in backward while the ViT trains (StreamVGGT's
    ``use_checkpoint``); a frozen ViT builds no graph, so it has nothing to recompute.
    """

    def __init__(self, img_size: int = 518, patch_size: int = 14, embed_dim: int = 1024, depth: int = 24,
                 num_heads: int = 16, mlp_ratio: float = 4.0, num_register_tokens: int = 4,
                 init_values: float = 1.0, grad_checkpointing: bool = False):
        super().__init__()
        self.patch_size = patch_size
        self.grad_checkpointing = grad_checkpointing
        self.num_register_tokens = num_register_tokens
        grid = img_size // patch_size
        self.patch_embed = PatchEmbed(patch_size, embed_dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, embed_dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, grid * grid + 1, embed_dim))
        self.register_tokens = nn.Parameter(torch.zeros(1, num_register_tokens, embed_dim)) \
            if num_register_tokens else None
        self.mask_token = nn.Parameter(torch.zeros(1, embed_dim), requires_grad=False)  # unused; kept for loading
        self.blocks = nn.ModuleList([Block(embed_dim, num_heads, mlp_ratio, init_values=init_values, norm_eps=1e-6)
                                     for _ in range(depth)])
        self.norm = nn.LayerNorm(embed_dim, eps=1e-6)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        nn.init.normal_(self.cls_token, std=1e-6)
        if self.register_tokens is not None:
            nn.init.normal_(self.register_tokens, std=1e-6)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                nn.init.zeros_(m.bias)

    def _pos_embed(self, h: int, w: int, dtype) -> Tensor:
        n = self.pos_embed.shape[1] - 1
        g = int(math.isqrt(n))
        if (h, w) == (g, g):
            return self.pos_embed.to(dtype)
        cls_pos = self.pos_embed[:, :1].float()
        patch = self.pos_embed[:, 1:].float().reshape(1, g, g, -1).permute(0, 3, 1, 2)
        patch = F.interpolate(patch, size=(h, w), mode="bicubic", antialias=True)
        patch = patch.permute(0, 2, 3, 1).reshape(1, h * w, -1)
        return torch.cat([cls_pos, patch], dim=1).to(dtype)

    def forward(self, x: Tensor) -> Tensor:
        N, _, H, W = x.shape
        h, w = H // self.patch_size, W // self.patch_size
        t = self.patch_embed(x)
        t = torch.cat([self.cls_token.expand(N, -1, -1), t], dim=1) + self._pos_embed(h, w, t.dtype)
        if self.register_tokens is not None:
            t = torch.cat([t[:, :1], self.register_tokens.expand(N, -1, -1), t[:, 1:]], dim=1)
        recompute = self.grad_checkpointing and self.training and torch.is_grad_enabled() and \
            any(p.requires_grad for p in self.blocks.parameters())
        for blk in self.blocks:
            t = checkpoint(blk, t, use_reentrant=False) if recompute else blk(t)
        return self.norm(t)[:, 1 + self.num_register_tokens:]


def build_patch_embed(kind: str, img_size: int, patch_size: int, embed_dim: int, num_register_tokens: int,
                      grad_checkpointing: bool = False):
    """"conv" -> PatchEmbed; "dinov2_vitl14_reg" -> DinoV2 ViT-L/14 with ``num_register_tokens`` registers
    (``grad_checkpointing``: see DinoV2)."""
    if kind == "conv":
        return PatchEmbed(patch_size, embed_dim)
    if kind in DINOV2_VARIANTS:
        width, depth, heads = DINOV2_VARIANTS[kind]
        return DinoV2(img_size=img_size, patch_size=patch_size, embed_dim=width, depth=depth, num_heads=heads,
                      num_register_tokens=num_register_tokens, grad_checkpointing=grad_checkpointing)
    raise ValueError(f"unknown patch_embed {kind!r}")

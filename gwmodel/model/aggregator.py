"""EgoStreamVGGT aggregator: alternating frame / block-causal global attention over a video (VGGT layout).

Tokens per frame: [camera (1), registers (R), patches (h*w)], so ``patch_start_idx = 1 + R``. Camera and
register tokens come in two learnt variants: index 0 for the stream's first frame, index 1 for every later frame
(that is how the model knows which frame is first; there is no temporal position encoding). 2-D RoPE rotates
patches at (row + 1, col + 1) and special tokens at (0, 0).

Global attention is block-causal over frames (a frame sees itself and earlier frames, optionally only the last
``window_frames``). The same code serves the batch forward and streaming: streaming passes the cached keys and
values of earlier frames (taken after qk-norm and RoPE) and gets the new frames' keys/values back.
"""

from __future__ import annotations

from typing import List, Optional, Sequence, Tuple

import torch
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from .layers import Block, RotaryPositionEmbedding2D, frame_mask, patch_positions
from .patch_embed import build_patch_embed

# VGGT's ImageNet normalisation constants ("_RESNET" in the official code).
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class Aggregator(nn.Module):
    """Args follow VGGT's ``Aggregator`` (``grad_checkpointing``: the frame/global blocks;
    ``patch_embed_checkpointing``: a DINOv2 patch embed's blocks while it trains); ``keep_layers`` lists the rounds whose outputs callers need (others are
    returned as None to save memory); ``window_frames`` bounds the causal global attention."""

    def __init__(self, img_size=518, patch_size=14, embed_dim=1024, depth=24, num_heads=16, mlp_ratio=4.0,
                 num_register_tokens=4, patch_embed="dinov2_vitl14_reg", qk_norm=True, rope_freq=100.0,
                 init_values=0.01, keep_layers: Optional[Sequence[int]] = None, window_frames: Optional[int] = None,
                 grad_checkpointing: bool = False, patch_embed_checkpointing: bool = False):
        super().__init__()
        self.patch_embed = build_patch_embed(patch_embed, img_size, patch_size, embed_dim, num_register_tokens,
                                             grad_checkpointing=patch_embed_checkpointing)
        self.rope = RotaryPositionEmbedding2D(rope_freq) if rope_freq > 0 else None
        kw = dict(num_heads=num_heads, mlp_ratio=mlp_ratio, init_values=init_values, qk_norm=qk_norm, rope=self.rope)
        self.frame_blocks = nn.ModuleList([Block(embed_dim, **kw) for _ in range(depth)])
        self.global_blocks = nn.ModuleList([Block(embed_dim, **kw) for _ in range(depth)])
        self.camera_token = nn.Parameter(torch.randn(1, 2, 1, embed_dim) * 1e-6)
        self.register_token = nn.Parameter(torch.randn(1, 2, num_register_tokens, embed_dim) * 1e-6)
        self.depth = depth
        self.patch_size = patch_size
        self.embed_dim = embed_dim
        self.patch_start_idx = 1 + num_register_tokens
        self.keep_layers = set(range(depth)) if keep_layers is None else set(keep_layers)
        self.window_frames = window_frames
        self.grad_checkpointing = grad_checkpointing
        self.register_buffer("_resnet_mean", torch.tensor(IMAGENET_MEAN).reshape(1, 1, 3, 1, 1), persistent=False)
        self.register_buffer("_resnet_std", torch.tensor(IMAGENET_STD).reshape(1, 1, 3, 1, 1), persistent=False)

    def _special_tokens(self, B: int, frames: Tensor) -> Tensor:
        """(B*S, 1 + R, C): camera + register tokens, first-frame variant where the absolute frame index is 0."""
        variant = (frames > 0).long()  # (S,)
        cam = self.camera_token[0, variant]  # (S, 1, C)
        reg = self.register_token[0, variant]  # (S, R, C)
        tok = torch.cat([cam, reg], dim=1)
        return tok[None].expand(B, -1, -1, -1).reshape(B * len(frames), *tok.shape[1:])

    def _run(self, block, *args, **kwargs):
        if self.grad_checkpointing and self.training and torch.is_grad_enabled():
            return checkpoint(block, *args, use_reentrant=False, **kwargs)
        return block(*args, **kwargs)

    def forward(self, images: Tensor, past: Optional[Tuple[Tensor, List[Tuple[Tensor, Tensor]]]] = None,
                frame_offset: int = 0, return_kv: bool = False, window="module"):
        """images: (B, S, 3, H, W) float RGB in [0, 1], H and W multiples of the patch size.

        past: (key_frames (N,) long absolute indices of cached frames, per-global-block (k, v) each
        (B, heads, N*P, head_dim)) from earlier calls; frame_offset: absolute index of images[:, 0];
        window: sliding window in frames for this call (default: the module's ``window_frames``).
        Returns (layers, patch_start_idx[, new_kv]): ``layers[i]`` is round i's concat(frame, global) tokens
        (B, S, P, 2C) or None when not in ``keep_layers``; new_kv the new frames' per-block (k, v).
        """
        B, S, C_in, H, W = images.shape
        if C_in != 3:
            raise ValueError(f"expected 3 image channels, got {C_in}")
        x = (images - self._resnet_mean) / self._resnet_std
        patches = self.patch_embed(x.reshape(B * S, 3, H, W))
        frames = torch.arange(frame_offset, frame_offset + S, device=images.device)
        tokens = torch.cat([self._special_tokens(B, frames).to(patches.dtype), patches], dim=1)
        P, C = tokens.shape[1], tokens.shape[2]
        pos = None
        if self.rope is not None:
            pos = patch_positions(B * S, H // self.patch_size, W // self.patch_size, self.patch_start_idx,
                                  images.device)
        pos_global = None if pos is None else pos.reshape(B, S * P, 2)

        key_frames = frames if past is None else torch.cat([past[0].to(frames.device), frames])
        fmask = frame_mask(frames, key_frames, self.window_frames if window == "module" else window)
        # A mask that allows everything is dropped: SDPA then picks its fastest kernel.
        mask = None if bool(fmask.all()) else fmask.repeat_interleave(P, 0).repeat_interleave(P, 1)

        layers: List[Optional[Tensor]] = []
        new_kv = []
        for i in range(self.depth):
            tokens = self._run(self.frame_blocks[i], tokens.reshape(B * S, P, C), pos=pos)
            frame_out = tokens.reshape(B, S, P, C)
            past_kv = None if past is None else past[1][i]
            tokens, kv = self._run(self.global_blocks[i], tokens.reshape(B, S * P, C), pos=pos_global,
                                   attn_mask=mask, past_kv=past_kv, return_kv=True)
            if return_kv:
                new_kv.append(kv)
            layers.append(torch.cat([frame_out, tokens.reshape(B, S, P, C)], dim=-1)
                          if i in self.keep_layers else None)
        if return_kv:
            return layers, self.patch_start_idx, new_kv
        return layers, self.patch_start_idx

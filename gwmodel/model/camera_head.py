"""Camera head: each frame's 9-D pose encoding, refined iteratively (VGGT ``CameraHead`` layout and names).

Here the encoding is EgoStreamVGGT's **relative** pose T_cam_t <- cam_{t-1} in VGGT's absT_quaR_FoV layout:
translation (3), quaternion XYZW (4), fov_h, fov_w (radians); frame 0's target is the identity encoding.

Per refinement iteration: the last round's camera tokens (2C wide, LayerNormed) are modulated DiT-style by
adaLN (shift, scale, gate) from an embedding of the detached previous estimate (a learnt empty pose at the first
iteration), run through a trunk of blocks under the same block-causal frame mask as the aggregator, and an MLP
adds a 9-D delta to the estimate. Activations: translation and quaternion linear, FoV ReLU.

Streaming keeps one key/value cache per (iteration, trunk block): frame t at iteration i sees exactly the keys
it would see in the causal batch forward. (StreamVGGT appends to one cache per block at every iteration, so
later iterations attend to earlier iterations' tokens - a train/inference mismatch we do not repeat.)
"""

from __future__ import annotations

from typing import List, Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .layers import Block, Mlp, frame_mask


class CameraHead(nn.Module):
    def __init__(self, dim_in: int = 2048, trunk_depth: int = 4, num_heads: int = 16, mlp_ratio: float = 4.0,
                 init_values: float = 0.01, num_iterations: int = 4, window_frames: Optional[int] = None):
        super().__init__()
        self.target_dim = 9
        self.trunk_depth = trunk_depth
        self.num_iterations = num_iterations
        self.window_frames = window_frames
        self.trunk = nn.Sequential(*[Block(dim_in, num_heads, mlp_ratio, init_values=init_values)
                                     for _ in range(trunk_depth)])
        self.token_norm = nn.LayerNorm(dim_in)
        self.trunk_norm = nn.LayerNorm(dim_in)
        self.empty_pose_tokens = nn.Parameter(torch.zeros(1, 1, self.target_dim))
        self.embed_pose = nn.Linear(self.target_dim, dim_in)
        self.poseLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim_in, 3 * dim_in))
        self.adaln_norm = nn.LayerNorm(dim_in, elementwise_affine=False, eps=1e-6)
        self.pose_branch = Mlp(dim_in, dim_in // 2, self.target_dim)

    @staticmethod
    def activate(enc: Tensor) -> Tensor:
        """Translation and quaternion linear, FoV through ReLU (positive angles)."""
        return torch.cat([enc[..., :7], F.relu(enc[..., 7:])], dim=-1)

    def forward(self, layers: List[Optional[Tensor]], frame_offset: int = 0, past: Optional[dict] = None,
                return_kv: bool = False, window="module"):
        """layers: aggregator outputs (the last entry (B, S, P, 2C) is used).

        past: {"key_frames": (N,) long, "kv": [iteration][block] (k, v) each (B, heads, N, head_dim)}.
        Returns the list over iterations of activated encodings (B, S, 9) [, new kv [iteration][block]].
        """
        tokens = self.token_norm(layers[-1][:, :, 0])
        B, S, C = tokens.shape
        frames = torch.arange(frame_offset, frame_offset + S, device=tokens.device)
        key_frames = frames if past is None else torch.cat([past["key_frames"].to(frames.device), frames])
        fmask = frame_mask(frames, key_frames, self.window_frames if window == "module" else window)
        mask = None if bool(fmask.all()) else fmask

        pred = None
        out, new_kv = [], []
        for it in range(self.num_iterations):
            cond = self.empty_pose_tokens.expand(B, S, -1) if pred is None else pred.detach()
            shift, scale, gate = self.poseLN_modulation(self.embed_pose(cond)).chunk(3, dim=-1)
            x = gate * (self.adaln_norm(tokens) * (1 + scale) + shift) + tokens
            kv_it = []
            for j, blk in enumerate(self.trunk):
                x, kv = blk(x, attn_mask=mask, past_kv=None if past is None else past["kv"][it][j], return_kv=True)
                kv_it.append(kv)
            new_kv.append(kv_it)
            delta = self.pose_branch(self.trunk_norm(x))
            pred = delta if pred is None else pred + delta
            out.append(self.activate(pred))
        return (out, new_kv) if return_kv else out

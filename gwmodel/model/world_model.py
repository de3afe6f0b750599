"""Geometry world model (GeoWorldAD §3.2) and the ego-status MLP it shares with the planner.

Latent future tokens Q_fut (K chunks x M tokens x d) plus a learnt per-chunk temporal embedding go through one
stage per selected backbone layer l: cross-attention to [G_t^l (the current frame's tokens of layer l, projected
from 2C to d); E_ego], then self-attention across chunks that is causal over chunks (chunk k sees chunks <= k).

Future geometry tokens Ĝ_{t+k}^l = CrossAttn(G_t^l, Q_fut^k) (queries: G_t^l's patch tokens at width 2C; context:
chunk k's refined latents), as a residual block (attention + FFN) on G_t^l, one decoder per layer. The model's
depth head decodes them into future depth maps with its weights detached (see GeoWorldAD.forward).
"""

from __future__ import annotations

from typing import List

import torch
from torch import Tensor, nn

from .layers import Block, CrossAttention, Mlp, QueryBlock


class EgoEncoder(nn.Module):
    """Ego status -> ``n_tokens`` embeddings of width ``dim``.

    Input: ego_status (B, 10) [vx, vy, ax, ay, steer, yaw_rate, cmd_l, cmd_s, cmd_r, cmd_u] and its validity
    mask (B, 10); unknown (or non-finite) entries are zeroed and the mask is fed alongside, so "unknown" is
    distinguishable from 0.
    """

    def __init__(self, dim: int, n_tokens: int = 1, hidden: int = 256, n_status: int = 10):
        super().__init__()
        self.n_tokens, self.dim, self.n_status = n_tokens, dim, n_status
        self.mlp = Mlp(2 * n_status, hidden, n_tokens * dim)

    def forward(self, status: Tensor, valid: Tensor) -> Tensor:
        status = status.float()
        valid = valid.bool() & torch.isfinite(status)
        x = torch.cat([torch.where(valid, status, torch.zeros_like(status)), valid.float()], dim=-1)
        return self.mlp(x).reshape(status.shape[0], self.n_tokens, self.dim)


class FutureDecoder(nn.Module):
    """Ĝ = G + CrossAttn(norm G, norm Q^k); Ĝ = Ĝ + FFN(norm Ĝ). G: (N, P, geo_dim); Q^k: (N, M, dim).

    Both branches' output projections start at zero, so an untrained world model predicts "the scene stays
    as it is" (Ĝ = G) and learns the change; future depth then improves with the present depth from the start.
    """

    def __init__(self, geo_dim: int, dim: int, num_heads: int, mlp_ratio: float):
        super().__init__()
        self.norm_q = nn.LayerNorm(geo_dim)
        self.norm_ctx = nn.LayerNorm(dim)
        self.cross_attn = CrossAttention(geo_dim, dim, num_heads)
        self.norm_mlp = nn.LayerNorm(geo_dim)
        self.mlp = Mlp(geo_dim, max(1, int(geo_dim * mlp_ratio)))
        for lin in (self.cross_attn.proj, self.mlp.fc2):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, geo: Tensor, latents: Tensor) -> Tensor:
        x = geo + self.cross_attn(self.norm_q(geo), self.norm_ctx(latents))
        return x + self.mlp(self.norm_mlp(x))


class GeometryWorldModel(nn.Module):
    def __init__(self, geo_dim: int, dim: int, num_chunks: int = 4, num_latents: int = 64, num_heads: int = 16,
                 mlp_ratio: float = 4.0, decoder_num_heads: int = 16, decoder_mlp_ratio: float = 2.0,
                 num_stages: int = 4):
        super().__init__()
        self.K, self.M, self.dim = num_chunks, num_latents, dim
        # unit-variance embeddings so that chunks (future horizons) and latents are distinct from the start
        self.latents = nn.Parameter(torch.randn(num_chunks, num_latents, dim))
        self.chunk_embed = nn.Parameter(torch.randn(num_chunks, 1, dim))
        self.geo_proj = nn.ModuleList([nn.Sequential(nn.LayerNorm(geo_dim), nn.Linear(geo_dim, dim))
                                       for _ in range(num_stages)])
        self.aggregate = nn.ModuleList([QueryBlock(dim, dim, num_heads, mlp_ratio, self_attn=False)
                                        for _ in range(num_stages)])
        self.causal = nn.ModuleList([Block(dim, num_heads, mlp_ratio) for _ in range(num_stages)])
        self.decoders = nn.ModuleList([FutureDecoder(geo_dim, dim, decoder_num_heads, decoder_mlp_ratio)
                                       for _ in range(num_stages)])
        chunk = torch.arange(num_chunks).repeat_interleave(num_latents)
        self.register_buffer("_chunk_mask", chunk[None, :] <= chunk[:, None], persistent=False)

    def forward(self, geo_layers: List[Tensor], ego: Tensor, patch_start_idx: int):
        """geo_layers: per selected layer the current frame's tokens (B, P, geo_dim); ego: (B, E, dim).

        Returns (q_fut (B, K, M, dim), future layer tokens: per layer (B, K, P_patch, geo_dim))."""
        B = ego.shape[0]
        q = (self.latents + self.chunk_embed).reshape(1, self.K * self.M, self.dim).expand(B, -1, -1)
        for l, g in enumerate(geo_layers):
            ctx = torch.cat([self.geo_proj[l](g), ego], dim=1)
            q = self.aggregate[l](q, ctx)
            q = self.causal[l](q, attn_mask=self._chunk_mask)
        q_fut = q.reshape(B, self.K, self.M, self.dim)
        lat = q_fut.reshape(B * self.K, self.M, self.dim)
        futures = []
        for l, g in enumerate(geo_layers):
            patches = g[:, patch_start_idx:]
            rep = patches[:, None].expand(-1, self.K, -1, -1).reshape(B * self.K, *patches.shape[1:])
            futures.append(self.decoders[l](rep, lat).reshape(B, self.K, *patches.shape[1:]))
        return q_fut, futures

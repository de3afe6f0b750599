"""Geometry-oriented action model (GeoWorldAD §3.3): iterative trajectory refinement and a proposal scorer.

Trajectory queries Q_traj (R proposals x T_p waypoints x d) pass through one present-geometry stage per selected
backbone layer (self-attention among all R*T_p queries, cross-attention to [G_t^l projected to d; E_ego], FFN),
then - in GeoWorldAD - one future stage attending to the latent future tokens Q_fut. Every residual branch of the
future stage starts at exactly zero, so at initialisation GeoWorldAD plans exactly like GeoAD.

After every stage one shared MLP decodes each query into (x, y, theta) in the current ego frame (FLU, metres,
NAVSIM convention), theta = pi * tanh(.); x and y come out in the heads' geometry unit (heads.geometry_scale)
and are returned in metres. The scorer mean-pools each final proposal over its waypoints and maps it
to one logit; with ``score_reads_trajectory`` it first adds a linear embedding of that proposal's own decoded
waypoints (detached, in the decoder's output unit), so that it can judge a proposal by its geometry rather than
by which query slot it came from (docs/training.md, "The scorer").
"""

from __future__ import annotations

import math
from typing import List, Optional

import torch
from torch import Tensor, nn

from .layers import Mlp, QueryBlock


class ActionModel(nn.Module):
    def __init__(self, geo_dim: int, dim: int, num_proposals: int = 64, num_waypoints: int = 8, num_heads: int = 16,
                 mlp_ratio: float = 4.0, num_stages: int = 4, future_stage: bool = True, xy_unit: float = 1.0,
                 score_reads_trajectory: bool = False):
        super().__init__()
        self.xy_unit = xy_unit  # metres per decoder output unit (1 / heads.geometry_scale)
        self.R, self.T, self.dim = num_proposals, num_waypoints, dim
        # unit-variance queries (DETR-style embeddings): waypoints and proposals must differ from the start, or
        # the shared decoder maps all T_p waypoints of a proposal to nearly the same point for many steps
        self.queries = nn.Parameter(torch.randn(num_proposals, num_waypoints, dim))
        self.geo_proj = nn.ModuleList([nn.Sequential(nn.LayerNorm(geo_dim), nn.Linear(geo_dim, dim))
                                       for _ in range(num_stages)])
        self.present_stages = nn.ModuleList([QueryBlock(dim, dim, num_heads, mlp_ratio) for _ in range(num_stages)])
        self.future_stage = QueryBlock(dim, dim, num_heads, mlp_ratio, zero_init=True) if future_stage else None
        self.decoder = Mlp(dim, dim, 3)
        self.score_head = Mlp(dim, dim, 1)
        self.score_traj = nn.Linear(num_waypoints * 3, dim) if score_reads_trajectory else None

    def decode(self, q: Tensor) -> Tensor:
        """(B, R*T_p, d) -> (B, R, T_p, 3) as (x, y, theta): metres, theta in (-pi, pi)."""
        out = self.decoder(q).reshape(q.shape[0], self.R, self.T, 3)
        return torch.cat([out[..., :2] * self.xy_unit, math.pi * torch.tanh(out[..., 2:])], dim=-1)

    def forward(self, geo_layers: List[Tensor], ego: Tensor, q_fut: Optional[Tensor] = None) -> dict:
        """geo_layers: per stage the current frame's tokens (B, P, geo_dim); ego: (B, E, d);
        q_fut: (B, K, M, d) latent future tokens, or None to plan from present geometry only (GeoAD).

        Returns {"trajectories": list over stages of (B, R, T_p, 3), "scores": (B, R) logits}."""
        B = ego.shape[0]
        q = self.queries.reshape(1, self.R * self.T, self.dim) + ego.mean(dim=1, keepdim=True)
        trajs = []
        for l, g in enumerate(geo_layers):
            q = self.present_stages[l](q, torch.cat([self.geo_proj[l](g), ego], dim=1))
            trajs.append(self.decode(q))
        if q_fut is not None:
            if self.future_stage is None:
                raise ValueError("this planner has no future stage (world model disabled: GeoAD)")
            q = self.future_stage(q, q_fut.reshape(B, -1, q_fut.shape[-1]))
            trajs.append(self.decode(q))
        pooled = q.reshape(B, self.R, self.T, self.dim).mean(dim=2)
        if self.score_traj is not None:
            # detached: the score loss must not move the proposals toward what the scorer likes
            t = trajs[-1].detach()
            t = torch.cat([t[..., :2] / self.xy_unit, t[..., 2:]], dim=-1)
            pooled = pooled + self.score_traj(t.reshape(B, self.R, -1).to(pooled.dtype))
        return {"trajectories": trajs, "scores": self.score_head(pooled).squeeze(-1)}

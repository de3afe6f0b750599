"""Tiny structured batches shaped like gwdata.mix.collate output, for the gwmodel tests (no dataset needed).

Each clip sees a flat road and a wall ahead through a forward camera (OpenCV axes, 1.5 m above the road);
the ego drives towards the wall at a clip-specific speed, so future depth, the trajectory and the ego status are
consistent with each other. Images colour-code depth so that a model can learn it.
"""

from __future__ import annotations

import math

import numpy as np
import torch

STEP_S = 0.5


def make_batch(n_clips: int = 2, hw=(56, 112), n_obs: int = 4, n_fut: int = 4, seed: int = 0,
               sparse: float = 0.0) -> dict:
    """A collated batch of ``n_clips`` clips of F = n_obs + n_fut frames at ``hw``; ``sparse`` drops that share
    of depth pixels (LiDAR-like holes, depth 0)."""
    rng = np.random.default_rng(seed)
    H, W = hw
    F = n_obs + n_fut
    f = 0.8 * W
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]], np.float64)
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    clips = []
    for c in range(n_clips):
        speed = 2.0 + 4.0 * c / max(1, n_clips - 1) + rng.uniform(0, 0.5)
        wall0 = 30.0 + 5.0 * c
        yaw_rate = 0.05 * (c % 3 - 1)
        depth = np.zeros((F, H, W), np.float32)
        images = np.zeros((F, H, W, 3), np.uint8)
        for t in range(F):
            wall = wall0 - speed * STEP_S * (t - (n_obs - 1))
            below = v > K[1, 2] + 0.5
            ground = np.where(below, 1.5 * f / np.maximum(v - K[1, 2], 1e-3), np.inf)
            d = np.minimum(ground, wall).astype(np.float32)
            depth[t] = d
            shade = np.clip(255 * (1 - d / 50.0), 0, 255)
            images[t, ..., 0] = shade.astype(np.uint8)
            images[t, ..., 1] = (127 + 100 * np.sin(u / 6.0 + t)).astype(np.uint8)
            images[t, ..., 2] = np.where(ground < wall, 200, 40).astype(np.uint8)
        if sparse > 0:
            depth[rng.uniform(size=depth.shape) < sparse] = 0
        z = depth
        points = np.stack([(u - K[0, 2]) / f * z, (v - K[1, 2]) / f * z, z], -1).astype(np.float32)
        rel = np.repeat(np.eye(4)[None], F, 0)
        rel[1:, 2, 3] = -speed * STEP_S  # the scene comes closer along camera z
        pose_enc = np.zeros((F, 9), np.float32)
        pose_enc[:, :3] = rel[:, :3, 3]
        pose_enc[:, 6] = 1.0  # quaternion XYZW identity
        pose_enc[:, 7] = 2 * math.atan(H / 2 / f)
        pose_enc[:, 8] = 2 * math.atan(W / 2 / f)
        ts = STEP_S * np.arange(1, 9)
        heading = yaw_rate * ts
        traj = np.stack([speed * ts * np.cos(heading / 2), speed * ts * np.sin(heading / 2), heading], -1)
        ego = np.array([speed, 0, 0, 0, np.nan, yaw_rate, 0, 1, 0, 0], np.float32)
        clips.append({
            "images": images, "depth": depth, "points": points, "intrinsics": np.repeat(K[None], F, 0),
            "pose_enc": pose_enc, "rel_pose": rel, "trajectory": traj.astype(np.float32), "ego_status": ego,
            "ego_status_valid": np.isfinite(ego),
            "meta": {"key": f"clip{c}", "n_obs": n_obs, "n_fut": n_fut, "source": "toy",
                     "available": {"image": [True] * F, "depth": [True] * F, "pose": [True] * F,
                                   "trajectory": True, "ego_status": True, "agents": False}},
        })
    out = {"meta": [c["meta"] for c in clips]}
    for k in clips[0]:
        if k != "meta":
            out[k] = torch.from_numpy(np.stack([c[k] for c in clips]))
    return out

"""Small, valid clip dicts and dataset folders for format, shard and mixer tests (not geometry truth)."""

from __future__ import annotations

import numpy as np

from gwdata import clip as clipfmt
from gwdata import geometry
from gwdata.manifest import DatasetWriter


def make_clip(key="c0", source="toy", split="train", scene="s0", hw=(28, 42), n_obs=4, n_fut=4, seed=0,
              n_agents=2, image_available=None):
    rng = np.random.default_rng(seed)
    F = n_obs + n_fut
    H, W = hw
    K = np.array([[30.0, 0, (W - 1) / 2], [0, 30.0, (H - 1) / 2], [0, 0, 1]])
    yaw = np.cumsum(rng.normal(0, 0.02, F))
    T_world_ego = geometry.make_se3(geometry.rotation_z(yaw), np.stack([np.arange(F) * 2.0, yaw * 3, 0 * yaw], 1))
    T_ego_cam = np.repeat(geometry.make_se3(np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float),
                                            [1.5, 0, 1.5])[None], F, 0)
    T_world_cam = T_world_ego @ T_ego_cam
    rel = geometry.relative_poses(T_world_cam)
    T_cur_ego = geometry.invert_se3(T_world_ego[n_obs - 1]) @ T_world_ego
    depth = rng.uniform(2, 80, (F, H, W)).astype(np.float32)
    depth[:, :3] = 0
    img_av = [True] * F if image_available is None else list(image_available)
    v, u = np.mgrid[0:H, 0:W]
    phase = rng.uniform(0, 6.3, (F, 1, 1, 3))
    # smooth colour waves: realistic for JPEG, so the round trip stays within the documented tolerance
    images = (127 + 100 * np.sin(u[None, :, :, None] / 5.0 + v[None, :, :, None] / 7.0 + phase)).astype(np.uint8)
    meta = {
        "schema_version": clipfmt.SCHEMA_VERSION, "source": source, "split": split, "scene": scene,
        "camera": "CAM", "key": clipfmt.sanitize_key(key), "current_token": f"tok{n_obs - 1}",
        "frame_tokens": [f"tok{i}" for i in range(F)], "timestamps_us": [1_000_000 + 500_000 * i for i in range(F)],
        "n_obs": n_obs, "n_fut": n_fut, "step_s": 0.5, "image_hw": [H, W], "ego_origin": "rear_axle",
        "depth_kind": "lidar", "converter": {"name": "toy", "version": "1"}, "options_hash": "0" * 16,
        "time_source": "timestamp",
        "available": {"image": img_av, "depth": [True] * F, "pose": [True] * F, "trajectory": True,
                      "ego_status": True, "agents": n_agents > 0},
    }
    boxes = rng.normal(0, 5, (9, n_agents, 7)).astype(np.float32)
    return {
        "meta": meta, "images": images, "depth": depth, "intrinsics": np.repeat(K[None], F, 0),
        "T_ego_cam": T_ego_cam, "rel_pose": rel,
        "pose_enc": geometry.extrinsic_to_pose_encoding(rel, np.repeat(K[None], F, 0), hw).astype(np.float32),
        "T_cur_ego": T_cur_ego, "trajectory": rng.normal(0, 1, (8, 3)).astype(np.float32),
        "ego_status": np.array([5, 0, 0.1, 0, np.nan, 0.01, 0, 1, 0, 0], np.float32),
        "ego_status_valid": np.array([1, 1, 1, 1, 0, 1, 1, 1, 1, 1], bool),
        "agents": {"boxes": boxes, "valid": np.ones((9, n_agents), bool),
                   "track_ids": np.array([f"trk{j}" for j in range(n_agents)]),
                   "categories": np.array(["vehicle", "pedestrian", "cyclist"] * n_agents)[:n_agents]},
    }


def write_toy_dataset(folder, n_clips=10, source="toy", split="train", hw=(28, 42), max_clips=4, seed=0):
    """A dataset folder of ``n_clips`` random clips, ``max_clips`` per shard."""
    header = {"source": source, "split": split, "converter": {"name": "toy", "version": "1"},
              "options": {}, "options_hash": "0" * 16}
    w = DatasetWriter(folder, header, prefix=f"{source}-{split}", max_clips=max_clips)
    for i in range(n_clips):
        w.add(make_clip(key=f"{source}_{i:05d}", source=source, split=split, scene=f"s{i // 3}", hw=hw,
                        seed=seed * 100000 + i))
    return w.close()

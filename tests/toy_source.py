"""A toy source for runner tests: the synthetic world written in a minimal native layout, and its reader.

Layout: ``ROOT/<scene>/frames.json`` (timestamps, poses, calibration, signals, agents) plus
``images/<i>.png`` and ``lidar/<i>.npy`` (points in the LiDAR frame, taken 30 ms after the camera, with their own
ego pose, so the runner's time-aware projection chain is exercised).
"""

from __future__ import annotations

import io
import json
import os
import time
from pathlib import Path

import cv2
import numpy as np

from gwdata.errors import BadInput, SkipScene
from gwdata.sources import register
from gwdata.sources.base import (AgentBoxes, FrameRecord, LidarRef, SceneData, SceneTask, Source, SourceInfo,
                                read_bytes)

LIDAR_DELAY_S = 0.03
T_EGO_LIDAR = np.array([[0.0, 1, 0, 0.9], [-1, 0, 0, 0], [0, 0, 1, 1.8], [0, 0, 0, 1]])  # x right, y forward


def write_toy_scene(root, scene: str, world, camera, t0: float, n_frames: int, dt: float = 0.5):
    """Render ``n_frames`` of ``world`` through ``camera`` starting at t0 into ROOT/scene."""
    folder = Path(root) / scene
    (folder / "images").mkdir(parents=True, exist_ok=True)
    (folder / "lidar").mkdir(parents=True, exist_ok=True)
    frames = []
    for i in range(n_frames):
        t = t0 + i * dt
        rgb, _ = world.render(camera, t)
        cv2.imwrite(str(folder / "images" / f"{i}.png"), rgb[..., ::-1])
        tl = t + LIDAR_DELAY_S
        pts = world.lidar_sweep(T_EGO_LIDAR, tl, channels=32, azimuth_steps=720)
        np.save(folder / "lidar" / f"{i}.npy", pts[:, :3].astype(np.float32))
        st = world.ego_state(t)
        agents = world.agents(t)
        frames.append({
            "token": f"{scene}-{i:03d}", "timestamp_us": int(round(t * 1e6)),
            "T_world_ego": world.T_world_ego(t).tolist(), "T_world_ego_lidar": world.T_world_ego(tl).tolist(),
            "signals": {k: float(st[k]) for k in ("vx", "vy", "ax", "ay", "steering", "yaw_rate")},
            "agents": [{"id": a.track_id, "box": [*map(float, a.center), *map(float, a.size), float(a.yaw)]}
                       for a in agents],
        })
    meta = {"K": camera.K.tolist(), "hw": [camera.height, camera.width], "T_ego_cam": camera.T_ego_cam.tolist(),
            "T_ego_lidar": T_EGO_LIDAR.tolist(), "frames": frames}
    (folder / "frames.json").write_text(json.dumps(meta))
    return meta


@register
class ToySource(Source):
    info = SourceInfo(name="toy", version="1", ego_origin="rear_axle_ground", depth_kind="lidar",
                      default_camera="CAM", cameras=("CAM",), description="the toy test layout")

    def list_scenes(self):
        root = Path(self.root)
        return [SceneTask(scene=p.name, payload=str(p)) for p in sorted(root.iterdir()) if p.is_dir()]

    @classmethod
    def load_scene(cls, task, options):
        # tests that interrupt a run need scenes that take a while: TOY_SCENE_DELAY_S seconds each, or
        # TOY_LATER_SCENES_DELAY_S for every scene but the first (so that one finishes while the rest still run,
        # however loaded the machine)
        delay = float(os.environ.get("TOY_SCENE_DELAY_S", "0"))
        later = os.environ.get("TOY_LATER_SCENES_DELAY_S")
        if later and task.scene != min(p.name for p in Path(task.payload).parent.iterdir() if p.is_dir()):
            delay = float(later)
        time.sleep(delay)
        folder = Path(task.payload)
        try:
            meta = json.loads((folder / "frames.json").read_text())
        except (OSError, ValueError) as e:
            raise BadInput(f"cannot read frames table ({e})", folder / "frames.json") from None
        if len(meta["frames"]) < 2:
            raise SkipScene(f"scene {task.scene} has fewer than 2 frames")
        K = np.array(meta["K"])
        T_ego_cam = np.array(meta["T_ego_cam"])
        T_ego_lidar = np.array(meta["T_ego_lidar"])
        frames = []
        for i, f in enumerate(meta["frames"]):
            frames.append(FrameRecord(
                token=f["token"], timestamp_us=f["timestamp_us"], image_path=str(folder / "images" / f"{i}.png"),
                K=K, T_ego_cam=T_ego_cam, T_world_ego=np.array(f["T_world_ego"]), image_hw=tuple(meta["hw"]),
                lidar=[LidarRef(str(folder / "lidar" / f"{i}.npy"), T_ego_lidar, np.array(f["T_world_ego_lidar"]))],
                signals={**f["signals"], "command": None},
                agents=AgentBoxes([a["id"] for a in f["agents"]], np.array([a["box"] for a in f["agents"]]))))
        return SceneData(scene=task.scene, streams={"CAM": frames}, split="train")

    @classmethod
    def read_points(cls, path):
        data = read_bytes(path)  # missing or empty files are named by the shared reader
        try:
            return np.load(io.BytesIO(data), allow_pickle=False).astype(np.float64)
        except (OSError, ValueError, EOFError) as e:
            raise BadInput(f"point cloud cannot be read ({e})", path) from None


def write_tiny_source(root, scenes: int, frames: int):
    """A tiny toy dataset for memory benchmarks: ``scenes`` scenes of ``frames`` frames at 2 Hz, every frame
    sharing one 32x18 image and one 64-point LiDAR file (so writing it costs nothing)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    v, u = np.mgrid[0:18, 0:32]
    img = (127 + 100 * np.sin(u[..., None] / 3.0 + v[..., None] / 2.0 + np.arange(3))).astype(np.uint8)
    cv2.imwrite(str(root / "frame.png"), img)
    ang = np.linspace(-0.6, 0.6, 64)
    np.save(root / "lidar.npy", np.stack([10 * np.cos(ang), 10 * np.sin(ang), np.zeros(64) - 1.0], 1)
            .astype(np.float32))
    (root / "tiny.json").write_text(json.dumps({"scenes": scenes, "frames": frames}))


@register
class TinyToySource(Source):
    """The memory-benchmark source of :func:`write_tiny_source`: ego driving straight at 5 m/s, no agents."""
    info = SourceInfo(name="toy-tiny", version="1", ego_origin="rear_axle_ground", depth_kind="lidar",
                      default_camera="CAM", cameras=("CAM",), description="the tiny memory-benchmark layout")

    def list_scenes(self):
        spec = json.loads((Path(self.root) / "tiny.json").read_text())
        return [SceneTask(scene=f"tiny-{k:05d}", payload=(str(self.root), spec["frames"]))
                for k in range(spec["scenes"])]

    @classmethod
    def load_scene(cls, task, options):
        root, n = task.payload
        K = np.array([[16.0, 0, 15.5], [0, 16.0, 8.5], [0, 0, 1]])
        T_ego_cam = np.array([[0.0, 0, 1, 1.5], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]])
        frames = []
        for i in range(n):
            T = np.eye(4)
            T[0, 3] = 2.5 * i
            frames.append(FrameRecord(
                token=f"{task.scene}-{i:06d}", timestamp_us=500_000 * i, image_path=f"{root}/frame.png", K=K,
                T_ego_cam=T_ego_cam, T_world_ego=T, image_hw=(18, 32),
                lidar=[LidarRef(f"{root}/lidar.npy", np.eye(4), None)],
                signals={"vx": 5.0, "vy": 0.0, "ax": 0.0, "ay": 0.0, "steering": 0.0, "yaw_rate": 0.0,
                         "command": None},
                agents=None))
        return SceneData(scene=task.scene, streams={"CAM": frames}, split="train")

    @classmethod
    def read_points(cls, path):
        return np.load(path, allow_pickle=False).astype(np.float64)

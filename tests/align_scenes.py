"""Sparse nuScenes-style scenes for the alignment tests (tests/test_validate_alignment.py) and benchmarks
(bench/bench_validate_align.py, bench/bench_validate_faults.py): one CAM_FRONT, 2 Hz keyframes, one LiDAR sweep per keyframe from a 6-ring
LiDAR (the 32-ring synthetic LiDAR over this world's dense streets leaves ~1500 depth-edge points in 40 keyframes;
real scenes with open surroundings leave ~250, which 6 rings reproduce), and the fault a hand-written loader
makes: the camera's ego pose taken at the LiDAR time, 35 ms after the image here (the synthetic CAM_FRONT leads
LIDAR_TOP by 35 ms; the tables' camera timestamps and poses are moved).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

SPARSE_RINGS = 6
NS_OPTS = {"split": None, "cameras": "CAM_FRONT", "version": "v1.0-mini", "can_bus": None, "lidar_sweeps": 0}


def write_scenes(root: Path, seed: int, scenes, scale: float = 0.33, workers: int = 2, rings: int = SPARSE_RINGS,
                 lidar_sweeps: int = 0) -> dict:
    """Raw nuScenes of World(seed) under ``root`` (cached: written once); scenes = [(name, t0, keyframes)]."""
    from gwdata.synth import World
    from gwdata.synth.nuscenes_writer import SceneSpec, write_nuscenes

    stamp = root / "info.json"
    if not stamp.exists():
        shutil.rmtree(root, ignore_errors=True)
        info = write_nuscenes(root, World(seed=seed, duration_s=40.0 + max(t0 + n / 2 for _, t0, n in scenes)),
                              scenes=[SceneSpec(n, t0, k) for n, t0, k in scenes], scale=scale,
                              cameras=["CAM_FRONT"], radar=False, lidar_sweeps=lidar_sweeps, camera_sweeps=0,
                              workers=workers, lidar_channels=rings)
        stamp.write_text(json.dumps({"time_origin_us": info["time_origin_us"], "seed": seed,
                                     "duration_s": 40.0 + max(t0 + n / 2 for _, t0, n in scenes)}))
    return json.loads(stamp.read_text())


def _copy_tables(raw: Path, dst: Path, names) -> tuple:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(raw, dst, copy_function=os.link)
    folder = dst / "v1.0-mini"
    return folder, {n: json.loads((folder / f"{n}.json").read_text()) for n in names}


def _write_tables(folder: Path, tb: dict):
    for n, rows in tb.items():
        (folder / f"{n}.json").unlink()  # never write through a hard link into the clean copy
        (folder / f"{n}.json").write_text(json.dumps(rows))


def split_scene_copy(raw: Path, dst: Path, cuts) -> Path:
    """A copy of raw nuScenes ``raw`` (blobs hard-linked) whose one scene is cut into several at the keyframe
    indices ``cuts`` (e.g. (14, 27): keyframes 0-13, 14-26, 27-): scenes ``<name>-a``, ``-b``, ... whose sample and
    sample_data chains end at the cuts, as separately recorded scenes would."""
    names = ("scene", "sample", "sample_data")
    folder, tb = _copy_tables(raw, dst, names)
    (scene,) = tb["scene"]
    samples = {r["token"]: r for r in tb["sample"]}
    order, tok = [], scene["first_sample_token"]
    while tok:
        order.append(tok)
        tok = samples[tok]["next"]
    bounds = [0, *cuts, len(order)]
    scenes, part_of = [], {}
    for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
        part = dict(scene, token=f"{scene['token']}-{k}", name=f"{scene['name']}-{'abcdefgh'[k]}", nbr_samples=b - a,
                    first_sample_token=order[a], last_sample_token=order[b - 1])
        scenes.append(part)
        for i in range(a, b):
            s = samples[order[i]]
            s["scene_token"] = part["token"]
            s["prev"] = order[i - 1] if i > a else ""
            s["next"] = order[i + 1] if i + 1 < b else ""
            part_of[order[i]] = k
    tb["scene"] = scenes
    data = {r["token"]: r for r in tb["sample_data"]}
    for r in tb["sample_data"]:  # a reading's chain stops where the next one belongs to another scene
        n = data.get(r["next"])
        if n is not None and part_of[n["sample_token"]] != part_of[r["sample_token"]]:
            r["next"], n["prev"] = "", ""
    _write_tables(folder, tb)
    return dst


def late_camera_copy(raw: Path, dst: Path, offset_us: int = 35_000, only_scenes=None) -> Path:
    """A copy of raw nuScenes ``raw`` (blobs hard-linked) whose CAM_FRONT timestamps and ego poses say the image
    was taken ``offset_us`` later than it was (in the scenes named ``only_scenes``, default all)."""
    from gwdata import geometry
    from gwdata.synth import World

    info = json.loads((raw / "info.json").read_text())
    world = World(seed=info["seed"], duration_s=info["duration_s"])
    names = ("sample_data", "ego_pose", "calibrated_sensor", "sensor", "sample", "scene")
    folder, tb = _copy_tables(raw, dst, names)
    sensor = {r["token"]: r["channel"] for r in tb["sensor"]}
    cams = {r["token"] for r in tb["calibrated_sensor"] if sensor[r["sensor_token"]] == "CAM_FRONT"}
    scene_of = {r["token"]: r["scene_token"] for r in tb["sample"]}
    wanted = None if only_scenes is None else {r["token"] for r in tb["scene"] if r["name"] in only_scenes}
    poses = {r["token"]: r for r in tb["ego_pose"]}
    for r in tb["sample_data"]:
        if r["calibrated_sensor_token"] not in cams or (wanted is not None and scene_of[r["sample_token"]] not in wanted):
            continue
        r["timestamp"] += offset_us
        p = poses[r["ego_pose_token"]]
        p["timestamp"] = r["timestamp"]
        T = world.T_world_ego((r["timestamp"] - info["time_origin_us"]) * 1e-6)
        p["translation"] = [float(x) for x in T[:3, 3]]
        p["rotation"] = [float(x) for x in geometry.matrix_to_quat_wxyz(T[:3, :3])]
    _write_tables(folder, tb)
    return dst


def convert_ns(raw: Path, out: Path, width: int = 518, workers: int = 2, **opts):
    from gwdata.assembly import ClipOptions
    from gwdata.convert import convert

    if out.exists():
        shutil.rmtree(out)
    clip = {k: opts.pop(k) for k in ("native_res", "native_aspect", "size") if k in opts}
    s = convert("nuscenes", str(raw), out, ClipOptions(n_obs=2, n_fut=2, width=width, **clip), dict(NS_OPTS, **opts),
                workers=workers, progress=False, echo=lambda *a: None)
    assert s.manifest is not None and not s.errors, s.lines()
    return out


def yawed_camera_copy(raw: Path, dst: Path, deg: float) -> Path:
    """A copy of raw nuScenes ``raw`` whose CAM_FRONT calibration is turned by ``deg`` about the ego z axis (a
    calibration error: the images were taken with the true mounting)."""
    import numpy as np

    from gwdata import geometry

    names = ("calibrated_sensor", "sensor")
    folder, tb = _copy_tables(raw, dst, names)
    sensor = {r["token"]: r["channel"] for r in tb["sensor"]}
    for c in tb["calibrated_sensor"]:
        if sensor[c["sensor_token"]] == "CAM_FRONT":
            R = geometry.rotation_z(np.radians(deg)) @ geometry.quat_wxyz_to_matrix(c["rotation"])
            c["rotation"] = [float(x) for x in geometry.matrix_to_quat_wxyz(R)]
    _write_tables(folder, tb)
    return dst

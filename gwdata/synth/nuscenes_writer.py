"""Write the synthetic world as a genuine nuScenes v1.0 dataset that ``NuScenes(version, dataroot)`` loads.

Layout (format sheet ../shared/formats/nuscenes.md, sections 1-4, 7, 9)::

    <root>/<version>/{category,attribute,visibility,instance,sensor,calibrated_sensor,ego_pose,log,scene,
                      sample,sample_data,sample_annotation,map}.json
    <root>/samples/<CHANNEL>/<logfile>__<CHANNEL>__<timestamp>.{jpg,pcd.bin,pcd}     keyframes
    <root>/sweeps/<CHANNEL>/...                                                        non-keyframes
    <root>/maps/<map token>.png                                                        tiny semantic prior
    <root>/can_bus/<scene>_{pose,steeranglefeedback,vehicle_monitor}.json              optional, per scene

World time t (seconds) maps to nuScenes time as ``timestamp_us = time_origin_us + round(t * 1e6)``; every pose,
image, sweep, annotation and CAN message is evaluated at the world time of its own integer timestamp, so the
tables are exact. The global frame IS the world frame (the world already starts ~1.2 km from its origin, like a
nuScenes map frame); ego_pose z is the world's (0: the world's ego origin is the rear axle on the ground, as in
nuScenes) and the rotation keeps the world's small roll/pitch.

Fixture choices that real data does not pin down (not measured, illustrative):
- per-camera lead of the camera keyframe before the LIDAR_TOP keyframe (:data:`CAMERA_LEAD_US`; the sheet
  quotes ~35 ms for CAM_FRONT), samples at 2 Hz with a few ms of deterministic jitter;
- CAN ``steeranglefeedback.value`` = :data:`STEERING_RATIO` x the world's road-wheel angle (nuScenes records a
  steering-wheel angle, about [-7.7, 6.3] rad; the Zoe's real ratio is unknown here); ``pose.accel`` is written
  without gravity (whether real pose.accel includes it is unverified; only x/y are read);
- radar returns are the centres of agents in RADAR_FRONT's field of view.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import cv2
import numpy as np

from gwdata import geometry
from gwdata.synth.world import World, nuscenes_cameras, nuscenes_lidar_extrinsics

TIME_ORIGIN_US = 1_532_402_927_000_000
LOGFILE = "n015-2018-07-24-11-22-45+0800"
LOCATION = "singapore-onenorth"
STEERING_RATIO = 15.0
SAMPLE_PERIOD_US = 500_000
LIDAR_CHANNELS = 32
CAMERA_LEAD_US = {"CAM_FRONT_LEFT": 43_000, "CAM_FRONT": 35_000, "CAM_FRONT_RIGHT": 27_000,
                  "CAM_BACK_RIGHT": 19_000, "CAM_BACK": 11_000, "CAM_BACK_LEFT": 3_000}
RADAR_LEAD_US = 15_000
ANNOTATION_RANGE_M = 70.0
PROP_ANNOTATION_RANGE_M = 40.0
T_EGO_RADAR_FRONT = geometry.make_se3(np.eye(3), (3.41, 0.0, 0.5))  # x forward, y left (radar frame = FLU)
JPEG_QUALITY = 90
_NS = uuid.UUID("6a1f0c9e-4b8e-5d2a-9c39-0f6f1d3c7e21")

CATEGORIES = {  # name -> description (the real v1.0 names used here)
    "vehicle.car": "Vehicle designed primarily for personal use.",
    "vehicle.truck": "Vehicles primarily designed to haul cargo.",
    "vehicle.bicycle": "Human or electric powered 2-wheeled vehicle designed to travel at lower speeds.",
    "human.pedestrian.adult": "Adult subcategory.",
    "movable_object.barrier": "Temporary road barrier placed in the scene in order to redirect traffic.",
}
ATTRIBUTES = ["vehicle.moving", "vehicle.stopped", "pedestrian.moving", "pedestrian.standing", "cycle.with_rider"]
VISIBILITY = [("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100")]


def token(*parts) -> str:
    """Deterministic 32-hex token (UUID5) of the given parts."""
    return uuid.uuid5(_NS, "/".join(str(p) for p in parts)).hex


@dataclass
class SceneSpec:
    """One scene: ``n_samples`` keyframes at 2 Hz from world time ``t_start``.

    can: write CAN bus files for it; lidar_sweeps / camera_sweeps: non-key readings between keyframes
    (None = the writer's defaults).
    """
    name: str
    t_start: float
    n_samples: int
    can: bool = True
    lidar_sweeps: Optional[int] = None
    camera_sweeps: Optional[int] = None


def _quat(R) -> list:
    return [float(x) for x in geometry.matrix_to_quat_wxyz(R)]


def _yaw_quat(yaw: float) -> list:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _sample_times(spec: SceneSpec, origin_us: int) -> list:
    base = origin_us + int(round(spec.t_start * 1e6))
    return [base + k * SAMPLE_PERIOD_US + int(round(6000 * math.sin(1.7 * k + 0.3))) for k in range(spec.n_samples)]


def _filename(key: bool, channel: str, ts: int, ext: str) -> str:
    return f"{'samples' if key else 'sweeps'}/{channel}/{LOGFILE}__{channel}__{ts}.{ext}"


# --------------------------------------------------------------------------------------------------------------
# Blob rendering (optionally in worker processes)

_STATE = {}


def _init_state(world, cameras, images, azimuth_steps, origin_us, root, channels=None):
    _STATE.update(world=world, cameras=cameras, images=images, azimuth_steps=azimuth_steps, origin_us=origin_us,
                  root=root, channels=channels or LIDAR_CHANNELS)


def _world_t(ts: int) -> float:
    return (ts - _STATE["origin_us"]) * 1e-6


def _render_blob(job):
    kind, channel, ts, rel = job
    world, path = _STATE["world"], os.path.join(_STATE["root"], rel)
    t = _world_t(ts)
    if kind == "camera":
        cam = _STATE["cameras"][channel]
        if _STATE["images"] == "flat" or (_STATE["images"] != "render" and channel not in _STATE["images"]):
            bgr = np.full((cam.height, cam.width, 3), 118, np.uint8)
        else:
            rgb, _ = world.render(cam, t)
            bgr = np.ascontiguousarray(rgb[..., ::-1])
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        assert ok
        Path(path).write_bytes(buf.tobytes())
    elif kind == "lidar":
        pts = world.lidar_sweep(nuscenes_lidar_extrinsics(), t, channels=_STATE["channels"],
                                azimuth_steps=_STATE["azimuth_steps"])
        np.ascontiguousarray(pts, dtype="<f4").tofile(path)
    else:
        _write_radar(path, world, t)
    return rel


def _write_radar(path, world, t):
    """RADAR_FRONT .pcd (v0.7 header, DATA binary, 43 bytes per point, one trailing byte): agent centres."""
    T_radar_world = geometry.invert_se3(world.T_world_ego(t) @ T_EGO_RADAR_FRONT)
    pts = []
    for a in world.agents(t):
        p = geometry.transform_points(T_radar_world, a.center)
        if 1.0 < p[0] < 150 and abs(math.atan2(p[1], p[0])) < math.radians(60):
            v = T_radar_world[:3, :3] @ a.velocity
            pts.append((p, v))
    fields = "x y z dyn_prop id rcs vx vy vx_comp vy_comp is_quality_valid ambig_state x_rms y_rms invalid_state " \
             "pdh0 vx_rms vy_rms"
    dt = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("dyn_prop", "i1"), ("id", "<i2"), ("rcs", "<f4"),
                   ("vx", "<f4"), ("vy", "<f4"), ("vx_comp", "<f4"), ("vy_comp", "<f4"), ("is_quality_valid", "i1"),
                   ("ambig_state", "i1"), ("x_rms", "i1"), ("y_rms", "i1"), ("invalid_state", "i1"), ("pdh0", "i1"),
                   ("vx_rms", "i1"), ("vy_rms", "i1")])
    assert dt.itemsize == 43
    rec = np.zeros(max(len(pts), 1), dt)
    if not pts:  # the devkit reads a NaN first point as an empty cloud
        rec["x"] = np.nan
    for i, (p, v) in enumerate(pts):
        rec[i] = (p[0], p[1], p[2], 0, i, 5.0, v[0], v[1], v[0], v[1], 1, 3, 3, 3, 0, 1, 3, 3)
    n = rec.shape[0]
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS " + fields +
              "\nSIZE 4 4 4 1 2 4 4 4 4 4 1 1 1 1 1 1 1 1\nTYPE F F F I I F F F F F I I I I I I I I\n"
              "COUNT 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1 1\n"
              f"WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n")
    Path(path).write_bytes(header.encode() + rec.tobytes() + b"\n")


# --------------------------------------------------------------------------------------------------------------
# Tables


def _can_files(root: Path, world: World, name: str, t0_us: int, t1_us: int, origin_us: int):
    """pose (50 Hz), steeranglefeedback (100 Hz), vehicle_monitor (2 Hz) JSON lists over [t0_us, t1_us]."""
    can = root / "can_bus"
    can.mkdir(parents=True, exist_ok=True)

    def times(period_us):
        return np.arange(t0_us, t1_us + 1, period_us, dtype=np.int64)

    tp = times(20_000)
    st = world.ego_state((tp - origin_us) * 1e-6)
    T = world.T_world_ego((tp - origin_us) * 1e-6)
    pose = [{"utime": int(u), "pos": [float(T[i, 0, 3]), float(T[i, 1, 3]), 0.0],
             "orientation": _yaw_quat(float(st["yaw"][i])),
             "vel": [float(st["vx"][i]), float(st["vy"][i]), 0.0],
             "accel": [float(st["ax"][i]), float(st["ay"][i]), 0.0],
             "rotation_rate": [0.0, 0.0, float(st["yaw_rate"][i])]} for i, u in enumerate(tp)]
    ts = times(10_000)
    s2 = world.ego_state((ts - origin_us) * 1e-6)
    steer = [{"utime": int(u), "value": float(STEERING_RATIO * s2["steering"][i])} for i, u in enumerate(ts)]
    tv = times(500_000)
    s3 = world.ego_state((tv - origin_us) * 1e-6)
    monitor = [{"utime": int(u), "vehicle_speed": float(s3["speed"][i] * 3.6),
                "steering": float(math.degrees(STEERING_RATIO * s3["steering"][i])),
                "yaw_rate": float(math.degrees(s3["yaw_rate"][i])), "brake": 0, "brake_switch": 1,
                "throttle": 0, "gear_position": 7, "left_signal": 0, "right_signal": 0, "available_distance": 100,
                "battery_level": 80, "odom": 0, "odom_speed": float(s3["speed"][i] * 3.6),
                "rear_left_rpm": 0, "rear_right_rpm": 0, "steering_speed": 0}
               for i, u in enumerate(tv)]
    for msg, data in (("pose", pose), ("steeranglefeedback", steer), ("vehicle_monitor", monitor)):
        (can / f"{name}_{msg}.json").write_text(json.dumps(data))


def _category_of(agent) -> str:
    if agent.category == "pedestrian":
        return "human.pedestrian.adult"
    if agent.category == "bicycle":
        return "vehicle.bicycle"
    return "vehicle.truck" if agent.track_id.startswith("truck") else "vehicle.car"


def _attribute_of(agent) -> str:
    moving = float(np.linalg.norm(agent.velocity)) > 0.2
    if agent.category == "pedestrian":
        return "pedestrian.moving" if moving else "pedestrian.standing"
    if agent.category == "bicycle":
        return "cycle.with_rider"
    return "vehicle.moving" if moving else "vehicle.stopped"


def _count_inside(points_world, center, size, yaw) -> int:
    local = (points_world - center) @ geometry.rotation_z(yaw)
    return int(np.sum(np.all(np.abs(local) <= np.asarray(size) / 2, axis=1)))


def write_nuscenes(root, world: World, scenes=None, version: str = "v1.0-mini", scale: float = 1.0,
                   cameras=None, images: str = "render", lidar_azimuth_steps: int = 1024, lidar_sweeps: int = 2,
                   camera_sweeps: int = 1, radar: bool = True, workers: int = 1,
                   time_origin_us: int = TIME_ORIGIN_US, lidar_channels: int = None) -> dict:
    """Write ``world`` as a nuScenes v1.0 dataset under ``root``.

    Args:
        root: dataroot to create.
        world: the synthetic World.
        scenes: list of :class:`SceneSpec` (default: one 20 s scene ``scene-0001`` from t = 0).
        version: table folder name.
        scale: camera image scale (1.0 = 1600 x 900; intrinsics scaled with geometry.scale_intrinsics).
        cameras: channel names to write (default all six).
        images: 'render' (the world's view), 'flat' (uniform grey JPEGs: cheap, same geometry) or a collection
            of channel names to render (the others flat).
        lidar_azimuth_steps: LiDAR azimuth resolution.
        lidar_channels: LiDAR rings over the same elevation range (default 32, the HDL-32E); fewer make a
            sparser scan (the validator's tests need scenes with few depth edges).
        lidar_sweeps, camera_sweeps: non-key readings between consecutive keyframes (real rates: 9 and 5).
        radar: also write RADAR_FRONT keyframes (.pcd).
        workers: processes rendering blobs (fork).
    Returns:
        dict with root, version, time_origin_us, cameras {channel: PinholeCamera}, T_ego_lidar, steering_ratio,
        scenes {name: {token, can, samples: [{token, timestamp_us, data {channel: sample_data token}}]}}.
    """
    root = Path(root)
    scenes = scenes or [SceneSpec("scene-0001", 0.0, 40)]
    rig = {c.name: c for c in nuscenes_cameras(scale)}
    channels = list(cameras) if cameras else list(rig)
    unknown = [c for c in channels if c not in rig]
    if unknown:
        raise ValueError(f"unknown cameras {unknown}")
    rig = {c: rig[c] for c in channels}
    if images not in ("render", "flat"):
        images = frozenset(images)
    T_ego_lidar = nuscenes_lidar_extrinsics()
    (root / version).mkdir(parents=True, exist_ok=True)
    tables = {name: [] for name in ("category", "attribute", "visibility", "instance", "sensor",
                                    "calibrated_sensor", "ego_pose", "log", "scene", "sample", "sample_data",
                                    "sample_annotation", "map")}
    for name, desc in CATEGORIES.items():
        tables["category"].append({"token": token("category", name), "name": name, "description": desc})
    for name in ATTRIBUTES:
        tables["attribute"].append({"token": token("attribute", name), "name": name, "description": name})
    for tok, level in VISIBILITY:
        tables["visibility"].append({"token": tok, "level": level, "description": f"visibility {level}"})
    sensors = [(c, "camera") for c in channels] + [("LIDAR_TOP", "lidar")]
    sensors += [("RADAR_FRONT", "radar")] if radar else []
    for ch, modality in sensors:
        tables["sensor"].append({"token": token("sensor", ch), "channel": ch, "modality": modality})
    log_token = token("log", LOGFILE)
    tables["log"].append({"token": log_token, "logfile": LOGFILE, "vehicle": LOGFILE.split("-")[0],
                          "date_captured": "2018-07-24", "location": LOCATION})
    map_token = token("map", LOCATION)
    (root / "maps").mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(root / "maps" / f"{map_token}.png"), np.zeros((8, 8), np.uint8))
    tables["map"].append({"token": map_token, "category": "semantic_prior", "filename": f"maps/{map_token}.png",
                          "log_tokens": [log_token]})

    jobs, info_scenes = [], {}
    for spec in scenes:
        n_lidar = lidar_sweeps if spec.lidar_sweeps is None else spec.lidar_sweeps
        n_cam = camera_sweeps if spec.camera_sweeps is None else spec.camera_sweeps
        sample_ts = _sample_times(spec, time_origin_us)
        scene_token = token("scene", spec.name)
        sample_tokens = [token(spec.name, "sample", k) for k in range(len(sample_ts))]
        samples = []
        for k, ts in enumerate(sample_ts):
            samples.append({"token": sample_tokens[k], "timestamp": ts, "scene_token": scene_token,
                            "prev": sample_tokens[k - 1] if k else "",
                            "next": sample_tokens[k + 1] if k + 1 < len(sample_ts) else ""})
        tables["sample"].extend(samples)
        tables["scene"].append({"token": scene_token, "name": spec.name, "description": "synthetic gwdata world",
                                "log_token": log_token, "nbr_samples": len(samples),
                                "first_sample_token": sample_tokens[0], "last_sample_token": sample_tokens[-1]})

        # readings per channel: (timestamp, is_key_frame, sample index it belongs to)
        def readings(lead_us, n_between):
            out = []
            for k, ts in enumerate(sample_ts):
                out.append((ts - lead_us, True, k))
                if k + 1 < len(sample_ts) and n_between:
                    step = (sample_ts[k + 1] - ts) / (n_between + 1)
                    out.extend((int(round(ts + j * step)) - lead_us, False, k + 1) for j in range(1, n_between + 1))
            return out

        plan = {c: ("camera", "jpg", rig[c].T_ego_cam, rig[c].K, readings(CAMERA_LEAD_US[c], n_cam))
                for c in channels}
        plan["LIDAR_TOP"] = ("lidar", "pcd.bin", T_ego_lidar, None, readings(0, n_lidar))
        if radar:
            plan["RADAR_FRONT"] = ("radar", "pcd", T_EGO_RADAR_FRONT, None, readings(RADAR_LEAD_US, 0))
        data_tokens = [{} for _ in sample_ts]
        for ch, (kind, ext, T_ego_sensor, K, reads) in plan.items():
            cs_token = token(spec.name, "calibrated_sensor", ch)
            tables["calibrated_sensor"].append({
                "token": cs_token, "sensor_token": token("sensor", ch),
                "translation": [float(x) for x in T_ego_sensor[:3, 3]], "rotation": _quat(T_ego_sensor[:3, :3]),
                "camera_intrinsic": np.asarray(K).tolist() if K is not None else []})
            toks = [token(spec.name, ch, ts) for ts, _, _ in reads]
            for i, (ts, key, k) in enumerate(reads):
                T = world.T_world_ego((ts - time_origin_us) * 1e-6)
                tables["ego_pose"].append({"token": toks[i], "timestamp": ts,
                                           "translation": [float(x) for x in T[:3, 3]],
                                           "rotation": _quat(T[:3, :3])})
                fname = _filename(key, ch, ts, ext)
                (root / fname).parent.mkdir(parents=True, exist_ok=True)
                tables["sample_data"].append({
                    "token": toks[i], "sample_token": sample_tokens[k], "ego_pose_token": toks[i],
                    "calibrated_sensor_token": cs_token, "filename": fname,
                    "fileformat": "jpg" if kind == "camera" else "pcd",
                    "width": rig[ch].width if kind == "camera" else 0,
                    "height": rig[ch].height if kind == "camera" else 0,
                    "timestamp": ts, "is_key_frame": key, "prev": toks[i - 1] if i else "",
                    "next": toks[i + 1] if i + 1 < len(reads) else ""})
                jobs.append((kind, ch, ts, fname))
                if key:
                    data_tokens[k][ch] = toks[i]
        info_scenes[spec.name] = {"token": scene_token, "can": spec.can, "samples": [
            {"token": s["token"], "timestamp_us": s["timestamp"], "data": data_tokens[k]}
            for k, s in enumerate(samples)]}
        if spec.can:
            _can_files(root, world, spec.name, sample_ts[0] - 200_000, sample_ts[-1] + 200_000, time_origin_us)

    _init_state(world, rig, images, lidar_azimuth_steps, time_origin_us, str(root), lidar_channels)
    if workers > 1:
        with mp.get_context("fork").Pool(workers) as pool:
            list(pool.imap_unordered(_render_blob, jobs, chunksize=1))
    else:
        for job in jobs:
            _render_blob(job)

    # Annotations (after the LiDAR is on disk, for num_lidar_pts).
    for spec in scenes:
        _annotate(root, world, tables, spec, info_scenes[spec.name], time_origin_us, T_ego_lidar)
    for name, rows in tables.items():
        (root / version / f"{name}.json").write_text(json.dumps(rows, indent=0))
    return {"root": str(root), "version": version, "time_origin_us": time_origin_us, "cameras": rig,
            "T_ego_lidar": T_ego_lidar, "steering_ratio": STEERING_RATIO, "scenes": info_scenes}


def _annotate(root, world, tables, spec, info, origin_us, T_ego_lidar):
    """sample_annotation + instance rows of one scene: agents (and nearby props, to be filtered) per sample."""
    sd_by_token = {r["token"]: r for r in tables["sample_data"]}
    tracks = {}  # instance key -> list of annotation rows
    cats = {}
    for s in info["samples"]:
        t = (s["timestamp_us"] - origin_us) * 1e-6
        T_world_ego = world.T_world_ego(t)
        ego_xy = T_world_ego[:2, 3]
        lidar_sd = sd_by_token[s["data"]["LIDAR_TOP"]]
        pts = np.fromfile(root / lidar_sd["filename"], dtype="<f4").reshape(-1, 5)[:, :3].astype(np.float64)
        pts_world = geometry.transform_points(T_world_ego @ T_ego_lidar, pts)
        objects = []
        for a in world.agents(t):
            if np.linalg.norm(a.center[:2] - ego_xy) <= ANNOTATION_RANGE_M:
                objects.append((a.track_id, _category_of(a), _attribute_of(a), a.center, a.size, a.yaw))
        for b in world.static_boxes:
            if b.label.split("_")[0] in ("bin", "bollard") and \
                    np.linalg.norm(b.center[:2] - ego_xy) <= PROP_ANNOTATION_RANGE_M:
                objects.append((b.label, "movable_object.barrier", None, b.center, b.size, b.yaw))
        for tid, cat, attr, center, size, yaw in objects:
            cats[tid] = cat
            l, w, h = (float(x) for x in size)
            tracks.setdefault(tid, []).append({
                "token": token(spec.name, "ann", tid, s["token"]), "sample_token": s["token"],
                "instance_token": token(spec.name, "instance", tid),
                "attribute_tokens": [token("attribute", attr)] if attr else [], "visibility_token": "4",
                "translation": [float(x) for x in center], "size": [w, l, h], "rotation": _yaw_quat(float(yaw)),
                "num_lidar_pts": _count_inside(pts_world, center, size, yaw), "num_radar_pts": 0})
    for tid, rows in tracks.items():
        for i, r in enumerate(rows):
            r["prev"] = rows[i - 1]["token"] if i else ""
            r["next"] = rows[i + 1]["token"] if i + 1 < len(rows) else ""
        tables["sample_annotation"].extend(rows)
        tables["instance"].append({"token": token(spec.name, "instance", tid),
                                   "category_token": token("category", cats[tid]), "nbr_annotations": len(rows),
                                   "first_annotation_token": rows[0]["token"],
                                   "last_annotation_token": rows[-1]["token"]})
        info.setdefault("instances", {})[token(spec.name, "instance", tid)] = tid

"""Write the synthetic world as OpenScene v1.1 / NAVSIM logs, in the genuine on-disk layout (format sheet §1-§8).

::

    ROOT/<navsim_logs|meta_datas>/<split>/<log>.pkl      list of 2 Hz frame dicts, every key of sheet §2
    ROOT/sensor_blobs/<split>/<log>/CAM_*/<16hex>.jpg    distorted JPEGs (rendered with the camera's distortion)
    ROOT/sensor_blobs/<split>/<log>/MergedPointCloud/<16hex>.pcd   binary PCD v0.7, points in the ego frame

The pickle is written the way OpenScene's writer builds it (values from the world's exact truth):
``ego2global_*`` = T_world_ego (rear axle; the world's ego origin is the rear-axle centre), quaternion [w, x, y, z];
``cams[c]['sensor2lidar_*']`` = camera -> ego; ``anns`` boxes in the ego frame with yaw = box yaw - ego yaw, the
ego yaw taken as pyquaternion's ``yaw_pitch_roll[0]`` and not wrapped; velocities rotated into the ego frame;
``can_bus`` = [x y z, qw qx qy qz, a(3), v(3), angular rate(3), 0, 0]; lidar2ego = identity.

With ``maps`` (the default) the world's drivable area is written beside the logs as a nuPlan maps root,
``ROOT/maps`` (NAVSIM's ``NUPLAN_MAPS_ROOT``; :func:`write_nuplan_map`): ``nuplan-maps-v1.0.json`` naming the
version of ``us-nv-las-vegas-strip``, and ``us-nv-las-vegas-strip/<version>/map.gpkg`` holding the layers
``lane_groups_polygons``, ``intersections`` and ``carpark_areas`` in WGS 84 longitude/latitude (world x, y taken
as UTM 11N metres, reprojected with pyproj) and the ``meta`` key/value table naming ``projectedCoordSystem``.

Knobs for tests: frames dropped from a log (OpenScene's gaps), sensor blobs only for the first frames of a log
(navtrain's partial download), frames whose driving command is ``unknown``, the mixed PCD layout
(``SIZE 4 4 4 1 1 1`` / ``TYPE F F F U U U``), and logs without ``anns`` (test split).
Renders are cached per (camera, time) within one call, so logs that share world times share the rendering cost.
"""

from __future__ import annotations

import hashlib
import json
import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import cv2
import numpy as np
from pyquaternion import Quaternion

from gwdata.synth.world import World, openscene_cameras

T0_US = 1_620_857_998_000_000  # 2021-05-12 22:19:58 UTC: the Unix-us timestamp of world time 0
CAMERA_NAMES = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
T_EGO_LIDAR_TOP = np.array([[1.0, 0, 0, 1.30], [0, 1.0, 0, 0.0], [0, 0, 1.0, 1.85], [0, 0, 0, 1.0]])
MAP_LOCATION = "us-nv-las-vegas-strip"
MAP_VERSION = "9.15.1915"  # the Las Vegas version in nuplan-devkit's docs/dataset_setup.md
MAP_CRS = "epsg:32611"  # UTM 11N: the world's x, y are this system's metres
MAPS_DIR = "maps"
COMMAND_LOOKAHEAD_M = 20.0
COMMAND_LATERAL_M = 2.0


@dataclass
class LogSpec:
    """One log to write.

    name: log name (pickle stem and blob folder). t0: world time (s) of frame 0; frames are 0.5 s apart.
    n_frames: frames before dropping. drop: frame indices left out of the pickle (gaps of >= 1 s).
    blobs_until: write JPEG/PCD files only for kept frames with index < this (None = all).
    unknown_command: frame indices whose driving_command is [0, 0, 0, 1]. with_anns: False = test split.
    """
    name: str
    t0: float = 0.0
    n_frames: int = 14
    drop: tuple = ()
    blobs_until: Optional[int] = None
    unknown_command: tuple = ()
    with_anns: bool = True


@dataclass
class WrittenLog:
    """What the tests need: the pickle path, per kept frame its world time, token and timestamp, and the frames."""
    name: str
    pickle: str
    blob_dir: str
    times_s: list
    tokens: list
    timestamps_us: list
    frame_indices: list       # index in the undropped sequence of each kept frame
    frames: list              # the pickled frame dicts
    cameras: list             # PinholeCamera of every camera at the written scale
    rendered: tuple           # camera names whose JPEGs were written
    missing_blobs: list = field(default_factory=list)  # paths referenced but not written


def _hex16(*parts) -> str:
    return hashlib.sha1("/".join(str(p) for p in parts).encode()).hexdigest()[:16]


def pcd_bytes(points: np.ndarray, mixed: bool = False) -> bytes:
    """Binary PCD v0.7 of (N, 6) x, y, z, intensity, ring, lidar_info (header as in sheet §5).

    mixed: x y z as float32 and the other three as uint8 (SIZE 4 4 4 1 1 1 / TYPE F F F U U U).
    """
    p = np.asarray(points, dtype=np.float64).reshape(-1, 6)
    n = p.shape[0]
    names = ("x", "y", "z", "intensity", "ring", "lidar_info")
    if mixed:
        dtype = np.dtype([(k, "<f4") for k in names[:3]] + [(k, "u1") for k in names[3:]])
        size, typ = "4 4 4 1 1 1", "F F F U U U"
    else:
        dtype = np.dtype([(k, "<f4") for k in names])
        size, typ = "4 4 4 4 4 4", "F F F F F F"
    rec = np.zeros(n, dtype=dtype)
    for i, k in enumerate(names):
        col = p[:, i]
        rec[k] = np.clip(np.rint(col), 0, 255) if mixed and i >= 3 else col
    header = ("# .PCD v0.7 - Point Cloud Data file format\n"
              "VERSION 0.7\n"
              f"FIELDS {' '.join(names)}\n"
              f"SIZE {size}\n"
              f"TYPE {typ}\n"
              "COUNT 1 1 1 1 1 1\n"
              f"WIDTH {n}\n"
              "HEIGHT 1\n"
              "VIEWPOINT 0 0 0 1 0 0 0\n"
              f"POINTS {n}\n"
              "DATA binary\n")
    return header.encode("ascii") + rec.tobytes()


def _quat_wxyz(R) -> np.ndarray:
    q = Quaternion(matrix=np.asarray(R, dtype=np.float64), atol=1e-7, rtol=1e-7)
    w = q.elements
    return w if w[0] >= 0 else -w


def _command(world: World, t: float) -> np.ndarray:
    """One-hot [left, straight, right, unknown] from the ego's own path 20 m ahead (the route stand-in).

    NAVSIM uses the route centreline 20 m ahead with a +-2 m lateral threshold; here the world's future ego path
    plays the route. ``unknown`` when the world ends before 20 m of path.
    """
    T0 = world.T_world_ego(t)
    ts = np.arange(t, world.duration_s + 5.0, 0.05)
    xy = world.T_world_ego(ts)[:, :2, 3]
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    out = np.zeros(4, dtype=np.int64)
    if arc[-1] < COMMAND_LOOKAHEAD_M:
        out[3] = 1
        return out
    p = xy[int(np.searchsorted(arc, COMMAND_LOOKAHEAD_M))]
    lat = float((T0[:3, :3].T @ np.array([*(p - T0[:2, 3]), 0.0]))[1])
    out[0 if lat >= COMMAND_LATERAL_M else 2 if lat <= -COMMAND_LATERAL_M else 1] = 1
    return out


def _angular_rates(world: World, t: float, yaw_rate: float) -> np.ndarray:
    """Ego-local angular rates (x, y, z) in rad/s for can_bus[13:16].

    x and y come from central differences of the ego rotation (1 ms; the world's small roll/pitch wobble makes
    them non-zero); z is the world's exact heading rate, which is what a converter reports as the yaw rate (the
    body z rate differs from it by the cosine of a < 0.5 degree tilt).
    """
    h = 1e-3
    R0, R1 = world.T_world_ego(np.array([t - h, t + h]))[:, :3, :3]
    W = R0.T @ R1
    w = np.array([W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]]) / 2 / (2 * h)
    return np.array([w[0], w[1], yaw_rate], dtype=np.float64)


class _Renderer:
    """Caches encoded JPEG / PCD bytes per (camera, time) so logs sharing world times render once."""

    def __init__(self, world, cameras, lidar_channels, lidar_azimuth_steps, mixed_pcd, jpeg_quality):
        self.world, self.cameras = world, {c.name: c for c in cameras}
        self.channels, self.az, self.mixed, self.quality = lidar_channels, lidar_azimuth_steps, mixed_pcd, jpeg_quality
        self._jpeg, self._pcd = {}, {}

    def jpeg(self, name, t):
        key = (name, round(t * 1e6))
        if key not in self._jpeg:
            rgb, _ = self.world.render(self.cameras[name], t)
            ok, buf = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]),
                                   [cv2.IMWRITE_JPEG_QUALITY, int(self.quality)])
            assert ok
            self._jpeg[key] = buf.tobytes()
        return self._jpeg[key]

    def pcd(self, t):
        key = round(t * 1e6)
        if key not in self._pcd:
            sweep = self.world.lidar_sweep(T_EGO_LIDAR_TOP, t, channels=self.channels,
                                           azimuth_steps=self.az).astype(np.float64)
            xyz_ego = sweep[:, :3] @ T_EGO_LIDAR_TOP[:3, :3].T + T_EGO_LIDAR_TOP[:3, 3]
            pts = np.concatenate([xyz_ego, sweep[:, 3:5], np.zeros((len(sweep), 1))], axis=1)  # lidar_info 0 = top
            self._pcd[key] = pcd_bytes(pts, mixed=self.mixed)
        return self._pcd[key]


def _write(path: Path, data: bytes):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def _anns(world: World, t: float, T_world_ego: np.ndarray, ego_yaw_pyq: float, log: str, i: int) -> dict:
    agents = world.agents(t)
    R, p = T_world_ego[:3, :3], T_world_ego[:3, 3]
    n = len(agents)
    boxes = np.zeros((n, 7), dtype=np.float64)
    vel = np.zeros((n, 3), dtype=np.float64)
    for k, a in enumerate(agents):
        boxes[k, :3] = R.T @ (np.asarray(a.center, np.float64) - p)
        boxes[k, 3:6] = a.size
        boxes[k, 6] = a.yaw - ego_yaw_pyq  # not wrapped, as OpenScene writes it
        vel[k] = R.T @ np.asarray(a.velocity, np.float64)
    return {"gt_boxes": boxes, "gt_names": np.array([a.category for a in agents]), "gt_velocity_3d": vel,
            "instance_tokens": [_hex16(log, i, "box", a.track_id) for a in agents],
            "track_tokens": [_hex16("track", a.track_id) for a in agents]}


DEFAULT_LOG = "2021.05.12.22.00.38_veh-35_01008_01518"


def write_nuplan_map(maps_root, world: World, location: str = MAP_LOCATION, version: str = MAP_VERSION,
                     crs: str = MAP_CRS, layers=None) -> Path:
    """Write ``world.drivable_polygons()`` as a nuPlan maps root (module docstring); returns the map.gpkg path.

    Feature ids run 1, 2, ... in each layer's order. ``layers`` overrides the layers written ({name: [(N, 2)
    world polygons]}; tests use it for a map without the nuPlan schema); ``crs`` None writes a ``meta`` table
    without ``projectedCoordSystem``.
    """
    import pyogrio.raw
    import pyproj
    import shapely

    maps_root = Path(maps_root)
    gpkg = maps_root / location / version / "map.gpkg"
    gpkg.parent.mkdir(parents=True, exist_ok=True)
    if gpkg.exists():
        gpkg.unlink()
    (maps_root / "nuplan-maps-v1.0.json").write_text(json.dumps({location: {"version": version}}, indent=2))
    to_lonlat = pyproj.Transformer.from_crs(crs or MAP_CRS, "EPSG:4326", always_xy=True)
    layers = world.drivable_polygons() if layers is None else layers
    for name, polys in layers.items():
        geoms = [shapely.Polygon(np.stack(to_lonlat.transform(p[:, 0], p[:, 1]), axis=1)) for p in polys]
        pyogrio.raw.write(gpkg, geometry=np.array(shapely.to_wkb(geoms), dtype=object),
                          field_data=[np.arange(1, len(geoms) + 1, dtype=np.int64)], fields=["object_id"],
                          layer=name, driver="GPKG", crs="EPSG:4326", geometry_type="Polygon",
                          append=gpkg.exists())
    keys = ["version", "projectedCoordSystem"] if crs else ["version"]
    vals = [version, crs] if crs else [version]
    pyogrio.raw.write(gpkg, geometry=None, field_data=[np.array(keys, dtype=object), np.array(vals, dtype=object)],
                      fields=["key", "value"], layer="meta", driver="GPKG", geometry_type=None, append=gpkg.exists())
    return gpkg


def write_openscene(root, world: World, logs=None, split: str = "mini", naming: str = "navsim_logs",
                    scale: float = 0.2, render_cameras=CAMERA_NAMES, lidar_channels: int = 32,
                    lidar_azimuth_steps: int = 512, mixed_pcd: bool = False, jpeg_quality: int = 95,
                    maps: bool = True) -> dict:
    """Write ``logs`` (LogSpec list; default: one log over the whole world) under ``root``, and with ``maps``
    the world's nuPlan map under ``root/maps`` (:func:`write_nuplan_map`).

    Returns {log name: WrittenLog}.

    scale: image scale of the 1920x1080 rig (K scaled with the pixel-centre rule). render_cameras: cameras whose
    JPEGs are written (the pickle always lists all eight with their calibration and paths).
    naming: "navsim_logs" (NAVSIM) or "meta_datas" (OpenScene release).
    """
    if naming not in ("navsim_logs", "meta_datas"):
        raise ValueError("naming must be navsim_logs or meta_datas")
    root = Path(root)
    if logs is None:
        logs = [LogSpec(DEFAULT_LOG, t0=0.0, n_frames=int(world.duration_s / 0.5) + 1)]
    cameras = openscene_cameras(scale)
    rend = _Renderer(world, cameras, lidar_channels, lidar_azimuth_steps, mixed_pcd, jpeg_quality)
    out = {}
    for spec in logs:
        out[spec.name] = _write_log(root, world, spec, split, naming, cameras, tuple(render_cameras), rend)
    if maps:
        write_nuplan_map(root / MAPS_DIR, world)
    return out


def _write_log(root, world, spec: LogSpec, split, naming, cameras, render_cameras, rend) -> WrittenLog:
    log = spec.name
    blob_root = root / "sensor_blobs" / split
    kept = [i for i in range(spec.n_frames) if i not in set(spec.drop)]
    times = [spec.t0 + 0.5 * i for i in kept]
    tokens = [_hex16(log, "lidar_pc", i) for i in kept]
    scene_tokens = [_hex16(log, "scene", i // 20) for i in kept]
    frames, missing = [], []
    for k, (i, t) in enumerate(zip(kept, times)):
        T = world.T_world_ego(t)
        q = _quat_wxyz(T[:3, :3])
        yaw_pyq = Quaternion(q).yaw_pitch_roll[0]
        st = world.ego_state(t)
        blobs = spec.blobs_until is None or i < spec.blobs_until
        lidar_rel = f"{log}/MergedPointCloud/{_hex16(log, 'pcd', i)}.pcd"
        if blobs:
            _write(blob_root / lidar_rel, rend.pcd(t))
        else:
            missing.append(str(blob_root / lidar_rel))
        cams = {}
        for cam in cameras:
            rel = f"{log}/{cam.name}/{_hex16(log, cam.name, i)}.jpg"
            if blobs and cam.name in render_cameras:
                _write(blob_root / rel, rend.jpeg(cam.name, t))
            else:
                missing.append(str(blob_root / rel))
            cams[cam.name] = {
                "data_path": rel,
                "sensor2lidar_rotation": cam.T_ego_cam[:3, :3].copy(),
                "sensor2lidar_translation": cam.T_ego_cam[:3, 3].copy(),
                "cam_intrinsic": cam.K.copy(),
                "distortion": cam.distortion.copy(),
            }
        can_bus = np.concatenate([T[:3, 3], q, [st["ax"], st["ay"], 0.0], [st["vx"], st["vy"], 0.0],
                                  _angular_rates(world, t, st["yaw_rate"]), [0.0, 0.0]]).astype(np.float64)
        cmd = np.array([0, 0, 0, 1]) if i in spec.unknown_command else _command(world, t)
        e2g = T.copy()
        frame = {
            "token": tokens[k],
            "frame_idx": i % 20,
            "timestamp": int(T0_US + round(t * 1e6)),
            "log_name": log,
            "log_token": _hex16(log, "log"),
            "scene_name": f"log-0001-scene-{i // 20:04d}",
            "scene_token": scene_tokens[k],
            "map_location": MAP_LOCATION,
            "roadblock_ids": [str(10000 + i // 4), str(10001 + i // 4)],
            "vehicle_name": "veh-35",
            "can_bus": can_bus,
            "lidar_path": lidar_rel,
            "lidar2ego_translation": np.zeros(3),
            "lidar2ego_rotation": [1.0, 0.0, 0.0, 0.0],
            "ego2global_translation": can_bus[:3].copy(),
            "ego2global_rotation": can_bus[3:7].copy(),
            "ego_dynamic_state": [st["vx"], st["vy"], st["ax"], st["ay"]],
            "traffic_lights": [(int(5000 + i % 3), bool(i % 2))],
            "driving_command": cmd,
            "cams": cams,
            "sample_prev": tokens[k - 1] if k > 0 and kept[k - 1] == i - 1 else None,
            "sample_next": tokens[k + 1] if k + 1 < len(kept) and kept[k + 1] == i + 1 else None,
            "ego2global": e2g,
            "lidar2ego": np.eye(4),
            "lidar2global": e2g.copy(),
        }
        if spec.with_anns:
            frame["anns"] = _anns(world, t, T, yaw_pyq, log, i)
        frames.append(frame)
    pkl = root / naming / split / f"{log}.pkl"
    pkl.parent.mkdir(parents=True, exist_ok=True)
    with open(pkl, "wb") as f:
        pickle.dump(frames, f, protocol=pickle.HIGHEST_PROTOCOL)
    return WrittenLog(name=log, pickle=str(pkl), blob_dir=str(blob_root / log), times_s=times, tokens=tokens,
                      timestamps_us=[f["timestamp"] for f in frames], frame_indices=kept, frames=frames,
                      cameras=cameras, rendered=tuple(render_cameras), missing_blobs=missing)


def write_scene_filter(path, tokens=None, log_names=None) -> str:
    """A NAVSIM-style scene-filter YAML (flat lists, like navsim's train_test_split/scene_filter/*.yaml)."""
    lines = ["_target_: navsim.common.dataclasses.SceneFilter", "_convert_: 'all'", "",
             "num_history_frames: 4", "num_future_frames: 10", "frame_interval: 1", "has_route: true", "",
             "max_scenes: null"]
    for key, vals in (("log_names", log_names), ("tokens", tokens)):
        if vals is None:
            lines.append(f"{key}: null")
        else:
            lines.append(f"{key}:")
            lines.extend(f'  - "{v}"' for v in vals)
    Path(path).write_text("\n".join(lines) + "\n")
    return str(path)


__all__ = ["DEFAULT_LOG", "LogSpec", "WrittenLog", "write_openscene", "write_nuplan_map", "write_scene_filter",
           "pcd_bytes", "T0_US", "CAMERA_NAMES", "T_EGO_LIDAR_TOP", "MAPS_DIR", "MAP_LOCATION"]

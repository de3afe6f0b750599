"""Write the synthetic world in Parallel Domain's native layouts: a DGP scene dataset (PD-4D style) and a
RealDriveSim tree. The converters then read these exactly like real data (format sheets:
shared/formats/dgp-paralleldomain.md, shared/formats/realdrivesim.md).

Frames and origins:
- The World's ego is the rear-axle centre on the ground; PD/RDS's ego is the bottom centre of the ego box,
  ``World.rear_axle_to_centre`` metres ahead: T_world_egoBox = T_world_egoRA @ translation(rear_axle_to_centre, 0, 0).
  Calibration extrinsics are written in the box frame (T_egoBox_cam = inv(T_egoRA_egoBox) @ T_egoRA_cam).
- Datum poses are T_map_cam in a km-scale map frame: T_map_cam = T_MAP_WORLD @ T_world_egoRA @ T_egoRA_cam, where
  T_MAP_WORLD is a fixed rotation about z plus a km offset (relative quantities do not depend on it).
- Depth npz ``data``: float32 planar z in metres, sky written as SKY_DEPTH (PD stores sky as huge values).

proto3-JSON quirks reproduced on purpose: 64-bit ints as strings, zero fields omitted (including a sample index 0
and zero translation/quaternion components), every odd frame's quaternion written as -q, a legacy v0 annotation
id (11 = backward flow in DGP v0, key_line_2d in v1) next to its folder name.

Test usage: ``write_paralleldomain(root, world, scenes=[{...}], scale=0.25)`` and
``write_realdrivesim(root, world, scenes=[{...}], scale=0.125)``; both return per-scene dicts with the world
times, stems, expected converter timestamps and the cameras (World rig frame) that rendered each stream.
"""

from __future__ import annotations

import hashlib
import json
import os
from datetime import datetime, timezone

import cv2
import numpy as np

from gwdata import geometry
from gwdata.synth.world import PinholeCamera, World, paralleldomain_cameras, realdrivesim_camera

SKY_DEPTH = 1.0e4
T_MAP_WORLD = geometry.make_se3(geometry.rotation_z(0.7), [-1843.25, 2517.5, 8.58])
PD4D_EPOCH_US = 1675829175834000  # PD-4D localization_<start_us>_... file name (scene reference time)
RDS_CALIB_QUAT = {"qw": -0.50008, "qx": 0.49975, "qy": -0.49992, "qz": 0.50025}  # real CS_FRONT, qw < 0
RDS_CALIB_XYZ = (1.100, 0.200, 1.250)
RDS_LIDARS = {"HDL_32E": (-0.339, 0.0, 2.230), "HDL_64E": (-0.272, 0.004, 1.726)}
PD_LIDAR = ("velodyne", (0.0, 0.0, 2.0))
RDS_CLASS = {"vehicle": 5, "pedestrian": 22, "bicycle": 1}
RDS_SKY_CLASS = 29


# --------------------------------------------------------------------------------------------------------------
# small helpers


def T_egoRA_egoBox(world=World) -> np.ndarray:
    """Box-bottom-centre ego -> rear-axle ego."""
    return geometry.make_se3(np.eye(3), [world.rear_axle_to_centre, 0.0, 0.0])


def T_world_egobox(world, t) -> np.ndarray:
    """The world's ego pose(s) expressed at PD's ego origin (bottom centre of the ego box)."""
    return world.T_world_ego(t) @ T_egoRA_egoBox(world)


def _sha1(text) -> str:
    return hashlib.sha1(str(text).encode()).hexdigest()


def _drop_zeros(d: dict) -> dict:
    """proto3 JSON omits fields at their default (0)."""
    return {k: v for k, v in d.items() if not (isinstance(v, (int, float)) and not isinstance(v, bool) and v == 0)}


def pose_json(T, negate=False, style="dgp") -> dict:
    """T (4, 4) -> a DGP Pose object (quaternion by key, zero fields omitted); ``negate`` writes -q."""
    q = geometry.matrix_to_quat_wxyz(np.asarray(T)[:3, :3])
    if negate:
        q = -q
    t = np.asarray(T)[:3, 3]
    if style == "pd4d":  # the PD-4D extrinsic variant
        return {"orientation": _drop_zeros(dict(zip("wxyz", map(float, q)))),
                "position": _drop_zeros(dict(zip("xyz", map(float, t))))}
    return {"translation": _drop_zeros({"x": float(t[0]), "y": float(t[1]), "z": float(t[2])}),
            "rotation": _drop_zeros({"qw": float(q[0]), "qx": float(q[1]), "qy": float(q[2]), "qz": float(q[3])})}


def rfc3339(us: int) -> str:
    dt = datetime.fromtimestamp(us // 1_000_000, tz=timezone.utc)
    return dt.strftime("%Y-%m-%dT%H:%M:%S") + f".{(us % 1_000_000) // 1000:03d}Z"


def stem_for(seconds: float) -> str:
    """18-digit centisecond stem (pd-sdk writes round(t * 100))."""
    return f"{int(round(seconds * 100)):018d}"


def _write_json(path, obj):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        json.dump(obj, f, indent=1)


def _write_rgba(path, rgb):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    rgba = np.concatenate([rgb[..., ::-1], np.full(rgb.shape[:2] + (1,), 255, np.uint8)], axis=-1)
    if not cv2.imwrite(path, rgba):
        raise OSError(f"cannot write {path}")


def _depth_scale(spec: dict, i: int) -> float:
    """Fault option: ``depth_scale`` (e.g. 1000.0, depth written in millimetres) on the frames in
    ``depth_scale_frames`` (default: every frame) of a scene spec."""
    frames = spec.get("depth_scale_frames")
    return float(spec.get("depth_scale", 1.0)) if frames is None or i in frames else 1.0


def _write_depth(path, depth, scale: float = 1.0):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    d = np.where(np.isfinite(depth), depth * scale, SKY_DEPTH).astype(np.float32)
    np.savez_compressed(path, data=d)


def _intrinsics_json(cam: PinholeCamera) -> dict:
    K = cam.K
    fov = float(np.degrees(2 * np.arctan((cam.width / 2) / K[0, 0])))
    d = {"fx": float(K[0, 0]), "fy": float(K[1, 1]), "cx": float(K[0, 2]), "cy": float(K[1, 2]),
         "skew": float(K[0, 1]), "fov": fov, "fisheye": 0}
    d.update({k: float(v) for k, v in zip(("k1", "k2", "p1", "p2", "k3"), cam.distortion)})
    return _drop_zeros(d)


def _calibration_json(cams_box: list, lidars: list) -> dict:
    """SampleCalibration: cams_box = [(name, PinholeCamera, T_egoBox_cam, extrinsic json or None)], lidars likewise."""
    names, intr, extr = [], [], []
    for name, cam, T_box_cam, ext in cams_box:
        names.append(name)
        intr.append(_intrinsics_json(cam))
        extr.append(ext if ext is not None else pose_json(T_box_cam))
    for name, T_box_lidar, ext in lidars:
        names.append(name)
        intr.append({})  # all-zero intrinsics: a lidar (fields omitted)
        extr.append(ext if ext is not None else pose_json(T_box_lidar))
    return {"names": names, "intrinsics": intr, "extrinsics": extr}


def _box_corners(a) -> np.ndarray:
    l, w, h = a.size
    x, y, z = np.meshgrid([-l / 2, l / 2], [-w / 2, w / 2], [-h / 2, h / 2], indexing="ij")
    local = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    return geometry.transform_points(a.T_world_box, local)


def _boxes_2d(world, cam: PinholeCamera, t) -> dict:
    """RDS 2-D box JSON of the agents in view (user_data is a JSON string inside the JSON)."""
    T_cam_world = geometry.invert_se3(world.T_world_cam(cam, t))
    anns = []
    for a in world.agents(t):
        p = geometry.transform_points(T_cam_world, _box_corners(a))
        if np.any(p[:, 2] <= 0.5):
            continue
        uv = p[:, :2] / p[:, 2:3] @ cam.K[:2, :2].T + cam.K[:2, 2]
        x0, y0 = np.clip(uv.min(0), 0, [cam.width - 1, cam.height - 1])
        x1, y1 = np.clip(uv.max(0), 0, [cam.width - 1, cam.height - 1])
        if x1 - x0 < 1 or y1 - y0 < 1:
            continue
        full = float(np.prod(uv.max(0) - uv.min(0)))
        trunc = 1.0 - float((x1 - x0) * (y1 - y0)) / max(full, 1e-9)
        w_, h_ = int(round(x1 - x0)), int(round(y1 - y0))
        anns.append({"class_id": RDS_CLASS[a.category], "instance_id": int(_sha1(a.track_id)[:6], 16),
                     "area": w_ * h_, "iscrowd": 0,
                     "box": _drop_zeros({"x": int(round(x0)), "y": int(round(y0)), "w": w_, "h": h_}),
                     "attributes": {"user_data": json.dumps({"visibility": 1.0, "truncation": round(trunc, 3)})}})
    return {"annotations": anns}


def _structured_points(pts) -> np.ndarray:
    """pd-sdk's structured point array (X, Y, Z, INTENSITY, R, G, B float32; RING uint32; TIMESTAMP uint64)."""
    dt = np.dtype([("X", "<f4"), ("Y", "<f4"), ("Z", "<f4"), ("INTENSITY", "<f4"), ("R", "<f4"), ("G", "<f4"),
                   ("B", "<f4"), ("RING", "<u4"), ("TIMESTAMP", "<u8")])
    out = np.zeros(len(pts), dt)
    for k, name in enumerate(("X", "Y", "Z", "INTENSITY")):
        out[name] = pts[:, k]
    out["RING"] = pts[:, 4].astype(np.uint32)
    return out


# --------------------------------------------------------------------------------------------------------------
# ParallelDomain (DGP scene dataset, PD-4D layout and names)


def write_paralleldomain(root, world, scenes=1, scale=0.25, n_frames=50, rate_hz=10.0, cameras=("yaw-0",),
                         timing="timestamp", lidar=False, lidar_channels=8, lidar_azimuth_steps=256,
                         first_stem_s=0.05, t0=2.0, scene_spacing_s=6.0, extrinsic_style="dgp"):
    """Write a DGP scene dataset in the PD-4D layout: ROOT/scene_dataset.json, ROOT/scene_XXXXXX/....

    Args:
        root: output folder.
        world: a :class:`World`.
        scenes: number of scenes, or a list of dicts overriding per scene any of: name, t0 (world time of frame 0),
            n_frames, rate_hz, cameras, camera_names ({rig name: written name}), timing ('timestamp' = RFC 3339
            sample timestamps; 'stem' = no timestamps, timing only in the file stems), lidar, split ('0'..'3'),
            and the unit fault depth_scale / depth_scale_frames (:func:`_depth_scale`).
        scale: image scale of the 640x480 PD rig.
        n_frames, rate_hz: PD-4D has 50 frames at 10 Hz, stems 005..495 (first_stem_s = 0.05 s).
        cameras: rig cameras to render (yaw-60, yaw-0, yaw-neg-60); the calibration lists all three + a lidar.
    Returns:
        list of per-scene dicts: name, dir, scene_json, calibration, t_world (N,), stems, timestamps_us (what the
        converter must report: Unix us for 'timestamp', stem centiseconds as us for 'stem'), time_source,
        cameras {written name: PinholeCamera in the World rig frame}, T_ego_cam_box {written name: (4, 4)}.
    """
    os.makedirs(root, exist_ok=True)
    specs = [{} for _ in range(scenes)] if isinstance(scenes, int) else [dict(s) for s in scenes]
    rig = {c.name: c for c in paralleldomain_cameras(scale)}
    out, splits = [], {}
    for k, spec in enumerate(specs):
        name = spec.get("name", f"scene_{k:06d}")
        info = _write_pd_scene(
            os.path.join(root, name), name, world, rig, t0=spec.get("t0", t0 + k * scene_spacing_s),
            n=spec.get("n_frames", n_frames), rate=spec.get("rate_hz", rate_hz),
            cameras=spec.get("cameras", cameras), names=spec.get("camera_names", {}),
            timing=spec.get("timing", timing), lidar=spec.get("lidar", lidar), first_stem_s=first_stem_s,
            epoch_us=PD4D_EPOCH_US + k * 60_000_000, lidar_cfg=(lidar_channels, lidar_azimuth_steps),
            extrinsic_style=spec.get("extrinsic_style", extrinsic_style), spec=spec)
        splits.setdefault(str(spec.get("split", "0")), []).append(os.path.relpath(info["scene_json"], root))
        out.append(info)
    _write_json(os.path.join(root, "scene_dataset.json"), {
        "metadata": {"name": "gwdata-synthetic-pd", "version": "1.0", "creator": "gwdata.synth",
                     "origin": "INTERNAL", "available_annotation_types": [6], "frame_per_second": 0.0,
                     "creation_date": "2024-01-01T00:00:00Z", "description": ""},
        "scene_splits": {k: {"filenames": v} for k, v in sorted(splits.items())}})
    return out


def _write_pd_scene(scene_dir, name, world, rig, t0, n, rate, cameras, names, timing, lidar, first_stem_s,
                    epoch_us, lidar_cfg, extrinsic_style, spec=None):
    box = T_egoRA_egoBox(world)
    inv_box = geometry.invert_se3(box)
    written = {c: names.get(c, c) for c in rig}
    cams_box = [(written[c], cam, inv_box @ cam.T_ego_cam, None) for c, cam in rig.items()]
    if extrinsic_style != "dgp":
        cams_box = [(n_, cam, T, pose_json(T, style=extrinsic_style)) for n_, cam, T, _ in cams_box]
    T_box_lidar = geometry.make_se3(np.eye(3), PD_LIDAR[1])
    calib = _calibration_json(cams_box, [(PD_LIDAR[0], T_box_lidar, None)])
    calib_key = _sha1(json.dumps(calib, sort_keys=True))
    _write_json(os.path.join(scene_dir, "calibration", f"{calib_key}.json"), calib)
    onto = {"items": [{"name": "Sky", "id": 29, "color": {"r": 70, "g": 130, "b": 180}, "isthing": False,
                       "supercategory": ""}]}
    onto_key = _sha1(json.dumps(onto))
    _write_json(os.path.join(scene_dir, "ontology", f"{onto_key}.json"), onto)
    t_world = t0 + np.arange(n) / rate
    stems = [stem_for(first_stem_s + i / rate) for i in range(n)]
    stamps = [epoch_us + int(round(i * 1e6 / rate)) for i in range(n)]
    T_map_egoRA = T_MAP_WORLD @ world.T_world_ego(t_world)
    samples, data = [], []
    keys = {(c, i): _sha1(f"{name}/{c}/{i}") for c in cameras for i in range(n)}
    for i in range(n):
        sid = _drop_zeros({"log": "", "name": "", "index": str(i) if i else 0})
        if timing == "timestamp":
            sid["timestamp"] = rfc3339(stamps[i])
        datum_keys = []
        for c in cameras:
            cam, wname = rig[c], written[c]
            rgb, depth = world.render(cam, float(t_world[i]))
            rgb_rel = f"rgb/{wname}/{stems[i]}.png"
            depth_rel = f"depth/{wname}/{stems[i]}.npz"
            _write_rgba(os.path.join(scene_dir, rgb_rel), rgb)
            _write_depth(os.path.join(scene_dir, depth_rel), depth, _depth_scale(spec or {}, i))
            key = keys[(c, i)]
            datum_keys.append(key)
            image = {"filename": rgb_rel, "height": cam.height, "width": cam.width, "channels": 4,
                     "annotations": {"6": depth_rel, "11": f"back_motion_vectors_2d/{wname}/{stems[i]}.png"},
                     "metadata": {}, "pose": pose_json(T_map_egoRA[i] @ cam.T_ego_cam, negate=bool(i % 2))}
            did = _drop_zeros({"name": wname, "index": str(i) if i else 0})
            if timing == "timestamp":
                did["timestamp"] = rfc3339(stamps[i])
            data.append({"id": did, "key": key, "next_key": keys.get((c, i + 1), ""),
                         "prev_key": keys.get((c, i - 1), ""), "datum": {"image": image}})
        if lidar:
            ch, az = lidar_cfg
            pts = world.lidar_sweep(box @ T_box_lidar, float(t_world[i]), channels=ch, azimuth_steps=az)
            rel = f"point_cloud/{PD_LIDAR[0]}/{stems[i]}.npz"
            os.makedirs(os.path.join(scene_dir, os.path.dirname(rel)), exist_ok=True)
            # pd-sdk writes structured arrays, TRI code plain (N, C): both occur
            arr = _structured_points(pts) if i % 2 == 0 else pts[:, :4].astype(np.float32)
            np.savez_compressed(os.path.join(scene_dir, rel), data=arr)
            key = _sha1(f"{name}/{PD_LIDAR[0]}/{i}")
            datum_keys.append(key)
            did = _drop_zeros({"name": PD_LIDAR[0], "index": str(i) if i else 0})
            data.append({"id": did, "key": key, "next_key": "", "prev_key": "", "datum": {"point_cloud": {
                "filename": rel, "point_format": ["X", "Y", "Z", "INTENSITY"], "annotations": {},
                "pose": pose_json(T_map_egoRA[i] @ box @ T_box_lidar)}}})
        samples.append({"id": sid, "datum_keys": datum_keys, "calibration_key": calib_key, "metadata": {}})
    scene = {"name": name, "description": "", "log": "", "samples": samples, "data": data,
             "metadata": {"PD": {"@type": "type.googleapis.com/dgp.proto.ParallelDomainSceneMetadata",
                                 "time_of_day": "DAYTIME", "fog_intensity": 0.0}},
             "ontologies": {"2": onto_key}, "creation_date": "2024-01-01T00:00:00Z", "statistics": {}}
    blob = json.dumps(scene, indent=1)
    scene_json = os.path.join(scene_dir, f"scene_{_sha1(blob)}.json")
    with open(scene_json, "w") as f:
        f.write(blob)
    return {"name": name, "dir": scene_dir, "scene_json": scene_json,
            "calibration": os.path.join(scene_dir, "calibration", f"{calib_key}.json"), "t_world": t_world,
            "stems": stems, "time_source": timing,
            "timestamps_us": stamps if timing == "timestamp" else [int(s) * 10_000 for s in stems],
            "cameras": {written[c]: rig[c] for c in cameras},
            "T_ego_cam_box": {written[c]: inv_box @ rig[c].T_ego_cam for c in cameras}}


# --------------------------------------------------------------------------------------------------------------
# RealDriveSim


def realdrivesim_rig(world=World, scale: float = 1.0) -> tuple:
    """(PinholeCamera in the World rig frame, T_egoBox_cam) of CS_FRONT with the real calibration's extrinsic."""
    cam = realdrivesim_camera(scale)
    q = RDS_CALIB_QUAT
    R = geometry.quat_wxyz_to_matrix([q["qw"], q["qx"], q["qy"], q["qz"]])
    T_box_cam = geometry.make_se3(R, RDS_CALIB_XYZ)
    cam = PinholeCamera(cam.name, cam.K, cam.width, cam.height, T_egoRA_egoBox(world) @ T_box_cam)
    return cam, T_box_cam


def write_realdrivesim(root, world, scenes=1, scale=0.125, n_frames=20, rate_hz=2.0, first_stem_s=0.25, t0=2.0,
                       scene_spacing_s=12.0, batch="", rgb_nesting="rgb/rgb", depth_nesting="depth",
                       seg_nesting="semantic_segmentation_2d", calibration_layout="scene_dir"):
    """Write a RealDriveSim tree (modality first): rgb/rgb/scene_X/CS_FRONT/<stem>.png, depth/scene_X/CS_FRONT/
    <stem>.npz, semantic_segmentation_2d/scene_X/CS_FRONT/<stem>.png (R = 29 on sky; other pixels 0 = not
    labelled), annotations_2d/<batch>/scene_X/CS_FRONT/<stem>_<hash>.json, calibration/scene_X/<sha1>.json and,
    per scene, optionally a DGP scene JSON ROOT/scene_X/scene_<sha1>.json.

    Args:
        scenes: count or list of dicts overriding: name, t0, n_frames, rate_hz, poses ('scene_json' = scene JSON
            with datum poses and sample timestamps; 'scene_json_no_pose' = scene JSON without poses; 'none' = no
            scene JSON), timing ('timestamp' | 'stem', for scene JSON variants), and the unit fault
            depth_scale / depth_scale_frames (:func:`_depth_scale`).
        scale: of the 2048x1024 CS_FRONT (0.125 -> 256x128, K scaled under the pixel-centre rule).
        batch: optional batch folder above every modality root (e.g. 'normal').
        calibration_layout: 'scene_dir' (calibration/scene_X/<sha1>.json), 'scene_file'
            (calibration/scene_X.json) or 'shared' (one calibration/<sha1>.json).
    Returns:
        per-scene dicts: name, t_world, stems, timestamps_us, time_source, poses, camera (World rig frame),
        T_ego_cam_box, rgb_dir, depth_dir, calibration, scene_json (or None).
    """
    specs = [{} for _ in range(scenes)] if isinstance(scenes, int) else [dict(s) for s in scenes]
    cam, T_box_cam = realdrivesim_rig(world, scale)
    base = os.path.join(root, batch) if batch else root
    ext_cam = {"translation": _drop_zeros(dict(zip("xyz", RDS_CALIB_XYZ))), "rotation": dict(RDS_CALIB_QUAT)}
    lidars = [(n, geometry.make_se3(T_box_cam[:3, :3], xyz),
               {"translation": _drop_zeros(dict(zip("xyz", xyz))), "rotation": dict(RDS_CALIB_QUAT)})
              for n, xyz in RDS_LIDARS.items()]
    calib = _calibration_json([("CS_FRONT", cam, T_box_cam, ext_cam)], lidars)
    calib_key = _sha1(json.dumps(calib, sort_keys=True))
    _write_json(os.path.join(root, "class_mapping.json"),
                {str(v): k for k, v in {"Car": 5, "Pedestrian": 22, "Bicycle": 1, "Sky": 29}.items()})
    if calibration_layout == "shared":
        _write_json(os.path.join(base, "calibration", f"{calib_key}.json"), calib)
    out = []
    for k, spec in enumerate(specs):
        name = spec.get("name", f"scene_{k + 1:06d}")
        n = spec.get("n_frames", n_frames)
        rate = spec.get("rate_hz", rate_hz)
        poses = spec.get("poses", "scene_json")
        timing = spec.get("timing", "timestamp") if poses != "none" else "stem"
        t_world = spec.get("t0", t0 + k * scene_spacing_s) + np.arange(n) / rate
        stems = [stem_for(first_stem_s + i / rate) for i in range(n)]
        epoch = PD4D_EPOCH_US + 3_600_000_000 + k * 60_000_000
        stamps = [epoch + int(round(i * 1e6 / rate)) for i in range(n)]
        rgb_dir = os.path.join(base, rgb_nesting, name, "CS_FRONT")
        depth_dir = os.path.join(base, depth_nesting, name, "CS_FRONT")
        seg_dir = os.path.join(base, seg_nesting, name, "CS_FRONT")
        box_dir = os.path.join(root, "annotations_2d", batch or "normal", name, "CS_FRONT")
        if calibration_layout == "scene_dir":
            calib_path = os.path.join(base, "calibration", name, f"{calib_key}.json")
        elif calibration_layout == "scene_file":
            calib_path = os.path.join(base, "calibration", f"{name}.json")
        else:
            calib_path = os.path.join(base, "calibration", f"{calib_key}.json")
        if calibration_layout != "shared":
            _write_json(calib_path, calib)
        samples, data = [], []
        T_map_egoRA = T_MAP_WORLD @ world.T_world_ego(t_world)
        for i in range(n):
            t = float(t_world[i])
            rgb, depth = world.render(cam, t)
            _write_rgba(os.path.join(rgb_dir, f"{stems[i]}.png"), rgb)
            _write_depth(os.path.join(depth_dir, f"{stems[i]}.npz"), depth, _depth_scale(spec, i))
            seg = np.zeros(depth.shape + (4,), np.uint8)
            seg[..., 3] = 255
            seg[~np.isfinite(depth), 2] = RDS_SKY_CLASS  # BGRA in OpenCV: class id in the R channel
            os.makedirs(seg_dir, exist_ok=True)
            cv2.imwrite(os.path.join(seg_dir, f"{stems[i]}.png"), seg)
            _write_json(os.path.join(box_dir, f"{stems[i]}_{_sha1(name + stems[i])[:12]}.json"),
                        _boxes_2d(world, cam, t))
            key = _sha1(f"{name}/CS_FRONT/{i}")
            image = {"filename": f"rgb/CS_FRONT/{stems[i]}.png", "height": cam.height, "width": cam.width,
                     "channels": 4, "annotations": {"6": f"depth/CS_FRONT/{stems[i]}.npz"}, "metadata": {}}
            if poses == "scene_json":
                image["pose"] = pose_json(T_map_egoRA[i] @ cam.T_ego_cam, negate=bool(i % 2))
            sid = _drop_zeros({"log": "", "name": "", "index": str(i) if i else 0})
            if timing == "timestamp":
                sid["timestamp"] = rfc3339(stamps[i])
            data.append({"id": _drop_zeros({"name": "CS_FRONT", "index": str(i) if i else 0}), "key": key,
                         "next_key": _sha1(f"{name}/CS_FRONT/{i + 1}") if i + 1 < n else "",
                         "prev_key": _sha1(f"{name}/CS_FRONT/{i - 1}") if i else "", "datum": {"image": image}})
            samples.append({"id": sid, "datum_keys": [key], "calibration_key": calib_key, "metadata": {}})
        scene_json = None
        if poses != "none":
            blob = json.dumps({"name": name, "description": "", "log": "", "samples": samples, "data": data,
                               "metadata": {}, "ontologies": {}, "statistics": {}}, indent=1)
            scene_json = os.path.join(base, name, f"scene_{_sha1(blob)}.json")
            os.makedirs(os.path.dirname(scene_json), exist_ok=True)
            with open(scene_json, "w") as f:
                f.write(blob)
        out.append({"name": f"{batch}/{name}" if batch else name, "t_world": t_world, "stems": stems,
                    "time_source": timing, "poses": poses,
                    "timestamps_us": stamps if timing == "timestamp" else [int(s) * 10_000 for s in stems],
                    "camera": cam, "T_ego_cam_box": T_box_cam, "rgb_dir": rgb_dir, "depth_dir": depth_dir,
                    "calibration": calib_path, "scene_json": scene_json})
    return out


# --------------------------------------------------------------------------------------------------------------
# Truth helpers for tests: converted clips back into World terms


def camera_from_clip(clip, i: int, world=World) -> PinholeCamera:
    """The output camera of frame i of a converted PD/RDS clip, in the World rig frame (rear-axle ego).

    The clip stores K_out, image_hw and T_ego_cam in PD's box-bottom ego frame; T_egoRA_cam = T_egoRA_egoBox @ that.
    """
    H, W = clip["meta"]["image_hw"]
    T = T_egoRA_egoBox(world) @ np.asarray(clip["T_ego_cam"][i], np.float64)
    return PinholeCamera(clip["meta"]["camera"], np.asarray(clip["intrinsics"][i], np.float64), W, H, T)


def box_origin_motion(world, t, h: float = 1e-3) -> dict:
    """Exact ego motion at PD's box-bottom origin (rigid-body transfer of World.ego_state from the rear axle).

    v_box = v + w x r, a_box = a + alpha x r + w x (w x r) with r = (rear_axle_to_centre, 0, 0) in the heading frame;
    alpha (yaw acceleration) by a central difference of the exact yaw rate.
    """
    r = world.rear_axle_to_centre
    s = world.ego_state(t)
    w = s["yaw_rate"]
    alpha = (world.ego_state(t + h)["yaw_rate"] - world.ego_state(t - h)["yaw_rate"]) / (2 * h)
    return {"vx": s["vx"], "vy": s["vy"] + w * r, "ax": s["ax"] - w * w * r, "ay": s["ay"] + alpha * r,
            "yaw_rate": w}

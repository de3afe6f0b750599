"""`gwdata convert paralleldomain`: TRI DGP scene datasets from Parallel Domain, incl. ParallelDomain-4D.

Reads ``scene_dataset.json`` (or, without one, every ``scene_*/scene_*.json`` under ROOT) through the shared DGP
reader (:mod:`gwdata.sources.dgp`). Per camera and sample one :class:`FrameRecord`:

- image: the datum's ``filename`` (RGBA PNG, alpha dropped), falling back to ``rgb/<camera>/<stem>.png``;
- dense depth: the datum's depth annotation (kind resolved from the folder name; id 6 as a hint), falling back to
  ``depth/<camera>/<stem>.npz``; raw float32 metres, planar z; the assembly zeroes non-finite, <= 0 and
  beyond ``--max-depth`` values (PD stores sky as huge distances);
- K / T_ego_cam: ``calibration/<sample.calibration_key>.json`` (extrinsic = camera -> ego);
- pose: T_world_ego = T_world_cam (datum pose) @ inv(T_ego_cam), float64 (PD world is km-scale);
- time: sample timestamps (RFC 3339 -> Unix us) when present and strictly increasing, else the file stems
  (centiseconds since the scene start); the clip assembly picks frames at the clip step from those times;
- ego status: vx, vy, ax, ay and yaw rate by finite differences of the poses (DGP stores no velocity or IMU);
  steering is unknown (NaN); the command is left to the assembly's documented trajectory rule
  (geometry.driving_command_from_trajectory: lateral offset 20 m along the future path, +-2 m), 'unknown'
  when the trajectory is.

The ego origin is the bottom centre of the ego box (``box_bottom_centre``), not the rear axle. Cameras: the
default is ``yaw-0`` (PD-4D's forward ego camera) when the scene has it, otherwise the calibration camera whose
optical axis is closest to ego +x; ``--cameras all`` takes every camera with images; sensors with zero
intrinsics are LiDARs and never become streams.
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import BadInput, SkipScene
from . import dgp
from .base import FrameRecord, SceneData, SceneTask, Source, SourceInfo, fill_motion_from_poses, unknown_signals

PD4D_CAMERAS = tuple(f"camera{i}" for i in range(16)) + ("yaw-60", "yaw-0", "yaw-neg-60")
DEFAULT_CAMERA = "yaw-0"
SUPPORTED_MODELS = (0,)  # pinhole / Brown-Conrady; fisheye models 1, 3 and orthographic 6 are not supported


def parse_cameras(value):
    """--cameras value -> None (default camera), 'all', or a list of names."""
    if value is None or str(value).strip() == "":
        return None
    if str(value).strip().lower() == "all":
        return "all"
    return [c.strip() for c in str(value).split(",") if c.strip()]


class ParallelDomainSource(Source):
    info = SourceInfo(
        name="paralleldomain", version="1", ego_origin="box_bottom_centre", depth_kind="dense",
        default_camera=DEFAULT_CAMERA, cameras=PD4D_CAMERAS,
        description="ParallelDomain / TRI DGP scene datasets (e.g. ParallelDomain-4D)")

    def __init__(self, root, options):
        super().__init__(root, options)
        self._listing = None

    # ------------------------------------------------------------------------------------------ parent side

    def _discover(self):
        if self._listing is not None:
            return self._listing
        root = os.path.abspath(self.root)
        notes = []
        ds = dgp.find_scene_dataset(root)
        if ds is not None:
            entries = dgp.read_scene_dataset(ds)
            notes.append(f"paralleldomain: scenes from {os.path.relpath(ds, root)}")
        else:
            entries = []
            bare = []
            for name in sorted(os.listdir(root)):
                d = os.path.join(root, name)
                if not (name.startswith("scene_") and os.path.isdir(d)):
                    continue
                found = dgp.find_scene_jsons(d)
                if found:
                    entries.append(("", found[0]))
                else:
                    bare.append(name)
            notes.append(f"paralleldomain: no scene_dataset.json; found {len(entries)} scene folders with a "
                         "scene JSON")
            if bare:
                notes.append(f"paralleldomain: {len(bare)} scene folders have no scene_*.json and are not "
                             f"converted (poses and calibration keys live there), e.g. {bare[0]}")
        want = self.options.get("split")
        if want and str(want).lower() != "all":
            w = dgp.SPLIT_NAMES.get(str(want), str(want).lower())
            entries = [e for e in entries if e[0] == w]
        tasks = []
        for split, path in entries:
            scene_dir = os.path.dirname(path)
            name = os.path.relpath(scene_dir, root).replace(os.sep, "/")
            tasks.append(SceneTask(scene=name, payload={"scene_json": path, "split": split}))
        notes.append("paralleldomain: poses from the image datums' sensor->world pose; ego origin = bottom centre "
                     "of the ego box; velocity/acceleration/yaw rate by finite differences, steering unknown")
        self._listing = (tasks, notes)
        return self._listing

    def startup_notes(self) -> list:
        return list(self._discover()[1])

    def list_scenes(self) -> list:
        return list(self._discover()[0])

    # ------------------------------------------------------------------------------------------ worker side

    @classmethod
    def load_scene(cls, task: SceneTask, options: dict) -> SceneData:
        path = task.payload["scene_json"]
        if not os.path.isfile(path):
            raise BadInput("scene JSON listed in the scene dataset is missing", path)
        scene = dgp.read_scene(path)
        scene_dir = os.path.dirname(path)
        calib_cache = {}

        def calibration(key):
            if key not in calib_cache:
                p = os.path.join(scene_dir, "calibration", f"{key}.json")
                calib_cache[key] = (p, dgp.read_calibration(p))
            return calib_cache[key]

        if not scene.samples:
            raise SkipScene(f"scene {task.scene} has no samples", path)
        first_calib_path, first_calib = calibration(scene.samples[0].calibration_key)
        with_images = scene.sensors()
        cameras = _choose_cameras(parse_cameras(options.get("cameras")), with_images, first_calib,
                                  first_calib_path, path)
        notes = []
        if options.get("cameras") in (None, "") and cameras != [DEFAULT_CAMERA]:
            notes.append(f"no {DEFAULT_CAMERA} camera: default camera {cameras[0]} (optical axis closest to ego +x)")
        streams = {}
        time_source = "timestamp"
        for cam in cameras:
            frames, src, cam_notes = _camera_stream(task.scene, scene, scene_dir, cam, calibration, path)
            notes.extend(cam_notes)
            if frames:
                streams[cam] = frames
                time_source = src
        if not streams:
            raise SkipScene(f"no frames of camera(s) {', '.join(cameras)}", path)
        return SceneData(scene=task.scene, streams=streams, split=task.payload.get("split", ""),
                         time_source=time_source, notes=notes)

    @classmethod
    def read_image(cls, path) -> np.ndarray:
        return dgp.read_rgb(path)

    @classmethod
    def read_depth(cls, path) -> np.ndarray:
        return dgp.read_depth_npz(path)


def _choose_cameras(want, with_images, calib, calib_path, scene_path) -> list:
    """Stream cameras: the default (yaw-0, else the most forward calibrated camera), 'all', or the named ones.

    A camera with images but no calibration entry is BadInput naming the calibration file.
    """
    def check(name):
        if name not in calib:
            raise BadInput(f"calibration has no entry for camera {name} (has: {', '.join(calib)})", calib_path)
        return not calib[name].is_lidar

    if want is None:
        if DEFAULT_CAMERA in with_images:
            check(DEFAULT_CAMERA)
            return [DEFAULT_CAMERA]
        best = dgp.forward_camera(calib, [n for n in with_images if check(n)])
        if best is None:
            raise SkipScene("scene has no camera images", scene_path)
        return [best]
    if want == "all":
        cams = [n for n in with_images if check(n)]
        if not cams:
            raise SkipScene("scene has no camera images", scene_path)
        return cams
    out = []
    for name in want:
        if name not in with_images:
            continue
        if not check(name):
            raise SkipScene(f"{name} has zero intrinsics (a lidar), not a camera", calib_path)
        out.append(name)
    if not out:
        raise SkipScene(f"scene has no images of camera(s) {', '.join(want)} (has: {', '.join(with_images)})",
                        scene_path)
    return out


def _camera_stream(scene_name, scene, scene_dir, cam, calibration, scene_path):
    """FrameRecords of one camera in time order, its time source and notes."""
    rows = []
    for s in scene.samples:
        datum = s.images.get(cam)
        if datum is None:
            continue
        calib_path, calib = calibration(s.calibration_key)
        c = calib.get(cam)
        if c is None:
            raise BadInput(f"calibration has no entry for camera {cam} (has: {', '.join(calib)})", calib_path)
        if c.camera_model not in SUPPORTED_MODELS:
            raise SkipScene(f"camera {cam} uses camera model fisheye={c.camera_model}; only pinhole is supported",
                            calib_path)
        rows.append((s, datum, c))
    if not rows:
        return [], "timestamp", [f"{cam}: no images"]
    stems = [d.stem for _, d, _ in rows]
    stamps = [s.timestamp_us if s.timestamp_us is not None else d.timestamp_us for s, d, _ in rows]
    order = _time_order(stamps, stems)
    rows = [rows[i] for i in order]
    stems = [stems[i] for i in order]
    stamps = [stamps[i] for i in order]
    times, time_source, note = dgp.stream_times(stamps, stems, scene_path)
    notes = [f"{cam}: {note}"] if note else []
    frames, no_depth, no_pose = [], 0, 0
    for (s, d, c), t, stem in zip(rows, times, stems):
        image_path = _resolve(scene_dir, d.filename, os.path.join("rgb", cam, f"{stem}.png"))
        rel_depth = d.annotations.get(dgp.DEPTH)
        depth_path = _resolve(scene_dir, rel_depth, os.path.join("depth", cam, f"{stem}.npz"))
        no_depth += not os.path.exists(depth_path)
        T_world_ego = dgp.ego_pose(d.T_world_sensor, c.T_ego_sensor)
        no_pose += T_world_ego is None
        frames.append(FrameRecord(
            token=stem, timestamp_us=int(t), image_path=image_path, K=c.K.copy(), T_ego_cam=c.T_ego_sensor.copy(),
            T_world_ego=T_world_ego, image_hw=(d.height, d.width) if d.height > 0 and d.width > 0 else None,
            distortion=c.distortion, depth_path=depth_path, signals=unknown_signals()))
    fill_motion_from_poses(frames)
    if no_depth:
        notes.append(f"{cam}: {no_depth} of {len(frames)} frames have no depth file (those frames are flagged)")
    if no_pose:
        notes.append(f"{cam}: {no_pose} of {len(frames)} image datums carry no pose (pose flagged unavailable)")
    gap = dgp.spacing_note(times)
    if gap:
        notes.append(f"{cam}: {gap}")
    return frames, time_source, notes


def _time_order(stamps, stems) -> list:
    """Frame order: by timestamp when every frame has one, else by numeric stem, else as listed."""
    idx = list(range(len(stems)))
    if all(t is not None for t in stamps):
        return sorted(idx, key=lambda i: stamps[i])
    if all(dgp.stem_time_us(s) is not None for s in stems):
        return sorted(idx, key=lambda i: int(stems[i]))
    return idx


def _resolve(scene_dir, stored, fallback) -> str:
    """A file path: the stored relative path first, the folder convention when that does not exist."""
    if stored:
        p = os.path.normpath(os.path.join(scene_dir, stored))
        if os.path.exists(p):
            return p
    fb = os.path.normpath(os.path.join(scene_dir, fallback))
    if os.path.exists(fb) or not stored:
        return fb
    return os.path.normpath(os.path.join(scene_dir, stored))

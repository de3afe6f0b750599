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
intrinsics are LiDARs and never become streams. With the default or ``all``, a camera that cannot be used (no
calibration entry, a fisheye model) is left out with a scene note, and the scene fails only when no camera is left;
a camera named in ``--cameras`` that cannot be used fails the scene.

Downloaded files are untrusted: a file name or calibration key in the scene JSON that is absolute or leads out of
the scene folder fails the scene (BadInput naming the scene JSON); a non-finite pose fails it naming the file and
the datum or sensor.
"""

from __future__ import annotations

import os

from ..errors import BadInput, SkipScene
from ..paths import inside
from . import dgp
from .base import (FrameRecord, SceneData, SceneTask, SourceInfo, fill_motion_from_poses, split_camera_option,
                   unknown_signals)

PD4D_CAMERAS = tuple(f"camera{i}" for i in range(16)) + ("yaw-60", "yaw-0", "yaw-neg-60")
DEFAULT_CAMERA = "yaw-0"
SUPPORTED_MODELS = (0,)  # pinhole / Brown-Conrady; fisheye models 1, 3 and orthographic 6 are not supported


class ParallelDomainSource(dgp.DGPSource):
    info = SourceInfo(
        name="paralleldomain", version="1", ego_origin="box_bottom_centre", depth_kind="dense",
        default_camera=DEFAULT_CAMERA, cameras=PD4D_CAMERAS,
        description="ParallelDomain / TRI DGP scene datasets (such as ParallelDomain-4D)")

    split_help = ("Split of scene_dataset.json to convert: train, val, test, train_overfit or 'all' "
                  "(default: all; a root without scene_dataset.json has no splits: leave --split out).")
    cameras_help = ("Camera name (e.g. yaw-0, yaw-60, camera0), comma-separated list, or 'all' (default: yaw-0, "
                    "else the camera whose optical axis is closest to the ego's forward axis).")

    # ------------------------------------------------------------------------------------------ parent side

    def _discover(self):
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
        return tasks, notes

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
                if "/" in key or "\\" in key:
                    raise BadInput(f"calibration_key {key!r} is not a plain file name; refused", path)
                p = os.path.join(scene_dir, "calibration", f"{key}.json")
                calib_cache[key] = (p, dgp.read_calibration(p))
            return calib_cache[key]

        if not scene.samples:
            raise SkipScene(f"scene {task.scene} has no samples", path)
        cameras, notes = _choose_cameras(split_camera_option(options.get("cameras")), scene, calibration, path)
        streams = {}
        time_source = "timestamp"
        for cam in cameras:
            frames, src, cam_notes = _camera_stream(scene, scene_dir, cam, calibration, path)
            notes.extend(cam_notes)
            if frames:
                streams[cam] = frames
                time_source = src
        if not streams:
            raise SkipScene(f"no frames of camera(s) {', '.join(cameras)}", path)
        return SceneData(scene=task.scene, streams=streams, split=task.payload.get("split", ""),
                         time_source=time_source, notes=notes)


def _camera_check(cam, scene, calibration):
    """(calibration entry at the camera's first image, None) when every sample holding an image of ``cam`` has a
    pinhole entry for it; else (None, the error naming that sample's calibration file)."""
    first = None
    for s in scene.samples:
        if cam not in s.images:
            continue
        calib_path, calib = calibration(s.calibration_key)
        c = calib.get(cam)
        if c is None:
            return None, BadInput(f"calibration has no entry for camera {cam} (has: {', '.join(calib)})", calib_path)
        if c.is_lidar:
            return None, SkipScene(f"{cam} has zero intrinsics (a lidar), not a camera", calib_path)
        if c.camera_model not in SUPPORTED_MODELS:
            return None, SkipScene(f"camera {cam} uses camera model fisheye={c.camera_model}; only pinhole is "
                                   "supported", calib_path)
        first = first or c
    return first, None


def _choose_cameras(want, scene, calibration, scene_path):
    """(stream cameras, notes): the default (yaw-0, else the most forward usable camera), 'all', or the named ones.

    Sensors with zero intrinsics in the first sample's calibration are LiDARs and never streams. With the default
    or 'all', a camera that cannot be used (no calibration entry, unsupported model) is skipped with a note; the
    scene fails with the first such error only when no camera is left. A named camera that cannot be used fails
    the scene (BadInput naming the calibration file when it has no entry there).
    """
    with_images = scene.sensors()
    first = calibration(scene.samples[0].calibration_key)[1]
    if want is not None and want != "all":
        out = []
        for name in want:
            if name not in with_images:
                continue
            err = _camera_check(name, scene, calibration)[1]
            if err is not None:
                raise err
            out.append(name)
        if not out:
            raise SkipScene(f"scene has no images of camera(s) {', '.join(want)} (has: {', '.join(with_images)})",
                            scene_path)
        return out, []
    candidates = [n for n in with_images if not (n in first and first[n].is_lidar)]
    if want is None and DEFAULT_CAMERA in candidates:  # tried first; the others only when it cannot be used
        candidates = [DEFAULT_CAMERA] + [n for n in candidates if n != DEFAULT_CAMERA]
    usable, errors = {}, []
    for n in candidates:
        entry, err = _camera_check(n, scene, calibration)
        if err is not None:
            errors.append(err)
            continue
        usable[n] = entry
        if want is None and n == DEFAULT_CAMERA:
            break
    if not usable:
        if errors:
            raise errors[0]
        raise SkipScene("scene has no camera images", scene_path)
    notes = [f"camera skipped: {e}" for e in errors]
    if want == "all" or DEFAULT_CAMERA in usable:
        return list(usable), notes
    best = dgp.forward_camera(usable, list(usable)) or next(iter(usable))
    why = f"{DEFAULT_CAMERA} cannot be used" if DEFAULT_CAMERA in with_images else f"no {DEFAULT_CAMERA} camera"
    notes.append(f"{why}: default camera {best} (optical axis closest to ego +x)")
    return [best], notes


def _camera_stream(scene, scene_dir, cam, calibration, scene_path):
    """FrameRecords of one camera (checked by :func:`_camera_check`) in time order, its time source and notes."""
    rows = [(s, s.images[cam], calibration(s.calibration_key)[1][cam]) for s in scene.samples if cam in s.images]
    if not rows:
        return [], "timestamp", [f"{cam}: no images"]
    stems = [d.stem for _, d, _ in rows]
    stamps = [s.timestamp_us if s.timestamp_us is not None else d.timestamp_us for s, d, _ in rows]
    order = dgp.time_order(stamps, stems)
    rows = [rows[i] for i in order]
    stems = [stems[i] for i in order]
    stamps = [stamps[i] for i in order]
    times, time_source, note = dgp.stream_times(stamps, stems, scene_path)
    notes = [f"{cam}: {note}"] if note else []
    frames, no_depth, no_pose = [], 0, 0
    for (s, d, c), t, stem in zip(rows, times, stems):
        image_path = _resolve(scene_dir, d.filename, os.path.join("rgb", cam, f"{stem}.png"), scene_path)
        rel_depth = d.annotations.get(dgp.DEPTH)
        depth_path = _resolve(scene_dir, rel_depth, os.path.join("depth", cam, f"{stem}.npz"), scene_path)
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


def _inside(scene_dir, rel, scene_path) -> str:
    """``rel`` (a file name stored in the scene JSON) joined to the scene folder; BadInput naming the scene JSON when
    it is absolute or leads out of the folder (downloaded files are untrusted)."""
    return inside(scene_dir, rel, scene_path, "stored file name", error=BadInput, root_name="the scene folder")


def _resolve(scene_dir, stored, fallback, scene_path) -> str:
    """A file path in the scene folder: the stored relative path first, the folder convention when that does not
    exist (see :func:`_inside` for refused names)."""
    p = _inside(scene_dir, stored, scene_path) if stored else None
    if p is not None and os.path.exists(p):
        return p
    fb = _inside(scene_dir, fallback, scene_path)
    if os.path.exists(fb) or p is None:
        return fb
    return p

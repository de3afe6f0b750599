"""RealDriveSim (Parallel Domain's synthetic front-camera dataset): `gwdata convert realdrivesim`.

Format facts (partly unknown): shared/formats/realdrivesim.md. The supported layout (sheet section 6.5):

- modality roots under ROOT: ``rgb/``, ``depth/``, ``semantic_segmentation_2d/``, ``calibration/``, each possibly
  doubled (``rgb/rgb/``) or under a batch folder (``normal/``, ``adverse_1/`` ...); the tree depth is not
  hard-coded: under a modality root every ``scene_XXXXXX`` folder holding ``CS_FRONT/`` is a scene;
- frames keyed by (scene, stem) and joined across modalities (``rgb/.../CS_FRONT/<stem>.png``,
  ``depth/.../CS_FRONT/<stem>.npz``); frames lacking depth are reported in the scene notes and flagged;
- calibration ``calibration/scene_XXXXXX/<any>.json``, ``calibration/scene_XXXXXX.json``, or a single
  ``calibration/<any>.json`` shared by all scenes; any JSON parsing as a DGP SampleCalibration, entry CS_FRONT;
- optional poses: a DGP scene JSON at ``ROOT/[<batch>/]scene_XXXXXX/scene_<sha1>.json`` whose CS_FRONT image datums
  carry ``pose`` (T_world_cam); T_world_ego = T_world_cam @ inv(T_ego_cam). Without one (or with pose-less
  datums) frames get ``T_world_ego = None``: the assembly then writes rel_pose, pose_enc, T_cur_ego, trajectory
  and ego status as unavailable (NaN, flags False). Poses are never guessed.

Timing: scene-JSON sample timestamps when present and strictly increasing, else t = int(stem) / 100 s (PD's
centisecond rule, assumed for RDS: unverified); non-uniform spacing is noted. Never a fixed rate.
Depth: npz ``data`` float32 metres, treated as planar z (likely, unverified); huge sky values are zeroed by the
assembly's ``--max-depth`` cap. Ego motion by finite differences of real poses only; steering unknown (NaN); the
command is left to the assembly's documented trajectory rule (unknown without poses). Ego origin: PD's bottom
centre of the ego box (assumed for RDS, unverified).
"""

from __future__ import annotations

import os
import re

from ..errors import BadInput, SkipScene
from . import dgp
from .base import FrameRecord, SceneData, SceneTask, SourceInfo, fill_motion_from_poses, unknown_signals

CAMERA = "CS_FRONT"
SCENE_DIR = re.compile(r"^scene_\d{6}$")
MODALITIES = ("rgb", "depth", "semantic_segmentation_2d", "calibration")
MAX_WALK_DEPTH = 6  # folder levels searched below ROOT for modality roots and scene folders


def _batch_of(parts) -> str:
    """Batch prefix of a folder path (its components without modality names), '' when none."""
    return "/".join(p for p in parts if p not in MODALITIES)


def discover(root) -> dict:
    """Walk ROOT once, stopping at scene folders. Returns
    {"rgb"|"depth"|"semantic_segmentation_2d": {(batch, scene): CS_FRONT dir},
     "calibration": {(batch, scene): [json, ...]}, "calibration_shared": {batch: [json, ...]},
     "scene_json": {(batch, scene): [json, ...]}}.
    """
    found = {m: {} for m in MODALITIES}
    found["calibration_shared"] = {}
    found["scene_json"] = {}

    def walk(folder, parts):
        try:
            entries = sorted(os.scandir(folder), key=lambda e: e.name)
        except OSError:
            return
        modality = next((p for p in reversed(parts) if p in MODALITIES), None)
        for e in entries:
            if e.name.startswith("."):
                continue
            if e.is_dir():
                if SCENE_DIR.match(e.name):
                    key = (_batch_of(parts), e.name)
                    if modality == "calibration":
                        js = sorted(os.path.join(e.path, n) for n in os.listdir(e.path) if n.endswith(".json"))
                        found["calibration"].setdefault(key, []).extend(js)
                    elif modality is not None:
                        cam = os.path.join(e.path, CAMERA)
                        if os.path.isdir(cam):
                            found[modality].setdefault(key, cam)
                    else:
                        js = dgp.find_scene_jsons(e.path)
                        if js:
                            found["scene_json"].setdefault(key, []).extend(js)
                elif len(parts) < MAX_WALK_DEPTH:
                    walk(e.path, parts + (e.name,))
            elif modality == "calibration" and e.name.endswith(".json"):
                stem = e.name[:-5]
                if SCENE_DIR.match(stem):
                    found["calibration"].setdefault((_batch_of(parts), stem), []).append(e.path)
                else:
                    found["calibration_shared"].setdefault(_batch_of(parts), []).append(e.path)

    walk(os.path.abspath(root), ())
    return found


def _match(table: dict, batch: str, scene: str):
    """The entry of (batch, scene), else the batch-less one (a modality shared by every batch); never another
    batch's."""
    if (batch, scene) in table:
        return table[(batch, scene)]
    return table.get(("", scene))


def _shared_calibration(shared: dict, batch: str) -> list:
    """The single calibration JSON directly under this batch's calibration root, else under a batch-less one."""
    for b in (batch, ""):
        if len(shared.get(b, [])) == 1:
            return list(shared[b])
    return []


class RealDriveSimSource(dgp.DGPSource):
    info = SourceInfo(
        name="realdrivesim", version="1", ego_origin="box_bottom_centre", depth_kind="dense",
        default_camera=CAMERA, cameras=(CAMERA,),
        description="RealDriveSim (Parallel Domain, front camera CS_FRONT, dense depth)")

    split_help = "Batch folder to convert, e.g. normal or adverse_1 (default: every batch and batch-less scene)."
    cameras_help = "RealDriveSim has one camera, CS_FRONT ('all' means the same; default: CS_FRONT)."

    def _discover(self):
        cams = self.options.get("cameras")
        if cams not in (None, "", "all") and [c.strip() for c in str(cams).split(",")] != [CAMERA]:
            raise BadInput(f"RealDriveSim has only the camera {CAMERA}, not {cams!r}")
        f = discover(self.root)
        tasks, with_json = [], 0
        for (batch, scene), rgb_dir in sorted(f["rgb"].items()):
            name = f"{batch}/{scene}" if batch else scene
            calib = _match(f["calibration"], batch, scene) or _shared_calibration(f["calibration_shared"], batch)
            scene_json = _match(f["scene_json"], batch, scene)
            with_json += bool(scene_json)
            tasks.append(SceneTask(scene=name, payload={
                "rgb": rgb_dir, "depth": _match(f["depth"], batch, scene), "calibration": calib,
                "scene_json": scene_json[0] if scene_json else None, "batch": batch, "scene_dir": scene}))
        want = self.options.get("split")
        if want and str(want).lower() != "all":
            tasks = [t for t in tasks if t.payload["batch"] == str(want)]
            with_json = sum(1 for t in tasks if t.payload["scene_json"])
        n = len(tasks)
        notes = [f"realdrivesim: {n} scenes with {CAMERA} images under {self.root}"]
        if with_json == n and n:
            notes.append("realdrivesim: every scene has a DGP scene JSON: poses from its CS_FRONT datums "
                         "(T_world_ego = T_world_cam @ inv(T_ego_cam))")
        elif with_json == 0:
            notes.append("realdrivesim: no DGP scene JSON found: clips keep depth, point maps and intrinsics; "
                         "rel_pose, pose_enc, T_cur_ego, trajectory and ego status are marked unavailable "
                         "(never guessed); timing from file stems (centiseconds)")
        else:
            notes.append(f"realdrivesim: {with_json} of {n} scenes have a DGP scene JSON (poses); the other "
                         f"{n - with_json} are written with poses, trajectory and ego status marked unavailable")
        first = next((t.payload["scene_json"] for t in tasks if t.payload["scene_json"]), None)
        if first is not None:
            # one scene JSON is read here as a sample; pose-less ones are found and flagged per scene
            rel = os.path.relpath(first, self.root)
            try:
                has = any(d.T_world_sensor is not None for s in dgp.read_scene(first).samples
                          for d in s.images.values())
                notes.append(f"realdrivesim: sampled {rel}: its datums "
                             f"{'carry poses' if has else 'carry NO poses (such scenes are written pose-less)'}")
            except BadInput as e:  # that scene fails on its own later; the rest still converts
                notes.append(f"realdrivesim: sampled scene JSON unreadable: {e}")
        for b, paths in sorted(f["calibration_shared"].items()):
            if len(paths) > 1:
                notes.append(f"realdrivesim: {len(paths)} calibration JSONs directly under {b or 'the'} calibration "
                             "root: none is used as a shared calibration (ambiguous)")
        missing_depth = sum(1 for t in tasks if t.payload["depth"] is None)
        if missing_depth:
            notes.append(f"realdrivesim: {missing_depth} scenes have no depth folder and will be skipped")
        return tasks, notes

    # ------------------------------------------------------------------------------------------ worker side

    @classmethod
    def load_scene(cls, task: SceneTask, options: dict) -> SceneData:
        p = task.payload
        if p["depth"] is None:
            raise SkipScene(f"no depth/{p['scene_dir']}/{CAMERA} folder for this scene", p["rgb"])
        calib_path, cal = _calibration(p["calibration"], p["scene_dir"], p["rgb"])
        if cal.camera_model != 0:
            raise SkipScene(f"{CAMERA} uses camera model fisheye={cal.camera_model}; only pinhole is supported",
                            calib_path)
        rgb = _stems(p["rgb"], ".png")
        depth = _stems(p["depth"], ".npz")
        if not rgb:
            raise SkipScene("no CS_FRONT images", p["rgb"])
        notes = []
        lacking = sorted(set(rgb) - set(depth))
        if lacking:
            notes.append(f"{len(lacking)} of {len(rgb)} frames have no depth file (flagged), e.g. "
                         f"{os.path.join(p['depth'], lacking[0] + '.npz')}")
        extra = sorted(set(depth) - set(rgb))
        if extra:
            notes.append(f"{len(extra)} depth files have no image and are not used, e.g. {extra[0]}.npz")
        poses, stamps = {}, {}
        if p["scene_json"]:
            poses, stamps, json_notes = _scene_json_frames(p["scene_json"])
            notes.extend(json_notes)
        else:
            notes.append("no DGP scene JSON: poses, trajectory and ego status unavailable")
        names = sorted(rgb)
        stems = [names[i] for i in dgp.time_order([stamps.get(s) for s in names], names)]
        ts = [stamps.get(s) for s in stems]
        times, time_source, note = dgp.stream_times(ts if p["scene_json"] else [], stems,
                                                    p["scene_json"] or p["rgb"])
        if note:
            notes.append(note)
        gap = dgp.spacing_note(times)
        if gap:
            notes.append(gap)
        frames, n_pose = [], 0
        for stem, t in zip(stems, times):
            T_world_cam = poses.get(stem)
            T_world_ego = dgp.ego_pose(T_world_cam, cal.T_ego_sensor)
            n_pose += T_world_ego is not None
            frames.append(FrameRecord(
                token=stem, timestamp_us=int(t), image_path=rgb[stem], K=cal.K.copy(),
                T_ego_cam=cal.T_ego_sensor.copy(), T_world_ego=T_world_ego, distortion=cal.distortion,
                depth_path=depth.get(stem, os.path.join(p["depth"], f"{stem}.npz")), signals=unknown_signals()))
        if p["scene_json"] and n_pose < len(frames):
            notes.append(f"{len(frames) - n_pose} of {len(frames)} frames have no pose in the scene JSON (flagged)")
        fill_motion_from_poses(frames)
        return SceneData(scene=task.scene, streams={CAMERA: frames}, split=p.get("batch") or "",
                         time_source=time_source, notes=notes)


def _stems(folder, ext) -> dict:
    try:
        names = os.listdir(folder)
    except OSError:
        return {}
    return {n[:-len(ext)]: os.path.join(folder, n) for n in names if n.endswith(ext)}


def _calibration(candidates, scene_dir, where):
    """(path, SensorCalibration of CS_FRONT) from the first candidate JSON that is a SampleCalibration."""
    if not candidates:
        raise BadInput(f"no calibration JSON for {scene_dir} (looked for calibration/{scene_dir}/*.json, "
                       f"calibration/{scene_dir}.json or one shared calibration/*.json)", where)
    errors = []
    for path in candidates:
        try:
            cal = dgp.read_calibration(path)
        except BadInput as e:
            errors.append(e)
            continue
        if CAMERA in cal:
            if cal[CAMERA].is_lidar:
                raise BadInput(f"calibration entry {CAMERA} has zero intrinsics", path)
            return path, cal[CAMERA]
        errors.append(BadInput(f"calibration has no {CAMERA} entry (has: {', '.join(cal) or 'none'})", path))
    raise errors[0]


def _scene_json_frames(path):
    """{stem: T_world_cam} and {stem: timestamp_us} of the CS_FRONT datums of a DGP scene JSON, plus notes."""
    scene = dgp.read_scene(path)
    poses, stamps, notes = {}, {}, []
    n = 0
    for s in scene.samples:
        d = s.images.get(CAMERA)
        if d is None:
            continue
        n += 1
        if d.T_world_sensor is not None:
            poses[d.stem] = d.T_world_sensor
        t = s.timestamp_us if s.timestamp_us is not None else d.timestamp_us
        if t is not None:
            stamps[d.stem] = t
    if n == 0:
        notes.append(f"scene JSON has no {CAMERA} datums: no poses")
    elif not poses:
        notes.append("scene JSON datums carry no pose: poses, trajectory and ego status unavailable")
    else:
        notes.append("poses from the scene JSON's CS_FRONT datums")
    return poses, stamps, notes

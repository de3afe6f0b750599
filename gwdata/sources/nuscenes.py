"""nuScenes v1.0 source (`gwdata convert nuscenes`), read from its JSON tables and CAN bus files.

Format facts: ../shared/formats/nuscenes.md. The tables are loaded once, in the parent
(:meth:`NuScenesSource.list_scenes`), by :mod:`.nuscenes_tables`, which adds the devkit's reverse-index links
without importing nuscenes-devkit (the devkit stays the test oracle: it must load the same fixture, and its
projection must agree with ours). Each scene becomes a :class:`SceneTask` whose payload holds every
per-frame record the worker needs (file paths, calibrations and ego poses as float64 4x4, timestamps, agent
boxes), so workers never load the tables. Workers only read the scene's two CAN bus JSON files.

Mapping (T_a_b maps b -> a):

- frames: the 2 Hz keyframes (``is_key_frame``) of each chosen camera, one stream per camera;
  ``FrameRecord.token`` = the camera sample_data token, ``timestamp_us`` = its timestamp;
- ``T_ego_cam`` = calibrated_sensor (sensor -> ego), ``K`` = camera_intrinsic, native size = sample_data
  width/height; ``T_world_ego`` = the camera sample_data's own ego_pose (ego -> global at the camera timestamp);
- depth: the LIDAR_TOP keyframe of the same sample as a :class:`LidarRef` with its own calibration and its own
  ego pose, so the assembly projects it with the time-aware chain lidar -> ego(t_lidar) -> global ->
  ego(t_cam) -> camera (the camera fires tens of ms before the lidar keyframe). ``--lidar-sweeps K`` adds the K
  non-key LIDAR_TOP sweeps nearest in time to the camera, each motion-compensated through its own ego pose.
  Ego motion is compensated exactly, but objects that move between the sweep and the camera instant smear
  (a car at 10 m/s moves 0.5 m per 50 ms sweep), so sweeps trade density for accuracy on movers (default 0);
- agents: the sample's annotations of vehicles (``vehicle.*``), pedestrians (``human.pedestrian.*``) and
  cyclists (``vehicle.bicycle``, ``vehicle.motorcycle``), global boxes [x, y, z, length, width, height, yaw]
  (nuScenes ``size`` is [width, length, height]); track ids = instance tokens. The boxes are at the sample
  (lidar) timestamp, which is tens of ms after the camera frame they are attached to (not interpolated);
- ego status: CAN bus ``pose`` (vel, accel in the ego frame; rotation_rate[2] = yaw rate) and
  ``steeranglefeedback`` (value, rad, + left) linearly interpolated to each frame's timestamp. The steering
  value is nuScenes' steering(-wheel) angle as recorded (range about [-7.7, 6.3] rad), not a road-wheel angle:
  no steering ratio is invented. Frames without CAN coverage (scenes without CAN data, CAN starting late, gaps)
  take velocity, acceleration and yaw rate from finite differences of the keyframe ego poses
  (:func:`fill_motion_from_poses`) and keep steering unknown (NaN). The driving command is left to the
  assembly's documented trajectory rule.

Table rows that point nowhere are found while loading (dropped before the reverse-index links, which would
otherwise abort the whole load, as they do in the devkit) and turn the affected scene into an error entry; the
other scenes convert.
"""

from __future__ import annotations

import gc
import os
from pathlib import Path

import click
import numpy as np

from .. import geometry
from ..errors import BadInput, GwdataError, SkipScene
from ..paths import inside
from .base import (AgentBoxes, FrameRecord, LidarRef, SceneData, SceneTask, Source, SourceInfo,
                   fill_motion_from_poses, known_cameras, read_bytes, split_camera_option,
                   unknown_signals)
from .nuscenes_tables import can_messages, load_tables, official_splits

CAMERAS = ("CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
LIDAR = "LIDAR_TOP"
VERSIONS = ("v1.0-mini", "v1.0-trainval", "v1.0-test")
# official split -> the version suffix it belongs to (nuscenes.utils.splits.create_splits_logs checks the same)
SPLIT_VERSION = {"mini_train": "mini", "mini_val": "mini", "train": "trainval", "val": "trainval",
                 "train_detect": "trainval", "train_track": "trainval", "test": "test"}
MAX_SWEEPS = 20
# CAN interpolation: bracketing messages further apart than this are a gap (pose is 50 Hz, steering 100 Hz);
# a frame up to EDGE_US outside the message span takes the end message's value.
CAN_MAX_GAP_US = 250_000
CAN_EDGE_US = 30_000


def agent_class(category_name: str):
    """Coarse agent class of a nuScenes category name, None for categories that are not road users we keep."""
    if category_name.startswith("human.pedestrian."):
        return "pedestrian"
    if category_name in ("vehicle.bicycle", "vehicle.motorcycle"):
        return "cyclist"
    if category_name.startswith("vehicle."):
        return "vehicle"
    return None


def pose_matrix(record) -> np.ndarray:
    """T (4, 4) float64 of a calibrated_sensor (sensor -> ego) or ego_pose (ego -> global) record.

    Quaternions are [w, x, y, z] in every nuScenes table.
    """
    return geometry.pose_from_quat_wxyz(record["rotation"], record["translation"])


# --------------------------------------------------------------------------------------------------------------
# Scene payloads (parent process)


class _Tables:
    """Record look-ups that name the table and the referring record when a token points nowhere."""

    def __init__(self, nusc):
        self.nusc = nusc
        self.root = nusc.root

    def get(self, table, token, referrer):
        try:
            return self.nusc.get(table, token)
        except KeyError:
            raise BadInput(f"{referrer} points to {table} {token!r}, which does not exist",
                           os.path.join(self.root, f"{table}.json")) from None

    def matrix(self, table, record):
        try:
            return pose_matrix(record)
        except (KeyError, ValueError, TypeError) as e:
            raise BadInput(f"record {record.get('token')}: bad pose ({e})",
                           os.path.join(self.root, f"{table}.json")) from None


def _sensor_record(tb: _Tables, sd: dict, cache: dict) -> dict:
    """Pose, calibration and path of one sample_data record (cached by token)."""
    key = sd["token"]
    if key not in cache:
        ref = f"sample_data {sd['token']}"
        cs = tb.get("calibrated_sensor", sd["calibrated_sensor_token"], ref)
        ep = tb.get("ego_pose", sd["ego_pose_token"], ref)
        cache[key] = {"token": sd["token"], "timestamp_us": int(sd["timestamp"]),
                      "path": inside(tb.nusc.dataroot, sd["filename"], os.path.join(tb.root, "sample_data.json"),
                                     f"sample_data {sd['token']} filename", error=BadInput),
                      "T_ego_sensor": tb.matrix("calibrated_sensor", cs), "T_world_ego": tb.matrix("ego_pose", ep),
                      "cs": cs, "key": bool(sd["is_key_frame"])}
    return cache[key]


def _nearest_sweeps(tb: _Tables, lidar_sd: dict, t_us: int, k: int, cache: dict) -> list:
    """The k non-key sweeps of lidar_sd's chain between its neighbouring keyframes, nearest in time to t_us."""
    found = []
    for direction in ("prev", "next"):
        sd = lidar_sd
        for _ in range(MAX_SWEEPS):
            nxt = sd[direction]
            if not nxt:
                break
            sd = tb.get("sample_data", nxt, f"sample_data {sd['token']} ({direction})")
            if sd["is_key_frame"]:
                break
            found.append(sd)
    found.sort(key=lambda r: (abs(int(r["timestamp"]) - t_us), r["timestamp"]))
    return [_sensor_record(tb, sd, cache) for sd in found[:k]]


def _agents_of(tb: _Tables, sample: dict):
    """One sample's road-user annotations as a plain tuple (track_ids, boxes (N, 7) float64, classes).

    boxes: global [x, y, z (box centre), length, width, height, yaw]; nuScenes ``size`` is [width, length, height].
    """
    ids, boxes, classes = [], [], []
    for ann_token in sample["anns"]:
        a = tb.get("sample_annotation", ann_token, f"sample {sample['token']}")
        cls = agent_class(a["category_name"])
        if cls is None:
            continue
        w, l, h = (float(x) for x in a["size"])
        try:
            yaw = float(geometry.yaw_of(geometry.pose_from_quat_wxyz(a["rotation"], (0.0, 0.0, 0.0))))
        except (ValueError, TypeError) as e:
            raise BadInput(f"annotation {a['token']}: bad rotation ({e})",
                           os.path.join(tb.root, "sample_annotation.json")) from None
        ids.append(a["instance_token"])
        boxes.append([*(float(x) for x in a["translation"]), l, w, h, yaw])
        classes.append(cls)
    return ids, np.asarray(boxes, np.float64).reshape(-1, 7), classes


def _scene_samples(tb: _Tables, scene: dict) -> list:
    out, seen = [], set()
    tok = scene["first_sample_token"]
    while tok:
        if tok in seen:
            raise BadInput(f"scene {scene['name']}: sample chain loops at {tok}", os.path.join(tb.root, "sample.json"))
        seen.add(tok)
        s = tb.get("sample", tok, f"scene {scene['name']}" if not out else f"sample {out[-1]['token']} (next)")
        if s["scene_token"] != scene["token"]:
            raise BadInput(f"sample {tok} belongs to scene {s['scene_token']}, not {scene['name']}",
                           os.path.join(tb.root, "sample.json"))
        out.append(s)
        tok = s["next"]
    return out


def scene_payload(tb: _Tables, scene: dict, cameras, n_sweeps: int, annotated: bool = True) -> dict:
    """Everything a worker needs to build one scene's frame streams (plain picklable data).

    annotated: False for releases without annotations (v1.0-test): agents are then unknown (None), not empty.
    """
    samples = _scene_samples(tb, scene)
    cache, notes = {}, []
    lidar, agents = {}, {}
    for s in samples:
        tok = s["data"].get(LIDAR)
        lidar[s["token"]] = None if tok is None else tb.get("sample_data", tok, f"sample {s['token']}")
        agents[s["token"]] = _agents_of(tb, s) if annotated else None
    no_lidar = sum(v is None for v in lidar.values())
    if no_lidar:
        notes.append(f"{no_lidar} of {len(samples)} samples have no {LIDAR} keyframe (no depth there)")
    streams = {}
    for cam in cameras:
        frames = []
        for s in samples:
            tok = s["data"].get(cam)
            if tok is None:
                continue
            sd = tb.get("sample_data", tok, f"sample {s['token']}")
            rec = _sensor_record(tb, sd, cache)
            K = np.asarray(rec["cs"].get("camera_intrinsic") or [], np.float64)
            if K.shape != (3, 3):
                raise BadInput(f"calibrated_sensor {rec['cs']['token']} of {cam} has no 3x3 camera_intrinsic",
                               os.path.join(tb.root, "calibrated_sensor.json"))
            refs = []
            lsd = lidar[s["token"]]
            if lsd is not None:
                key = _sensor_record(tb, lsd, cache)
                refs.append(key)
                if n_sweeps:
                    refs.extend(_nearest_sweeps(tb, lsd, rec["timestamp_us"], n_sweeps, cache))
            frames.append({"token": rec["token"], "timestamp_us": rec["timestamp_us"], "image_path": rec["path"],
                           "K": K, "T_ego_cam": rec["T_ego_sensor"], "T_world_ego": rec["T_world_ego"],
                           "hw": (int(sd["height"]), int(sd["width"])) if sd.get("height") else None,
                           "lidar": [{k: r[k] for k in ("path", "T_ego_sensor", "T_world_ego", "key")}
                                     for r in refs],
                           "agents": agents[s["token"]]})
        if len(frames) < len(samples):
            notes.append(f"{cam}: {len(samples) - len(frames)} of {len(samples)} samples have no keyframe")
        streams[cam] = frames
    return {"streams": streams, "notes": notes}


def _official_split(name: str, version: str) -> str:
    suffix = version.split("-")[-1]
    splits = official_splits()
    for split, ver in SPLIT_VERSION.items():
        if ver == suffix and split not in ("train_detect", "train_track") and name in splits[split]:
            return split
    return ""


# --------------------------------------------------------------------------------------------------------------
# CAN bus (worker)


def interpolate_messages(msg_t, values, t, max_gap_us: int = CAN_MAX_GAP_US, edge_us: int = CAN_EDGE_US):
    """Linearly interpolate message values to times t; NaN where the messages do not cover t.

    Args:
        msg_t: (M,) int message times (µs); any order, duplicates allowed (the last one wins).
        values: (M, k) float values.
        t: (N,) int query times (µs).
    Returns:
        (N, k) float64; NaN where t lies more than ``edge_us`` outside the message span or inside a gap of more
        than ``max_gap_us`` between the bracketing messages.
    """
    mt = np.asarray(msg_t, np.int64).reshape(-1)
    val = np.asarray(values, np.float64).reshape(mt.shape[0], -1)
    t = np.asarray(t, np.int64).reshape(-1)
    out = np.full((t.shape[0], val.shape[1]), np.nan)
    if mt.size == 0 or t.size == 0:
        return out
    order = np.argsort(mt, kind="stable")
    mt, val = mt[order], val[order]
    last = np.ones(mt.shape[0], bool)
    last[:-1] = mt[1:] != mt[:-1]
    mt, val = mt[last], val[last]
    hi = np.clip(np.searchsorted(mt, t, side="left"), 0, mt.size - 1)
    lo = np.clip(hi - 1, 0, mt.size - 1)
    lo = np.where(mt[hi] == t, hi, lo)
    span = (mt[hi] - mt[lo]).astype(np.float64)
    w = np.where(span > 0, (t - mt[lo]) / np.where(span > 0, span, 1.0), 0.0)
    inside = (t >= mt[0]) & (t <= mt[-1]) & (mt[hi] - mt[lo] <= max_gap_us)
    before = (t < mt[0]) & (mt[0] - t <= edge_us)
    after = (t > mt[-1]) & (t - mt[-1] <= edge_us)
    res = val[lo] + w[:, None] * (val[hi] - val[lo])
    res[before] = val[0]
    res[after] = val[-1]
    ok = inside | before | after
    out[ok] = res[ok]
    return out


def _can_messages(can_root, scene: str, message: str):
    """(utime (M,) int64, list of messages) or (None, reason) when the scene has no such CAN data.

    A present but unreadable file is bad input (raises BadInput naming it).
    """
    msgs, reason = can_messages(can_root, scene, message)
    if msgs is None:
        return None, reason
    path = os.path.join(can_root, "can_bus", f"{scene}_{message}.json")
    try:
        utime = np.array([int(m["utime"]) for m in msgs], np.int64)
    except (KeyError, TypeError, ValueError) as e:
        raise BadInput(f"CAN message without a valid utime ({type(e).__name__}: {e})", path) from None
    return utime, msgs


def _can_values(can_root, scene: str, message: str, fields: str, times_us, notes: list, extract):
    """One CAN message's values ``extract(msg)`` interpolated to ``times_us`` (N, k), or None (with a note) when
    the scene has no such messages; a message lacking ``fields`` is BadInput naming the file."""
    utime, msgs = _can_messages(can_root, scene, message)
    if utime is None:
        notes.append(f"CAN {message}: {msgs}")
        return None
    try:
        vals = np.array([extract(m) for m in msgs], np.float64)
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise BadInput(f"CAN {message} message lacks {fields} ({type(e).__name__}: {e})",
                       os.path.join(can_root, "can_bus", f"{scene}_{message}.json")) from None
    return interpolate_messages(utime, vals, times_us)


def can_signals(can_root, scene: str, times_us) -> tuple:
    """CAN-derived ego signals at the given times: ({name: (N,) float64 NaN where unknown}, notes)."""
    n = len(times_us)
    sig = {k: np.full(n, np.nan) for k in ("vx", "vy", "ax", "ay", "yaw_rate", "steering")}
    notes = []
    pose = _can_values(can_root, scene, "pose", "vel/accel/rotation_rate", times_us, notes,
                       lambda m: [m["vel"][0], m["vel"][1], m["accel"][0], m["accel"][1], m["rotation_rate"][2]])
    if pose is not None:
        for j, k in enumerate(("vx", "vy", "ax", "ay", "yaw_rate")):
            sig[k] = pose[:, j]
    steer = _can_values(can_root, scene, "steeranglefeedback", "value", times_us, notes,
                        lambda m: [float(m["value"])])
    if steer is not None:
        sig["steering"] = steer[:, 0]
    return sig, notes


# --------------------------------------------------------------------------------------------------------------
# The source


def _parse_cameras(spec) -> tuple:
    names = split_camera_option(spec)
    if names is None:
        return ("CAM_FRONT",)
    return CAMERAS if names == "all" else tuple(known_cameras(names, CAMERAS, "nuScenes"))


class NuScenesSource(Source):
    info = SourceInfo(name="nuscenes", version="1", ego_origin="rear_axle_ground", depth_kind="lidar",
                      default_camera="CAM_FRONT", cameras=CAMERAS, description="nuScenes v1.0 (JSON tables, CAN bus expansion)")
    split_help = ("Official split to keep, within --version: mini_train, mini_val, train, val, train_detect, "
                  "train_track or test (default: every scene of the --version).")
    cameras_help = ("Camera name (CAM_FRONT, CAM_FRONT_LEFT/RIGHT, CAM_BACK, CAM_BACK_LEFT/RIGHT), "
                    "comma-separated list, or 'all' (default: CAM_FRONT).")
    cli_options = [
        click.Option(["--version", "version"], default=None,
                     help="Table folder under --root: v1.0-mini, v1.0-trainval or v1.0-test "
                          "(default: the only v1.0-* folder present)."),
        click.Option(["--can-bus", "can_bus"], default=None, type=click.Path(exists=True, file_okay=False),
                     help="CAN bus expansion: the can_bus folder or its parent (default: ROOT/can_bus if present)."),
        click.Option(["--lidar-sweeps", "lidar_sweeps"], default=0, show_default=True,
                     type=click.IntRange(0, MAX_SWEEPS),
                     help="Also project the K non-key LiDAR sweeps nearest to each camera frame "
                          "(ego motion compensated; moving objects smear)."),
    ]

    def __init__(self, root, options: dict):
        super().__init__(root, options)
        self.version = self._resolve_version(options.get("version"))
        self.cameras = _parse_cameras(options.get("cameras"))
        self.lidar_sweeps = int(options.get("lidar_sweeps") or 0)
        if not 0 <= self.lidar_sweeps <= MAX_SWEEPS:
            raise GwdataError(f"--lidar-sweeps must be in 0..{MAX_SWEEPS}")
        self.can_root = self._resolve_can(options.get("can_bus"))
        split = options.get("split")
        if split and split not in SPLIT_VERSION:
            raise GwdataError(f"unknown nuScenes split {split!r}; known: {', '.join(SPLIT_VERSION)} "
                              "(default: every scene of --version)")
        if split and not self.version.endswith(SPLIT_VERSION[split]):
            raise GwdataError(f"split {split} belongs to v1.0-{SPLIT_VERSION[split]}, not {self.version}")
        self.split = split

    def _resolve_version(self, version):
        if version:
            return str(version)
        found = sorted(p.name for p in Path(self.root).glob("v1.0-*") if p.is_dir())
        if not found:
            raise GwdataError("no v1.0-* table folder under the root (is this a nuScenes dataroot?)", self.root)
        if len(found) > 1:
            raise GwdataError(f"several table folders ({', '.join(found)}): pass --version", self.root)
        return found[0]

    def _resolve_can(self, can_bus):
        """The folder that holds can_bus/, or None without CAN data."""
        if can_bus:
            p = Path(can_bus)
            if (p / "can_bus").is_dir():
                return str(p)
            if p.name == "can_bus":
                return str(p.parent)
            raise GwdataError("--can-bus must be the can_bus folder or the folder that holds it", p)
        return str(self.root) if (Path(self.root) / "can_bus").is_dir() else None

    def content_options(self) -> dict:
        return {"version": self.version, "cameras": list(self.cameras), "lidar_sweeps": self.lidar_sweeps,
                "can_bus": self.can_root is not None, "split": self.split}

    def startup_notes(self) -> list:
        can = (f"CAN bus: {os.path.join(self.can_root, 'can_bus')}" if self.can_root else
               "CAN bus: none found (ego motion from ego-pose differences, steering unknown)")
        return [f"nuScenes {self.version} at {self.root}; cameras {', '.join(self.cameras)}; "
                f"lidar sweeps {self.lidar_sweeps}; {can}"]

    def list_scenes(self) -> list:
        nusc = load_tables(self.root, self.version)
        tb = _Tables(nusc)
        problems = {}
        for scene_token, msg in nusc.problems:
            problems.setdefault(scene_token, []).append(msg)
        scenes = list(nusc.scene)
        if self.split:
            wanted = official_splits()[self.split]
            scenes = [s for s in scenes if s["name"] in wanted]
        tasks = []
        annotated = len(nusc.sample_annotation) > 0  # v1.0-test ships no annotations: agents unknown, not empty
        global_notes = [f"table problem: {m}" for m in problems.get(None, [])]
        for scene in scenes:
            name = scene.get("name") or scene["token"]
            payload = {"scene": name, "version": self.version, "can_root": self.can_root,
                       "split": self.split or _official_split(name, self.version), "global_notes": global_notes}
            if scene["token"] in problems:
                payload["error"] = problems[scene["token"]][0]
                if len(problems[scene["token"]]) > 1:
                    payload["error"] += f" (and {len(problems[scene['token']]) - 1} more table problems)"
            else:
                try:
                    payload.update(scene_payload(tb, scene, self.cameras, self.lidar_sweeps, annotated))
                except BadInput as e:
                    payload["error"] = str(e)
                except (KeyError, TypeError, ValueError) as e:
                    payload["error"] = f"{tb.root}: scene {name}: malformed record ({type(e).__name__}: {e})"
            tasks.append(SceneTask(scene=name, payload=payload))
        # The tables can take GBs (trainval); free them before the runner forks its workers.
        del tb, nusc
        gc.collect()
        return tasks

    @classmethod
    def load_scene(cls, task: SceneTask, options: dict) -> SceneData:
        p = task.payload
        if "error" in p:
            raise BadInput(p["error"])
        notes = list(p.get("global_notes", [])) + list(p.get("notes", []))
        streams = {}
        for cam, frames in p["streams"].items():
            present = [f for f in frames if os.path.exists(f["image_path"])]
            if not present:
                example = frames[0]["image_path"] if frames else "(no keyframes)"
                notes.append(f"{cam}: none of the {len(frames)} keyframe images is on disk (e.g. {example})")
                continue
            streams[cam] = cls._stream(frames, notes, cam)
        if not streams:
            raise SkipScene(f"scene {task.scene}: no keyframe image of {', '.join(p['streams']) or 'any camera'} "
                            f"is on disk (partial download?): " + "; ".join(notes[-len(p["streams"]):]))
        times = sorted({f.timestamp_us for fs in streams.values() for f in fs})
        sig, can_notes = (can_signals(p["can_root"], task.scene, times) if p.get("can_root")
                          else (None, ["no CAN bus folder"]))
        if sig is None or not np.isfinite(sig["vx"]).any():
            notes.append(f"no CAN pose data ({'; '.join(can_notes)}): velocity, acceleration and yaw rate from "
                         "ego-pose differences" + ("" if sig is not None and np.isfinite(sig["steering"]).any()
                                                   else ", steering unknown"))
        else:
            notes.extend(can_notes)
            uncovered = int(np.sum(~np.isfinite(sig["vx"])))
            if uncovered:
                notes.append(f"{uncovered} of {len(times)} frame times lie outside CAN pose coverage: motion there "
                             "from ego-pose differences")
        pos = {t: i for i, t in enumerate(times)}
        for fs in streams.values():
            if sig is not None:
                for f in fs:
                    i = pos[f.timestamp_us]
                    f.signals.update({k: float(v[i]) for k, v in sig.items()})
            fill_motion_from_poses(fs)
        return SceneData(scene=task.scene, streams=streams, split=p.get("split", ""), notes=notes)

    @staticmethod
    def _stream(frames: list, notes: list, cam: str) -> list:
        out, missing_sweeps = [], 0
        for f in frames:
            refs = []
            for r in f["lidar"]:
                if not r["key"] and not os.path.exists(r["path"]):
                    missing_sweeps += 1  # an absent sweep only lowers density; an absent keyframe is flagged
                    continue
                refs.append(LidarRef(r["path"], r["T_ego_sensor"], r["T_world_ego"]))
            agents = None if f["agents"] is None else AgentBoxes(list(f["agents"][0]), f["agents"][1],
                                                                 list(f["agents"][2]))
            out.append(FrameRecord(token=f["token"], timestamp_us=f["timestamp_us"], image_path=f["image_path"],
                                   K=f["K"], T_ego_cam=f["T_ego_cam"], T_world_ego=f["T_world_ego"],
                                   image_hw=f["hw"], lidar=refs, signals=unknown_signals(), agents=agents))
        if missing_sweeps:
            notes.append(f"{cam}: {missing_sweeps} LiDAR sweep files absent (projected without them)")
        return out

    # ------------------------------------------------------------------------------------------------ readers

    @classmethod
    def read_points(cls, path) -> np.ndarray:
        """(N, 3) float64 x, y, z in the LIDAR_TOP frame from a headerless float32 x5 ``.pcd.bin``.

        A size that is not a multiple of 20 bytes is a truncated file (a cut at a multiple of 20 is undetectable).
        """
        data = read_bytes(path)
        if len(data) == 0 or len(data) % 20:
            raise BadInput(f"LiDAR file is truncated: {len(data)} bytes is not a positive multiple of 20 "
                           "(float32 x, y, z, intensity, ring)", path)
        return np.frombuffer(data, dtype="<f4").reshape(-1, 5)[:, :3].astype(np.float64)


__all__ = ["NuScenesSource", "agent_class", "can_signals", "interpolate_messages", "pose_matrix", "scene_payload",
           "CAMERAS", "LIDAR"]

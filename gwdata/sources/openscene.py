"""OpenScene v1.1 / NAVSIM source: one log pickle per nuPlan log plus sensor blobs (format sheet openscene.md).

Layout (either naming is accepted; ``navsim_logs`` wins when both hold the split)::

    ROOT/meta_datas/<split>/<log>.pkl   or   ROOT/navsim_logs/<split>/<log>.pkl
    ROOT/sensor_blobs/<split>/<log>/CAM_*/<16hex>.jpg, MergedPointCloud/<16hex>.pcd

One scene = one log (scene id = log name); its task payload is the pickle path. ``load_scene`` reads the pickle
with the allow-list unpickler (downloaded pickles are untrusted) and maps every 2 Hz frame onto one
FrameRecord per selected camera:

- token = the frame's ``token`` (nuPlan lidar_pc token), so a clip's current-frame token is the NAVSIM scene
  token (NAVSIM's scene id is ``frames[3]['token']``, the last history frame);
- T_world_ego from ``ego2global_translation`` / ``ego2global_rotation`` ([w, x, y, z]), float64;
- T_ego_cam (camera -> ego) from ``cams[c]['sensor2lidar_rotation' / '_translation']``: despite the name this is
  camera -> ego because the merged lidar frame is the ego frame (sheet §2, navsim #71);
- K = ``cam_intrinsic``; distortion = ``distortion`` (OpenCV k1, k2, p1, p2, k3): the assembly undistorts to the
  same K, so images and projected LiDAR follow one pinhole model;
- depth = the MergedPointCloud, already in the ego frame: LidarRef(T_ego_sensor = identity, T_world_ego = None)
  so points go through inv(T_ego_cam) only. ``lidar2ego`` is checked to be the identity and never applied;
- ego status: vx, vy, ax, ay = ``ego_dynamic_state``; yaw rate = ``can_bus[15]``; steering unknown; command =
  ``driving_command`` one-hot [left, straight, right, unknown];
- agents from ``anns``: boxes in the ego frame with yaw relative to the ego yaw (pyquaternion yaw, not wrapped),
  mapped to world boxes with the same yaw convention (SourceInfo.heading = "pyquaternion").

Frame gaps (OpenScene drops frames with missing sensors) are left to the assembly's timestamp rule. Missing
blobs (navtrain ships only history + current frames) keep their would-be paths so the assembly flags them.

Maps (``--maps MAPS_ROOT``, NAVSIM's ``NUPLAN_MAPS_ROOT``): each log's ``map_location`` names its nuPlan map;
the drivable polygons near the log's route are read once per log (:mod:`gwdata.sources.nuplan_maps`) and every
clip stores those NAVSIM's +-100 m query would return around its current pose (centred on the rear axle; NAVSIM
centres it on the footprint's centre, 1.46 m ahead, so a polygon within 1.46 m of the square's edge may differ).
The ego poses are in the map's projected (UTM) frame. A log whose map is missing converts without one (the summary says so); a map file that
does not match the nuPlan schema fails its logs with a one-line error naming the file.

Scene filters (``--scene-filter``): a NAVSIM scene-filter YAML (``tokens``, ``log_names``) or a plain text list of
tokens. ``log_names`` restricts the logs; ``tokens`` become SceneData.want_tokens (clips are emitted only when
their current frame's token is listed). NAVSIM's other filter keys (num_history_frames, num_future_frames,
frame_interval, has_route, max_scenes) are not applied: clip length and stride are the common clip options.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import click
import numpy as np
import yaml

from .. import geometry
from ..errors import BadInput, GwdataError
from ..imaging import jpeg_shape
from ..paths import inside
from . import nuplan_maps, pcd, safe_pickle
from .base import (AgentBoxes, FrameRecord, LidarRef, SceneData, SceneTask, Source, SourceInfo, known_cameras,
                   split_camera_option, unknown_signals)

CAMERAS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
LOG_DIRS = ("navsim_logs", "meta_datas")  # NAVSIM naming, OpenScene naming
BLOB_DIR = "sensor_blobs"

# can_bus (18,) as OpenScene's writer builds it (helpers/canbus.py): [0:3] x y z, [3:7] qw qx qy qz (global),
# [7:10] acceleration x y z, [10:13] velocity x y z, [13:16] angular rate x y z (ego-local), [16:18] zeros.
# The yaw rate is the angular rate about the ego z axis: index 15 (14 is the pitch rate about y).
CAN_BUS_LEN = 18
CAN_BUS_YAW_RATE = 15

_IDENTITY_ATOL = 1e-4  # lidar2ego must be the identity to this tolerance (m, quaternion components)


# --------------------------------------------------------------------------------------------------------------
# Scene filters


@dataclass(frozen=True)
class SceneFilter:
    """Parsed scene filter: tokens / log_names None = no restriction; digest = sha256 of the file bytes."""
    path: str
    tokens: Optional[frozenset]
    log_names: Optional[tuple]
    digest: str
    ignored_keys: tuple = ()


_FILTER_CACHE: dict = {}  # parsed in the parent by list_scenes; forked workers inherit it (no re-parse per log)

_NAVSIM_KEYS_IGNORED = ("num_history_frames", "num_future_frames", "frame_interval", "has_route", "max_scenes")


def _strip_comment(line: str) -> str:
    """Drop a ``# comment`` that is outside quotes (YAML: '#' preceded by whitespace or at line start)."""
    quote = None
    for i, ch in enumerate(line):
        if quote:
            if ch == quote:
                quote = None
        elif ch in "'\"":
            quote = ch
        elif ch == "#" and (i == 0 or line[i - 1] in " \t"):
            return line[:i]
    return line


class _FilterLoader(yaml.SafeLoader):
    """PyYAML's safe loader, but numbers stay the text they were written as.

    Scene tokens and log names are identifiers: a token of digits only with a leading 0 (``0123456701234567``)
    would otherwise become an octal int, and ``1_000`` an int with the underscores gone.
    """


for _tag in ("tag:yaml.org,2002:int", "tag:yaml.org,2002:float"):
    _FilterLoader.add_constructor(_tag, lambda loader, node: loader.construct_scalar(node))


def _parse_yaml(text: str, path) -> dict:
    try:
        data = yaml.load(text, Loader=_FilterLoader)  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as e:
        raise BadInput(f"scene filter is not valid YAML ({' '.join(str(e).split())})", path) from None
    if not isinstance(data, dict):
        raise BadInput("scene filter YAML is not a mapping", path)
    return data


def _looks_like_yaml(path: str, text: str) -> bool:
    if path.lower().endswith((".yaml", ".yml")):
        return True
    return any(":" in _strip_comment(line) for line in text.splitlines())


def _str_list(value, key, path) -> Optional[list]:
    if value is None:
        return None
    if not isinstance(value, (list, tuple)):
        raise BadInput(f"scene filter {key!r} is not a list", path)
    items = [str(v).strip() for v in value if v is not None and str(v).strip()]
    return items


def load_scene_filter(path) -> SceneFilter:
    """Read a NAVSIM scene-filter YAML or a plain token list (one token a line, '#' comments). Cached."""
    path = str(path)
    try:
        st = os.stat(path)
        key = (os.path.realpath(path), st.st_mtime_ns, st.st_size)
    except OSError:
        raise BadInput("scene filter file is missing", path) from None
    if key in _FILTER_CACHE:
        return _FILTER_CACHE[key]
    with open(path, "rb") as f:
        data = f.read()
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise BadInput("scene filter is not UTF-8 text", path) from None
    ignored = ()
    if _looks_like_yaml(path, text):
        cfg = _parse_yaml(text, path)
        tokens = _str_list(cfg.get("tokens"), "tokens", path)
        logs = _str_list(cfg.get("log_names"), "log_names", path)
        ignored = tuple(k for k in _NAVSIM_KEYS_IGNORED if cfg.get(k) is not None)
    else:
        tokens = [t for t in (_strip_comment(line).strip() for line in text.splitlines()) if t]
        logs = None
    filt = SceneFilter(path=path, tokens=None if tokens is None else frozenset(tokens),
                       log_names=None if logs is None else tuple(dict.fromkeys(logs)),
                       digest=hashlib.sha256(data).hexdigest(), ignored_keys=ignored)
    _FILTER_CACHE[key] = filt
    return filt


# --------------------------------------------------------------------------------------------------------------
# Small readers


def jpeg_size(path) -> Optional[tuple]:
    """(H, W) from a JPEG's SOF marker without decoding; None when the header cannot be parsed."""
    try:
        with open(path, "rb") as f:
            data = f.read(1 << 16)
    except OSError:
        return None
    shape = jpeg_shape(data)
    return shape[:2] if shape is not None and shape[0] > 0 and shape[1] > 0 else None


def parse_cameras(value) -> list:
    """--cameras: None -> [CAM_F0]; 'all' -> the eight cameras; else a comma-separated list (any case)."""
    names = split_camera_option(value)
    if names is None:
        return [OpenSceneSource.info.default_camera]
    if names == "all":
        return list(CAMERAS)
    return known_cameras(list(dict.fromkeys(n.upper() for n in names)), CAMERAS, "OpenScene")


def _array(value, shape, what: str) -> np.ndarray:
    """A finite float64 array of exactly ``shape`` (a vector may come as a list or an (1, n) array)."""
    a = np.asarray(value, dtype=np.float64)
    if len(shape) == 1 and a.size == shape[0]:
        a = a.reshape(shape)
    if a.shape != shape:
        raise ValueError(f"{what} has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{what} is not finite")
    return a


def _pose(frame: dict) -> np.ndarray:
    """T_world_ego (4, 4) float64 from ego2global_translation and the [w, x, y, z] ego2global_rotation."""
    t = _array(frame["ego2global_translation"], (3,), "ego2global_translation")
    q = _array(frame["ego2global_rotation"], (4,), "ego2global_rotation")
    if abs(np.linalg.norm(q) - 1) > 1e-3:
        raise ValueError(f"ego2global_rotation {q.tolist()} is not a unit quaternion")
    return geometry.pose_from_quat_wxyz(q, t)


def _check_lidar2ego(frame: dict) -> None:
    """The MergedPointCloud is in the ego frame: lidar2ego must be the identity (sheet §5). Never applied."""
    if "lidar2ego_translation" in frame:
        t = _array(frame["lidar2ego_translation"], (3,), "lidar2ego_translation")
        if np.abs(t).max() > _IDENTITY_ATOL:
            raise ValueError(f"lidar2ego_translation {t.tolist()} is not zero: MergedPointCloud is assumed to "
                             "be in the ego frame (format sheet §5)")
    if "lidar2ego_rotation" in frame:
        q = _array(frame["lidar2ego_rotation"], (4,), "lidar2ego_rotation")
        if min(np.abs(q - [1, 0, 0, 0]).max(), np.abs(q + [1, 0, 0, 0]).max()) > _IDENTITY_ATOL:
            raise ValueError(f"lidar2ego_rotation {q.tolist()} is not the identity: MergedPointCloud is assumed "
                             "to be in the ego frame (format sheet §5)")
    if "lidar2ego" in frame:
        T = _array(frame["lidar2ego"], (4, 4), "lidar2ego")
        if np.abs(T - np.eye(4)).max() > _IDENTITY_ATOL:
            raise ValueError("lidar2ego is not the identity: MergedPointCloud is assumed to be in the ego frame")


def _signals(frame: dict, notes: list, where: str) -> dict:
    s = unknown_signals()
    dyn = frame.get("ego_dynamic_state")
    if dyn is not None:
        d = np.asarray(dyn, dtype=np.float64).reshape(-1)
        if d.size >= 4:
            s["vx"], s["vy"], s["ax"], s["ay"] = (float(v) for v in d[:4])
        else:
            notes.append(f"{where}: ego_dynamic_state has {d.size} values, expected 4; velocity unknown")
    can = frame.get("can_bus")
    if can is not None:
        c = np.asarray(can, dtype=np.float64).reshape(-1)
        if c.size == CAN_BUS_LEN:
            s["yaw_rate"] = float(c[CAN_BUS_YAW_RATE])
        else:
            notes.append(f"{where}: can_bus has {c.size} values, expected {CAN_BUS_LEN}; yaw rate unknown")
    cmd = frame.get("driving_command")
    if cmd is not None:
        c = np.asarray(cmd, dtype=np.float64).reshape(-1)
        if c.size == 4 and np.all(np.isfinite(c)) and np.all((c == 0) | (c == 1)) and c.sum() == 1:
            s["command"] = c.astype(np.float32)
        else:
            # flagged invalid (NaN) rather than replaced by a command derived from the trajectory
            s["command"] = np.full(4, np.nan, np.float32)
            notes.append(f"{where}: driving_command {c.tolist()} is not a one-hot of 4; marked invalid")
    return s


ROAD_USERS = {"vehicle": "vehicle", "pedestrian": "pedestrian", "bicycle": "cyclist"}  # anns gt_names -> category


def _agents(frame: dict, T_world_ego: np.ndarray, notes: list, where: str) -> Optional[AgentBoxes]:
    """World boxes from ``anns`` (ego-frame boxes, yaw relative to the pyquaternion ego yaw). None = no anns."""
    anns = frame.get("anns")
    if anns is None:
        return None
    boxes = np.asarray(anns["gt_boxes"], dtype=np.float64)
    if boxes.size == 0:
        boxes = boxes.reshape(0, 7)
    if boxes.ndim != 2 or boxes.shape[1] != 7:
        raise ValueError(f"anns.gt_boxes has shape {boxes.shape}, expected (N, 7)")
    names = [str(n) for n in np.asarray(anns.get("gt_names", []), dtype=object).reshape(-1)]
    tracks = [str(t) for t in anns["track_tokens"]]
    if not (len(tracks) == len(boxes) and len(names) in (0, len(boxes))):
        raise ValueError(f"anns lengths differ: {len(boxes)} boxes, {len(tracks)} track tokens, {len(names)} names")
    if len(set(tracks)) != len(tracks):
        keep = sorted({t: i for i, t in reversed(list(enumerate(tracks)))}.values())
        notes.append(f"{where}: {len(tracks) - len(keep)} duplicate track tokens dropped (first kept)")
        boxes, tracks = boxes[keep], [tracks[i] for i in keep]
        names = [names[i] for i in keep] if names else names
    if names:  # road users only: traffic_cone, barrier, czone_sign and generic_object are not agents
        keep = [i for i, n in enumerate(names) if n in ROAD_USERS]
        boxes, tracks, names = boxes[keep], [tracks[i] for i in keep], [ROAD_USERS[names[i]] for i in keep]
    world = boxes.copy()
    world[:, :3] = geometry.transform_points(T_world_ego, boxes[:, :3])
    # box yaw = world yaw - ego yaw, with NAVSIM's (pyquaternion) ego yaw; not wrapped (the assembly wraps)
    world[:, 6] = boxes[:, 6] + float(geometry.yaw_of(T_world_ego, "pyquaternion"))
    return AgentBoxes(track_ids=tracks, boxes_world=world, categories=names)


def _camera_calibration(cam: dict, name: str):
    """(K, T_ego_cam, distortion) of one ``cams`` entry."""
    K = _array(cam["cam_intrinsic"], (3, 3), f"{name}.cam_intrinsic")
    if K[0, 0] <= 0 or K[1, 1] <= 0 or np.abs(K[2] - [0, 0, 1]).max() > 1e-9:
        raise ValueError(f"{name}.cam_intrinsic {K.tolist()} is not a pinhole matrix")
    R = _array(cam["sensor2lidar_rotation"], (3, 3), f"{name}.sensor2lidar_rotation")
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-5 or np.linalg.det(R) <= 0:
        raise ValueError(f"{name}.sensor2lidar_rotation is not a rotation matrix")
    t = _array(cam["sensor2lidar_translation"], (3,), f"{name}.sensor2lidar_translation")
    dist = cam.get("distortion")
    d = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64).reshape(-1)
    if d.size not in (4, 5, 8, 12, 14) or not np.all(np.isfinite(d)):
        raise ValueError(f"{name}.distortion {d.tolist()} is not an OpenCV coefficient vector")
    # sensor2lidar_* is camera -> ego (sheet §2): p_ego = R p_cam + t
    return K, geometry.make_se3(R, t), d


def _log_map(maps_root, frames: list, streams: dict, pkl):
    """(DrivableArea near the log's route, None) or (None, why not) for one log (``--maps``)."""
    locations = {str(f.get("map_location")) for f in frames if f.get("map_location") is not None}
    if len(locations) != 1:
        what = "no map_location" if not locations else f"several map_locations ({', '.join(sorted(locations))})"
        return None, f"the log names {what}"
    location = locations.pop()
    maps = nuplan_maps.NuplanMaps(maps_root)
    why = maps.missing(location)
    if why:
        return None, why
    records = next(iter(streams.values()), [])
    xy = np.array([r.T_world_ego[:2, 3] for r in records]).reshape(-1, 2)
    if not len(xy):
        return None, "the log has no ego poses"
    return nuplan_maps.load_drivable(maps.gpkg(location), nuplan_maps.route_box(xy)), None


# --------------------------------------------------------------------------------------------------------------
# The source


class OpenSceneSource(Source):
    info = SourceInfo(
        name="openscene", version="1", ego_origin="rear_axle", depth_kind="lidar", default_camera="CAM_F0",
        cameras=CAMERAS, heading="pyquaternion",
        description="OpenScene v1.1 / NAVSIM logs (meta_datas or navsim_logs + sensor_blobs)")
    split_help = ("Split folder under ROOT/navsim_logs/ or ROOT/meta_datas/, e.g. mini, trainval, test "
                  "(default: the only split there; with several, the error lists them).")
    cameras_help = ("Camera name (CAM_F0, CAM_L0..2, CAM_R0..2, CAM_B0), comma-separated list, or 'all' "
                    "(default: CAM_F0).")
    cli_options = [
        click.Option(["--scene-filter"], default=None, type=click.Path(exists=True, dir_okay=False),
                     help="NAVSIM scene-filter YAML (tokens, log_names) or a text file of scene tokens: emit "
                          "only clips whose current frame token is listed (default: none, every clip)."),
        click.Option(["--maps"], default=None, type=click.Path(exists=True, file_okay=False),
                     help="nuPlan maps root (NAVSIM's NUPLAN_MAPS_ROOT: nuplan-maps-v1.0.json and "
                          "<location>/<version>/map.gpkg): every clip stores the drivable area around its current "
                          "pose, which score targets and evaluation use for DAC. Without it (default: none) clips carry no map."),
    ]

    def __init__(self, root, options: dict):
        super().__init__(root, options)
        self.root = Path(root)
        self.split = self._resolve_split(options.get("split"))
        self.log_dir = self._log_dir(self.split)
        self.blob_dir = self.root / BLOB_DIR / self.split
        self.cameras = parse_cameras(options.get("cameras"))
        sf = options.get("scene_filter")
        self.scene_filter = load_scene_filter(sf) if sf else None
        self.maps = nuplan_maps.NuplanMaps(options["maps"]) if options.get("maps") else None

    # ---------------------------------------------------------------- layout

    def _splits(self) -> list:
        found = set()
        for d in LOG_DIRS:
            base = self.root / d
            if base.is_dir():
                found.update(p.name for p in base.iterdir() if p.is_dir())
        return sorted(found)

    def _resolve_split(self, split) -> str:
        splits = self._splits()
        if not splits:
            raise GwdataError(f"no {' or '.join(d + '/<split>/' for d in LOG_DIRS)} folder under the root "
                              "(is this an OpenScene / NAVSIM data root?)", self.root)
        if split:
            if split not in splits:
                raise GwdataError(f"split {split!r} not found; this root has {', '.join(splits)}", self.root)
            return split
        if len(splits) == 1:
            return splits[0]
        raise GwdataError(f"several splits ({', '.join(splits)}): pass --split", self.root)

    def _log_dir(self, split) -> Path:
        for d in LOG_DIRS:
            p = self.root / d / split
            if p.is_dir():
                return p
        raise GwdataError(f"no log folder for split {split!r}", self.root)

    def split_name(self) -> str:
        return self.split

    def wanted_tokens(self):
        return None if self.scene_filter is None else self.scene_filter.tokens

    def content_options(self) -> dict:
        out = {"split": self.split, "cameras": list(self.cameras),
               "scene_filter": None if self.scene_filter is None else self.scene_filter.digest}
        if self.maps is not None:  # only with --maps: conversions without keep their options hash
            out["maps"] = self.maps.digest
        return out

    def startup_notes(self) -> list:
        both = [d for d in LOG_DIRS if (self.root / d / self.split).is_dir()]
        notes = [f"openscene: logs {self.log_dir} ({len(list(self.log_dir.glob('*.pkl')))} pickles), "
                 f"blobs {self.blob_dir}, cameras {','.join(self.cameras)}"]
        if len(both) > 1:
            notes.append(f"openscene: both {' and '.join(both)} hold split {self.split}; "
                         f"reading {self.log_dir.parent.name}")
        if self.maps is None:
            notes.append("openscene: no --maps: clips carry no drivable area (score targets keep DAC := 1)")
        else:
            notes.append(f"openscene: maps {self.maps.root} ({', '.join(sorted(self.maps.versions))})")
        f = self.scene_filter
        if f is not None:
            notes.append(f"openscene: scene filter {f.path}: "
                         f"{'all' if f.tokens is None else len(f.tokens)} tokens, "
                         f"{'all' if f.log_names is None else len(f.log_names)} logs")
            if f.ignored_keys:
                notes.append(f"openscene: scene filter keys not applied (clip options decide): "
                             f"{', '.join(f.ignored_keys)}")
        return notes

    def list_scenes(self) -> list:
        if not self.blob_dir.is_dir():
            raise GwdataError(f"no {BLOB_DIR}/{self.split}/ folder (sensor blobs) under the root", self.root)
        logs = sorted(self.log_dir.glob("*.pkl"))
        f = self.scene_filter
        if f is not None and f.log_names is not None:
            wanted = set(f.log_names)
            logs = [p for p in logs if p.stem in wanted]
        return [SceneTask(scene=p.stem, payload={"pickle": str(p), "blobs": str(self.blob_dir),
                                                 "split": self.split}) for p in logs]

    # ---------------------------------------------------------------- worker side

    @classmethod
    def load_scene(cls, task: SceneTask, options: dict) -> SceneData:
        pkl = task.payload["pickle"]
        blobs = Path(task.payload["blobs"])
        cameras = parse_cameras(options.get("cameras"))
        sf = options.get("scene_filter")
        want = load_scene_filter(sf).tokens if sf else None
        frames = safe_pickle.load_pickle(pkl)
        if not isinstance(frames, list) or not all(isinstance(f, dict) for f in frames):
            raise BadInput("log pickle is not a list of frame dicts (an OpenScene v1.1 log?)", pkl)
        notes: list = []
        streams = {c: [] for c in cameras}
        hw_checked: dict = {}
        last_ts = None
        for i, fr in enumerate(frames):
            where = f"frame {i} (token {fr.get('token', '?')})"
            try:
                token, ts = str(fr["token"]), int(fr["timestamp"])
                if last_ts is not None and ts <= last_ts:
                    raise ValueError(f"timestamp {ts} does not increase (previous {last_ts})")
                last_ts = ts
                T_world_ego = _pose(fr)
                _check_lidar2ego(fr)
                lidar = LidarRef(path=inside(blobs, fr["lidar_path"], pkl, f"{where} lidar_path", error=BadInput),
                                 T_ego_sensor=np.eye(4), T_world_ego=None)
                signals = _signals(fr, notes, where)
                agents = _agents(fr, T_world_ego, notes, where)
                cams = fr["cams"]
                if not isinstance(cams, dict):
                    raise ValueError("'cams' is not a dict")
                for c in cameras:
                    if c not in cams:
                        raise ValueError(f"'cams' has no {c} (has {', '.join(sorted(map(str, cams)))})")
                    K, T_ego_cam, dist = _camera_calibration(cams[c], c)
                    image = inside(blobs, cams[c]["data_path"], pkl, f"{where} {c}.data_path", error=BadInput)
                    hw = cls._checked_hw(c, image, K, hw_checked)
                    streams[c].append(FrameRecord(
                        token=token, timestamp_us=ts, image_path=image, K=K, T_ego_cam=T_ego_cam,
                        T_world_ego=T_world_ego, image_hw=hw, distortion=dist, lidar=[lidar],
                        signals=dict(signals), agents=agents))
            except KeyError as e:
                raise BadInput(f"{where} has no {e.args[0]!r} key", pkl) from None
            except (ValueError, TypeError, IndexError) as e:
                raise BadInput(f"{where}: {e}", pkl) from None
        drivable, map_note = None, None
        if options.get("maps"):
            drivable, map_note = _log_map(options["maps"], frames, streams, pkl)
        if len(notes) > 20:
            notes = notes[:20] + [f"... and {len(notes) - 20} more notes"]
        return SceneData(scene=task.scene, streams=streams, split=task.payload.get("split", ""),
                         time_source="timestamp", notes=notes, want_tokens=want, drivable=drivable,
                         map_note=map_note)

    @staticmethod
    def _checked_hw(camera, image_path, K, checked: dict):
        """Native (H, W) of a camera, read from the first JPEG header found, and checked against K.

        The pickle stores no image size (sheet §6): it is never assumed to be 1920x1080. Returns None until an
        image of this camera exists (the assembly then reads sizes itself).
        """
        if checked.get(camera) is not None:
            return checked[camera]
        if not os.path.exists(image_path):
            return None
        hw = jpeg_size(image_path)
        if hw is None:
            return None  # undecodable header: the assembly's decode reports the file
        H, W = hw
        cx, cy = float(K[0, 2]), float(K[1, 2])
        if not (0 <= cx < W and 0 <= cy < H):
            raise BadInput(f"principal point ({cx:.1f}, {cy:.1f}) of {camera} lies outside the {W}x{H} image: "
                           "the intrinsics do not belong to this image size", image_path)
        checked[camera] = hw
        return hw

    @classmethod
    def read_points(cls, path) -> np.ndarray:
        """(N, 3) float64 MergedPointCloud points (ego frame) from a binary PCD v0.7 file."""
        return pcd.read_pcd_xyz(path)

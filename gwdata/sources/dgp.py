"""The one DGP reader (TRI DGP as written by Parallel Domain): plain json + numpy + OpenCV.

Serves the ParallelDomain and RealDriveSim sources. Format facts: shared/formats/dgp-paralleldomain.md.

- ``scene_dataset.json`` -> scene JSON paths per split (:func:`read_scene_dataset`).
- ``scene_<sha1>.json`` -> samples (one time step each) holding image datums (:func:`read_scene`): file name,
  size, annotations resolved to their kind (``depth`` ...) and the datum pose T_world_sensor (sensor -> world).
- ``calibration/<key>.json`` -> per sensor K, distortion, camera model and T_ego_sensor (sensor -> ego)
  (:func:`read_calibration`).
- rgb PNG (RGBA, alpha dropped) and depth ``.npz`` key ``data`` (float32 metres, planar z) readers.
- :class:`DGPSource`: the sources' common base (these readers, discovery run once); :func:`time_order` and
  :func:`stream_times`: one stream's frame order and times.

proto3-JSON quirks handled throughout: 64-bit integers as strings, string map keys, omitted zero/default fields
(read with defaults), quaternions read by key (``qw qx qy qz``; q and -q both occur), numbers parsed as float64.
Nothing here knows a dataset's folder layout beyond DGP's own conventions.
"""

from __future__ import annotations

import calendar
import json
import os
import re
import zipfile
from dataclasses import dataclass, field
from typing import Optional

import cv2
import numpy as np

from .. import geometry
from ..errors import BadInput
from ..paths import inside
from .base import Source, read_bytes

DEPTH = "depth"

# DGP v1 annotation type ids (dgp/proto/annotations.proto). Legacy PD "DGP v0" ids agree for 0-9 (depth = 6,
# flow = 8) and differ above, so an id above 9 is never trusted on its own: the folder name decides.
V1_ANNOTATION_IDS = {
    0: "bounding_box_2d", 1: "bounding_box_3d", 2: "semantic_segmentation_2d", 3: "semantic_segmentation_3d",
    4: "instance_segmentation_2d", 5: "instance_segmentation_3d", 6: DEPTH, 7: "surface_normals_3d",
    8: "motion_vectors_2d", 9: "motion_vectors_3d", 10: "key_point_2d", 11: "key_line_2d", 12: "polygon_2d",
    13: "surface_normals_2d", 14: "agent_behavior", 15: "classification", 16: "key_point_3d", 17: "key_line_3d",
    18: "polygon_3d",
}
# Folder names of annotation kinds as PD writes them (v1 names, pd-sdk extras and the v0-only kinds).
ANNOTATION_FOLDERS = set(V1_ANNOTATION_IDS.values()) | {
    "back_motion_vectors_2d", "back_motion_vectors_3d", "albedo_2d", "material_properties_2d",
    "material_properties_3d", "point_cloud",
}
SPLIT_NAMES = {"0": "train", "1": "val", "2": "test", "3": "train_overfit"}
STEM_DIGITS = re.compile(r"^\d+$")


# --------------------------------------------------------------------------------------------------------------
# JSON helpers


def load_json(path):
    """Parsed JSON of ``path``; BadInput naming the file when it is missing or malformed."""
    data = read_bytes(path)
    try:
        return json.loads(data)
    except (ValueError, UnicodeDecodeError) as e:
        raise BadInput(f"is not valid JSON ({e})", path) from None


def _num(d, key, default=0.0) -> float:
    """A proto3-JSON number (may be a string, may be omitted when zero) as float64."""
    v = d.get(key, default) if isinstance(d, dict) else default
    try:
        return float(v)
    except (TypeError, ValueError):
        raise ValueError(f"field {key!r} is not a number: {v!r}") from None


def pose_matrix(pose, where, what="pose") -> Optional[np.ndarray]:
    """A DGP Pose -> T (4, 4) float64, or None when no rotation is stored (an unset pose).

    Accepts ``{rotation{qw,qx,qy,qz}, translation{x,y,z}}`` and ``{orientation{w,x,y,z}, position{x,y,z}}``
    (PD-4D variants), quaternion read by key, omitted fields 0. A present but zero, non-numeric or non-finite
    (NaN, inf) value is BadInput naming the file ``where`` and ``what`` (which datum or sensor).
    """
    if not isinstance(pose, dict):
        return None
    rot = pose.get("rotation", pose.get("orientation"))
    if not isinstance(rot, dict) or not rot:
        return None
    tr = pose.get("translation", pose.get("position")) or {}
    try:
        if any(k in rot for k in ("qw", "qx", "qy", "qz")):
            q = [_num(rot, "qw"), _num(rot, "qx"), _num(rot, "qy"), _num(rot, "qz")]
        else:
            q = [_num(rot, "w"), _num(rot, "x"), _num(rot, "y"), _num(rot, "z")]
        return geometry.pose_from_quat_wxyz(q, [_num(tr, "x"), _num(tr, "y"), _num(tr, "z")])
    except ValueError as e:
        raise BadInput(f"{what}: bad pose ({e})", where) from None


_RFC3339 = re.compile(r"^(\d{4})-(\d{2})-(\d{2})[Tt ](\d{2}):(\d{2}):(\d{2})(?:\.(\d+))?"
                      r"(?:([Zz])|([+-])(\d{2}):?(\d{2}))?$")


def parse_rfc3339_us(text) -> Optional[int]:
    """RFC 3339 timestamp string -> integer Unix microseconds (sub-microsecond digits are rounded); None if absent.

    A string without a zone is read as UTC (proto3 JSON always writes 'Z'; unverified for hand-made files).
    """
    if not isinstance(text, str) or not text:
        return None
    m = _RFC3339.match(text.strip())
    if m is None:
        raise ValueError(f"timestamp {text!r} is not RFC 3339")
    y, mo, d, h, mi, s = (int(m.group(i)) for i in range(1, 7))
    secs = calendar.timegm((y, mo, d, h, mi, s, 0, 0, 0))
    frac = m.group(7) or ""
    den = 10 ** len(frac)
    us = (int(frac) * 1_000_000 + den // 2) // den if frac else 0
    if m.group(9):
        off = (int(m.group(10)) * 60 + int(m.group(11))) * 60
        secs -= off if m.group(9) == "+" else -off
    return secs * 1_000_000 + us


def stem_of(filename) -> str:
    return os.path.splitext(os.path.basename(str(filename)))[0]


def stem_time_us(stem) -> Optional[int]:
    """Time since the scene's reference time from an 18-digit stem in centiseconds (t = int(stem) / 100 s)."""
    s = str(stem)
    return int(s) * 10_000 if STEM_DIGITS.match(s) else None


def annotation_kind(type_id, relpath) -> str:
    """The annotation kind of one ``annotations`` entry: from the folder name in the path, the id as a hint.

    The id alone is trusted only for 0-9, where DGP v0 and v1 agree; otherwise ``unknown:<id>``.
    """
    parts = [p for p in str(relpath).replace("\\", "/").split("/") if p not in ("", ".")]
    for p in parts[:-1]:
        if p in ANNOTATION_FOLDERS:
            return p
    try:
        i = int(type_id)
    except (TypeError, ValueError):
        i = -1
    return V1_ANNOTATION_IDS[i] if 0 <= i <= 9 else f"unknown:{type_id}"


# --------------------------------------------------------------------------------------------------------------
# scene_dataset.json


def find_scene_dataset(root) -> Optional[str]:
    """``scene_dataset.json`` of a dataset root, else the highest ``scene_dataset_v<version>.json``; None if none."""
    p = os.path.join(root, "scene_dataset.json")
    if os.path.isfile(p):
        return p
    cands = sorted(n for n in os.listdir(root) if n.startswith("scene_dataset") and n.endswith(".json"))
    return os.path.join(root, cands[-1]) if cands else None


def read_scene_dataset(path) -> list:
    """[(split name, scene JSON path)] of a scene dataset file, paths resolved against its folder."""
    d = load_json(path)
    splits = d.get("scene_splits") if isinstance(d, dict) else None
    if not isinstance(splits, dict):
        raise BadInput("has no scene_splits", path)
    base = os.path.dirname(os.path.abspath(path))
    out = []
    for key in sorted(splits, key=lambda k: (len(str(k)), str(k))):
        name = SPLIT_NAMES.get(str(key), str(key).lower())
        entry = splits[key] or {}
        names = entry.get("filenames", []) if isinstance(entry, dict) else None
        if not isinstance(names, list):
            raise BadInput(f"scene_splits {key}: 'filenames' is not a list", path)
        for fn in names:
            out.append((name, inside(base, fn, path, f"scene_splits {key} filename", error=BadInput,
                                     root_name="the scene dataset's folder")))
    return out


def find_scene_jsons(scene_dir) -> list:
    """The ``scene*.json`` files directly in a scene folder (DGP names them scene_<sha1>.json)."""
    try:
        names = os.listdir(scene_dir)
    except OSError:
        return []
    return sorted(os.path.join(scene_dir, n) for n in names
                  if n.startswith("scene") and n.endswith(".json") and not n.startswith("scene_dataset"))


# --------------------------------------------------------------------------------------------------------------
# Scene JSON


@dataclass
class ImageDatum:
    """One camera image of one sample. Paths are as stored (relative to the scene folder)."""
    sensor: str
    key: str
    filename: str
    width: int
    height: int
    annotations: dict                   # kind -> relative path (first entry of each kind)
    T_world_sensor: Optional[np.ndarray]  # sensor -> world (4, 4) float64; None when no pose is stored
    timestamp_us: Optional[int] = None  # the datum's own id.timestamp

    @property
    def stem(self) -> str:
        return stem_of(self.filename)


@dataclass
class Sample:
    index: int
    timestamp_us: Optional[int]
    calibration_key: str
    images: dict = field(default_factory=dict)  # sensor name -> ImageDatum


@dataclass
class Scene:
    path: str
    name: str
    samples: list

    def sensors(self) -> list:
        names = []
        for s in self.samples:
            names.extend(n for n in s.images if n not in names)
        return names


def _int(v, default=0) -> int:
    try:
        return int(v)
    except (TypeError, ValueError):
        return default


def read_scene(path) -> Scene:
    """Parse a DGP scene JSON. Point-cloud and other non-image datums are ignored (dense depth comes from images)."""
    d = load_json(path)
    if not isinstance(d, dict) or not isinstance(d.get("samples"), list):
        raise BadInput("is not a DGP scene (no samples list)", path)
    by_key = {}
    for datum in d.get("data", []) or []:
        key = datum.get("key")
        if key:
            by_key[key] = datum
    samples = []
    try:
        for k, s in enumerate(d["samples"]):
            sid = s.get("id") or {}
            # an omitted index is 0 in proto3; writers that never set it leave position as the better index
            sample = Sample(index=_int(sid.get("index"), k), timestamp_us=parse_rfc3339_us(sid.get("timestamp")),
                            calibration_key=str(s.get("calibration_key", "")))
            for key in s.get("datum_keys", []) or []:
                datum = by_key.get(key)
                if datum is None:
                    raise BadInput(f"sample {k} lists datum key {key} that is not in data[]", path)
                img = (datum.get("datum") or {}).get("image")
                if not isinstance(img, dict):
                    continue
                did = datum.get("id") or {}
                sensor = str(did.get("name", ""))
                anns = {}
                for tid, rel in (img.get("annotations") or {}).items():
                    anns.setdefault(annotation_kind(tid, rel), str(rel))
                sample.images[sensor] = ImageDatum(
                    sensor=sensor, key=str(key), filename=str(img.get("filename", "")),
                    width=_int(img.get("width")), height=_int(img.get("height")), annotations=anns,
                    T_world_sensor=pose_matrix(img.get("pose"), path, f"datum {key} (sensor {sensor})"),
                    timestamp_us=parse_rfc3339_us(did.get("timestamp")))
            samples.append(sample)
    except ValueError as e:
        raise BadInput(str(e), path) from None
    return Scene(path=str(path), name=str(d.get("name", "")), samples=samples)


# --------------------------------------------------------------------------------------------------------------
# Calibration JSON


@dataclass
class SensorCalibration:
    """One sensor of a SampleCalibration.

    K: (3, 3) pixels; distortion: OpenCV order (k1, k2, p1, p2, k3[, k4, k5, k6]) or None when all zero;
    camera_model: the ``fisheye`` field (0 pinhole/Brown-Conrady, 1 OpenCV fisheye, 3 PD fisheye, 6 orthographic);
    T_ego_sensor: sensor -> ego (4, 4) float64; fov_deg: the stored ``fov`` (horizontal, degrees; 0 if absent).
    """
    name: str
    K: np.ndarray
    distortion: Optional[np.ndarray]
    camera_model: int
    T_ego_sensor: np.ndarray
    fov_deg: float = 0.0

    @property
    def is_lidar(self) -> bool:
        """fx = fy = 0 marks a non-camera sensor (DGP writes zero intrinsics for lidars)."""
        return self.K[0, 0] == 0 and self.K[1, 1] == 0


def _camera_model(v) -> int:
    if isinstance(v, bool):
        return int(v)
    return _int(v, -1) if v is not None else 0


def read_calibration(path) -> dict:
    """``calibration/<key>.json`` -> {sensor name: SensorCalibration} in file order."""
    d = load_json(path)
    names, intr, extr = (d.get(k) if isinstance(d, dict) else None for k in ("names", "intrinsics", "extrinsics"))
    if not (isinstance(names, list) and isinstance(intr, list) and isinstance(extr, list)):
        raise BadInput("is not a DGP calibration (needs names, intrinsics and extrinsics lists)", path)
    if not (len(names) == len(intr) == len(extr)):
        raise BadInput(f"names/intrinsics/extrinsics lengths differ ({len(names)}/{len(intr)}/{len(extr)})", path)
    out = {}
    for name, i, e in zip(names, intr, extr):
        i = i or {}
        try:
            K = np.array([[_num(i, "fx"), _num(i, "skew"), _num(i, "cx")],
                          [0.0, _num(i, "fy"), _num(i, "cy")], [0.0, 0.0, 1.0]])
            dist = np.array([_num(i, k) for k in ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6")])
            fov = _num(i, "fov")
        except ValueError as err:
            raise BadInput(f"sensor {name}: {err}", path) from None
        if not np.any(dist[5:]):
            dist = dist[:5]
        T = pose_matrix(e, path, f"sensor {name} extrinsic")
        if T is None:
            raise BadInput(f"sensor {name}: extrinsic has no rotation", path)
        out[str(name)] = SensorCalibration(name=str(name), K=K, distortion=dist if np.any(dist) else None,
                                           camera_model=_camera_model(i.get("fisheye")), T_ego_sensor=T,
                                           fov_deg=fov)
    return out


# --------------------------------------------------------------------------------------------------------------
# Timing


def time_order(timestamps_us, stems) -> list:
    """Indices of one stream's frames in time order: by timestamp when every frame has one, else by stem.

    Stem order is numeric (centisecond stems) with any non-numeric stems after, by name; ties between equal
    timestamps keep stem order. :func:`stream_times` then decides which of the two gives the frame times.
    """
    def by_stem(i):
        t = stem_time_us(stems[i])
        return (t is None, t or 0, str(stems[i]))

    idx = sorted(range(len(stems)), key=by_stem)
    ts = list(timestamps_us)
    if ts and all(t is not None for t in ts):
        idx.sort(key=lambda i: ts[i])
    return idx


def stream_times(timestamps_us, stems, where):
    """Frame times of one stream: sample timestamps when present and strictly increasing, else stems.

    Args:
        timestamps_us: per frame int Unix microseconds or None.
        stems: per frame file stems (centiseconds since the scene's reference time).
        where: file named in errors.
    Returns:
        (times_us list[int], time_source 'timestamp' | 'stem', note or None).
    """
    ts = list(timestamps_us)
    if ts and all(t is not None for t in ts) and np.all(np.diff(np.array(ts, dtype=np.int64)) > 0):
        return [int(t) for t in ts], "timestamp", None
    st = [stem_time_us(s) for s in stems]
    if any(t is None for t in st):
        bad = next(s for s, t in zip(stems, st) if t is None)
        raise BadInput(f"no usable sample timestamps and file stem {bad!r} is not a centisecond count", where)
    if len(st) > 1 and np.any(np.diff(np.array(st, dtype=np.int64)) <= 0):
        raise BadInput("file stems are not strictly increasing", where)
    note = None
    if ts and any(t is not None for t in ts):
        note = "sample timestamps are not strictly increasing; timing taken from file stems"
    return st, "stem", note


def spacing_note(times_us) -> Optional[str]:
    """A note when frame spacing within a stream is not uniform (timing then less reliable)."""
    if len(times_us) < 3:
        return None
    dt = np.diff(np.asarray(times_us, dtype=np.int64))
    if dt.max() - dt.min() > max(0.05 * np.median(dt), 1000):
        return (f"frame spacing is not uniform ({dt.min() / 1e3:.0f}-{dt.max() / 1e3:.0f} ms, median "
                f"{np.median(dt) / 1e3:.0f} ms): timing may be unreliable")
    return None


# --------------------------------------------------------------------------------------------------------------
# Files


def read_rgb(path) -> np.ndarray:
    """PNG (RGBA or RGB, 8-bit) -> RGB uint8 (H, W, 3); alpha dropped. BadInput naming the file otherwise."""
    return cv2.cvtColor(read_bgr(path), cv2.COLOR_BGR2RGB)


def read_bgr(path) -> np.ndarray:
    """PNG (gray, RGB or RGBA, 8-bit) -> BGR uint8 (H, W, 3) as OpenCV decodes it; the decoder drops alpha
    (no separate colour conversion). BadInput naming the file otherwise."""
    data = read_bytes(path)
    # IHDR bit depth: IMREAD_COLOR would silently scale a 16-bit PNG to 8 bits
    if data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 24 and data[12:16] == b"IHDR" and data[24] != 8:
        raise BadInput(f"image is {data[24]}-bit, expected 8-bit", path)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise BadInput("image is truncated or not a decodable image", path)
    return img


def read_depth_npz(path) -> np.ndarray:
    """Depth ``.npz`` key ``data`` -> float32 (H, W) metres, raw (sky stays huge; the assembly masks it)."""
    if not os.path.exists(path):
        raise BadInput("file is missing", path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if isinstance(z, np.ndarray):  # a bare .npy saved under an .npz name
                arr = np.asarray(z)
            else:
                if "data" not in z.files:
                    raise BadInput(f"npz has no 'data' array (has: {', '.join(z.files) or 'nothing'})", path)
                arr = z["data"]
    except BadInput:
        raise
    except (zipfile.BadZipFile, ValueError, OSError, EOFError, KeyError) as e:
        raise BadInput(f"depth npz is corrupt or truncated ({type(e).__name__}: {e})", path) from None
    arr = np.asarray(arr)
    if arr.ndim == 3 and arr.shape[-1] == 1:
        arr = arr[..., 0]
    if arr.ndim != 2 or arr.dtype.kind != "f":
        raise BadInput(f"depth array is {arr.dtype} {arr.shape}, expected float (H, W)", path)
    return arr.astype(np.float32, copy=False)


def ego_pose(T_world_sensor, T_ego_sensor) -> Optional[np.ndarray]:
    """T_world_ego = T_world_sensor @ inv(T_ego_sensor), float64; None when the datum has no pose."""
    if T_world_sensor is None:
        return None
    return np.asarray(T_world_sensor, np.float64) @ geometry.invert_se3(T_ego_sensor)


def forward_camera(calib: dict, candidates) -> Optional[str]:
    """The camera among ``candidates`` whose optical axis (camera +z in ego) is closest to ego +x."""
    best, best_cos = None, -2.0
    for name in candidates:
        c = calib.get(name)
        if c is None or c.is_lidar:
            continue
        axis = c.T_ego_sensor[:3, 2]
        cos = axis[0] / max(np.linalg.norm(axis), 1e-12)
        if cos > best_cos + 1e-12:
            best, best_cos = name, cos
    return best


# --------------------------------------------------------------------------------------------------------------
# The DGP sources' common part


class DGPSource(Source):
    """Base of the sources read through this module (ParallelDomain, RealDriveSim).

    Holds the PNG / depth-npz readers and runs the subclass's :meth:`_discover` once per source object (it walks
    the dataset root); :meth:`list_scenes` and :meth:`startup_notes` share that one listing.
    """

    def __init__(self, root, options):
        super().__init__(root, options)
        self._listing = None

    def _discover(self) -> tuple:
        """(list of SceneTask, list of startup note lines). Called once; subclasses must implement it."""
        raise NotImplementedError

    def _listed(self) -> tuple:
        if self._listing is None:
            self._listing = self._discover()
        return self._listing

    def list_scenes(self) -> list:
        return list(self._listed()[0])

    def startup_notes(self) -> list:
        return list(self._listed()[1])

    @classmethod
    def read_image_bgr(cls, path, reduce: int = 1) -> tuple:
        return read_bgr(path), 1  # PNG: no reduced decode

    @classmethod
    def read_depth(cls, path) -> np.ndarray:
        return read_depth_npz(path)

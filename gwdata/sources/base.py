"""The source plugin interface: what a dataset module maps its raw records onto.

A source is one module with one :class:`Source` subclass and a registry entry (gwdata/sources/__init__.py).
In the parent process it lists scenes cheaply (loading heavy indexes once); each scene becomes a small
picklable :class:`SceneTask`. In a worker, :meth:`Source.load_scene` turns a task into per-camera streams of
:class:`FrameRecord` (paths, calibration, poses, signals, agent boxes) and the source's readers decode files.
Sources never write shards, never assemble clips and never import the model or the synthetic world.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar, Optional

import cv2
import numpy as np

from .. import geometry
from ..errors import BadInput, GwdataError


@dataclass(frozen=True)
class SourceInfo:
    """Typed description of a dataset source."""
    name: str                 # registry name and `gwdata convert NAME`
    version: str              # converter version: bump whenever converted bytes change
    ego_origin: str           # 'rear_axle_ground' | 'rear_axle' | 'box_bottom_centre'
    depth_kind: str           # 'lidar' (sparse, projected) | 'dense'
    default_camera: str
    cameras: tuple            # every camera name the source knows
    description: str = ""
    heading: str = "zyx"      # heading convention of SE(2) trajectories (geometry.HEADING_CONVENTIONS)


@dataclass
class LidarRef:
    """One point cloud to project: file, sensor->ego calibration, and the ego pose at the lidar timestamp.

    ``T_world_ego`` None means the cloud was taken at the camera frame's instant (no time-aware hop).
    """
    path: str
    T_ego_sensor: np.ndarray
    T_world_ego: Optional[np.ndarray] = None


@dataclass
class AgentBoxes:
    """Boxes of other road users at one frame, in world coordinates.

    boxes_world: (N, 7) float64 [x, y, z (box centre), length, width, height, yaw]; track_ids: N stable ids;
    categories: N of gwdata.clip.AGENT_CATEGORIES ('vehicle', 'pedestrian', 'cyclist'; empty = 'unknown').
    Sources keep road users only (no cones, barriers or props).
    """
    track_ids: list
    boxes_world: np.ndarray
    categories: list = field(default_factory=list)


NAN = float("nan")


def unknown_signals() -> dict:
    return {"vx": NAN, "vy": NAN, "ax": NAN, "ay": NAN, "steering": NAN, "yaw_rate": NAN, "command": None}


@dataclass
class FrameRecord:
    """One camera frame as the source provides it (native resolution, native calibration).

    image_path / depth_path may point at files that are absent (e.g. navtrain's future frames): the clip
    assembly marks such frames unavailable. ``T_world_ego`` None marks the pose unknown.
    """
    token: str
    timestamp_us: int
    image_path: Optional[str]
    K: np.ndarray                            # (3, 3) native intrinsics
    T_ego_cam: np.ndarray                    # (4, 4) camera -> ego
    T_world_ego: Optional[np.ndarray]        # (4, 4) ego -> world at the camera timestamp (float64)
    image_hw: Optional[tuple] = None         # native (H, W); None = read from the image file
    distortion: Optional[np.ndarray] = None  # OpenCV (k1, k2, p1, p2, k3); None or zeros = pinhole
    lidar: list = field(default_factory=list)     # LidarRef list (sparse depth)
    depth_path: Optional[str] = None              # dense depth file
    signals: dict = field(default_factory=unknown_signals)  # vx vy ax ay steering yaw_rate (NaN unknown), command
    agents: Optional[AgentBoxes] = None           # None = no annotation at this frame


@dataclass
class SceneTask:
    """A cheap, picklable description of one scene/log, made in the parent process."""
    scene: str
    payload: Any = None


@dataclass
class SceneData:
    """A loaded scene: per-camera time-ordered frame streams plus facts for the clip meta."""
    scene: str
    streams: dict                      # camera name -> list[FrameRecord]
    split: str = ""
    time_source: str = "timestamp"     # 'timestamp' | 'stem'
    notes: list = field(default_factory=list)
    want_tokens: Optional[set] = None  # only clips whose current frame token is in this set (scene filters)
    drivable: Any = None               # gwdata.drivable.DrivableArea in the world frame: clips store it around
                                       # their current pose; None = no map
    map_note: Optional[str] = None     # why a scene that asked for a map has none (one line), else None


class Source:
    """Base class of dataset sources. Subclasses set ``info`` and implement ``list_scenes``/``load_scene``."""

    info: ClassVar[SourceInfo]
    #: extra click options of `gwdata convert NAME` (list of click.Option), added to the common ones.
    cli_options: ClassVar[list] = []
    #: help of this source's --split and --cameras: what the values are and, above all, the default.
    split_help: ClassVar[str] = "Split to convert (default: every scene)."
    cameras_help: ClassVar[str] = ""  # empty: "Camera name, comma-separated list, or 'all' (default: <default_camera>)."

    def __init__(self, root, options: dict):
        self.root = root
        self.options = dict(options)

    def list_scenes(self) -> list:
        """All scenes of the selected split as SceneTask, in a stable order. Runs once, in the parent."""
        raise NotImplementedError

    def split_name(self) -> str:
        """The split recorded in the manifest (default: the --split option, else 'all')."""
        return self.options.get("split") or "all"

    def wanted_tokens(self):
        """The current-frame tokens a scene filter asks for (None: no filter); the runner reports the misses."""
        return None

    def startup_notes(self) -> list:
        """Lines to print when a conversion starts (e.g. which pose source a release has)."""
        return []

    def content_options(self) -> dict:
        """The source options that change converted bytes (they enter the options hash)."""
        return dict(self.options)

    @classmethod
    def load_scene(cls, task: SceneTask, options: dict) -> SceneData:
        """Map one scene's raw records onto frame streams. Runs in a worker; must not reload global indexes."""
        raise NotImplementedError

    # Readers: override for dataset-specific file formats.

    @classmethod
    def read_image(cls, path) -> np.ndarray:
        """RGB uint8 (H, W, 3), contiguous; alpha dropped. Raises BadInput naming the file when it cannot be decoded.

        The public, RGB side of :meth:`read_image_bgr` (the clip assembly works in OpenCV's BGR throughout).
        """
        return cv2.cvtColor(cls.read_image_bgr(path)[0], cv2.COLOR_BGR2RGB)

    @classmethod
    def read_image_bgr(cls, path, reduce: int = 1) -> tuple:
        """(BGR uint8 (H', W', 3) contiguous, r): the image as OpenCV decodes it, with no channel swap.

        A JPEG is decoded at 1/``reduce`` scale by the decoder's DCT scaling (``reduce`` in 1, 2, 4, 8; see
        imaging.jpeg_reduction), other formats at full size; ``r`` is the reduction applied (1 or ``reduce``).
        A JPEG without its end-of-image marker is truncated (OpenCV would decode it silently with grey rows).
        Raises BadInput naming the file when it cannot be decoded.
        """
        data = read_bytes(path)
        is_jpeg = data[:2] == b"\xff\xd8"
        if is_jpeg and not data.rstrip(b"\x00\r\n ").endswith(b"\xff\xd9"):
            raise BadInput("JPEG is truncated (no end-of-image marker)", path)
        r = int(reduce) if is_jpeg else 1
        img = cv2.imdecode(np.frombuffer(data, np.uint8), _REDUCED_COLOR[r])
        if img is None:
            raise BadInput("image is truncated or not a decodable image", path)
        return img, r

    @classmethod
    def read_points(cls, path) -> np.ndarray:
        """(N, 3) float64 points in the sensor frame."""
        raise NotImplementedError(f"{cls.__name__} has no point-cloud reader")

    @classmethod
    def read_depth(cls, path) -> np.ndarray:
        """(H, W) float32 planar depth in metres, raw (invalid values are masked by the assembly)."""
        raise NotImplementedError(f"{cls.__name__} has no dense-depth reader")


_REDUCED_COLOR = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                  8: cv2.IMREAD_REDUCED_COLOR_8}


def split_camera_option(value):
    """The --cameras option: None or '' -> None (the source's default camera), 'all' (any case) -> 'all',
    otherwise the comma-separated (or list) names, stripped and de-duplicated in order."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    names = [str(n).strip() for n in (value if isinstance(value, (list, tuple)) else str(value).split(","))]
    names = [n for n in names if n]
    if [n.lower() for n in names] == ["all"]:
        return "all"
    return list(dict.fromkeys(names))


def known_cameras(names, known, dataset: str) -> list:
    """``names`` if every one is in ``known``, else a one-line error listing the known cameras."""
    bad = [n for n in names if n not in known]
    if bad or not names:
        raise GwdataError(f"unknown {dataset} camera(s) {', '.join(bad) or '(none)'}; known: {', '.join(known)}, all")
    return list(names)


def read_bytes(path) -> bytes:
    """A raw input file's bytes; a missing or unreadable file raises BadInput naming it."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except FileNotFoundError:
        raise BadInput("file is missing", path) from None
    except OSError as e:
        raise BadInput(f"cannot be read ({e.strerror})", path) from None
    if not data:
        raise BadInput("file is empty (a truncated download?)", path)
    return data


def fill_motion_from_poses(frames: list) -> None:
    """Fill NaN velocity/acceleration/yaw rate of each frame from finite differences of the stream's poses.

    Used by sources with no stored ego motion (DGP, nuScenes scenes without CAN). Frames without a pose stay NaN.
    No difference spans more than geometry.MAX_GAP_STEPS x the stream's step (the median interval of all its
    frames, posed or not), so across dropped frames or a missing pose the values stay unknown.
    """
    idx = [i for i, f in enumerate(frames) if f.T_world_ego is not None]
    if len(idx) < 2:
        return
    step = float(np.median(np.diff([f.timestamp_us for f in frames]))) * 1e-6
    times = np.array([frames[i].timestamp_us for i in idx], dtype=np.float64) * 1e-6
    poses = np.stack([frames[i].T_world_ego for i in idx])
    for k, i in enumerate(idx):
        m = geometry.ego_motion_from_poses(times, poses, k, max_gap_s=geometry.MAX_GAP_STEPS * step)
        s = frames[i].signals
        for name in ("vx", "vy", "ax", "ay", "yaw_rate"):
            if not np.isfinite(s.get(name, NAN)):
                s[name] = m[name]


"""Clip assembly: per-camera frame streams -> encoded clips, shared by every source.

Frames are chosen at the clip step from timestamps (never by assuming a rate) and clips never span a gap
larger than 1.5 x step. Each source frame is decoded, undistorted, resized, projected and encoded once per
stream however many overlapping clips hold it. Geometry (relative poses, pose encoding, trajectory, ego status,
agents) is computed here from the poses the source provides.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections import Counter
from dataclasses import asdict, dataclass
from typing import Optional

import numpy as np

from . import clip as clipfmt
from . import depth_quality, geometry, imaging, undistorted_region
from .errors import BadInput, GwdataError

STEP_TOLERANCE = 0.2    # consecutive clip frames are less than 20 % off the step apart

# Clip skip reasons: the keys of StreamAssembler.skipped, of done records' clip_skips and of the summary. Code and
# tests refer to these names, never to the prose, so a reworded reason cannot leave a check that always passes.
SKIP_SHORT_CHAIN = "chain of frames shorter than a clip"
SKIP_OBSERVED_MISSING = "observed frame lacks sensor data"
SKIP_NO_TRAJECTORY = "trajectory unavailable (--require-trajectory)"
SKIP_REASONS = (SKIP_SHORT_CHAIN, SKIP_OBSERVED_MISSING, SKIP_NO_TRAJECTORY)


@dataclass(frozen=True)
class ClipOptions:
    """Conversion options shared by every source (the `gwdata convert` common options)."""
    n_obs: int = 4
    n_fut: int = 4
    step_s: float = 0.5
    stride: int = 1
    width: int = imaging.DEFAULT_WIDTH
    size: Optional[tuple] = None      # (W, H); None: width x the 16:9 height (or the native aspect's)
    native_res: bool = False
    native_aspect: bool = False       # height from the native image's aspect instead of 16:9
    min_depth: float = 1.0
    max_depth: float = 150.0
    require_trajectory: bool = False

    def __post_init__(self):
        # contradictory or impossible values would silently give all-zero depth flagged available: refuse them
        problem = options_problem(self)
        if problem:
            raise GwdataError(problem)

    @property
    def n_frames(self) -> int:
        return self.n_obs + self.n_fut

    @property
    def output_size(self):
        """(W, H) every frame is cropped (about the principal point) and resized to, or None when the height
        follows each camera's native aspect (``native_aspect``) or the native grid is kept (``native_res``).

        The default, ``width`` x the multiple of 14 nearest ``width`` * 9 / 16 (518x294), is shared by every
        source, so the four converters' default outputs mix without reconversion.
        """
        if self.size is not None:
            return tuple(int(x) for x in self.size)
        if self.native_res or self.native_aspect:
            return None
        return (int(self.width), max(imaging.PATCH, int(round(self.width * 9 / 16 / imaging.PATCH)) * imaging.PATCH))

    def as_dict(self) -> dict:
        d = asdict(self)
        d["size"] = list(self.size) if self.size is not None else None
        return d


def options_problem(o: ClipOptions):
    """The one-line reason ``o`` cannot be converted with (contradictory or impossible values), or None."""
    if o.n_obs < 1 or o.n_fut < 0 or o.stride < 1:
        return "--obs-frames >= 1, --future-frames >= 0 and --stride >= 1 are required"
    if not (math.isfinite(o.step_s) and o.step_s > 0):
        return f"--step must be a positive number of seconds, got {o.step_s}"
    if not (math.isfinite(o.max_depth) and 0 < o.max_depth <= clipfmt.MAX_STORED_DEPTH):
        return f"--max-depth must be in (0, {clipfmt.MAX_STORED_DEPTH:.2f}] m (16-bit depth storage), got {o.max_depth}"
    if not (math.isfinite(o.min_depth) and o.min_depth > 0):
        return f"--min-depth must be a positive number of metres, got {o.min_depth}"
    if o.min_depth >= o.max_depth:
        return (f"--min-depth {o.min_depth:g} m is not below --max-depth {o.max_depth:g} m: "
                "no depth could be kept")
    if o.size is not None and o.native_res:
        return "--size and --native-res exclude each other"
    if o.native_aspect and (o.size is not None or o.native_res):
        return "--native-aspect applies to --width only: it excludes --size and --native-res"
    if o.width < imaging.PATCH or (o.size is not None and min(o.size) < imaging.PATCH):
        return f"output width and height must be at least {imaging.PATCH} (one ViT patch)"
    return None


def options_hash(clip_options: ClipOptions, source_options: dict, source_name: str, version: str) -> str:
    blob = json.dumps({"clip": clip_options.as_dict(), "source": source_options, "name": source_name,
                       "version": version}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def next_at_step(t_us: np.ndarray, i: int, step_s: float):
    """Index of the frame after frame ``i`` spaced nearest to ``step_s`` among those less than
    ``STEP_TOLERANCE`` x step off it (0.1 s at 0.5 s, the format sheets' gap rule), or None (a gap)."""
    step = int(round(step_s * 1e6))
    tol = int(round(STEP_TOLERANCE * step))
    lo = np.searchsorted(t_us, t_us[i] + step - tol, side="right")  # strictly within the tolerance
    hi = np.searchsorted(t_us, t_us[i] + step + tol, side="left")
    if lo >= hi:
        return None
    cand = np.arange(lo, hi)
    return int(cand[np.argmin(np.abs(t_us[cand] - t_us[i] - step))])


def select_frames(timestamps_us, step_s: float) -> list:
    """Split a stream into chains of frames spaced ``step_s`` apart, chosen from the timestamps.

    Each next frame is :func:`next_at_step` of the last, so a chain never spans a gap (in particular none
    larger than 1.5 x step). Every frame not yet in a chain starts one, so a stream faster than the step gives
    one chain per phase (10 Hz at 0.5 s: five interleaved chains, frames 0, 5, 10... then 1, 6, 11...) and no
    frame is wasted; chains are disjoint, so each frame is the current frame of at most one clip. Returns lists
    of stream indices, ordered by their first frame.
    """
    t = np.asarray(timestamps_us, dtype=np.int64)
    if t.size and np.any(np.diff(t) <= 0):
        raise BadInput("frame timestamps are not strictly increasing")
    used = np.zeros(len(t), dtype=bool)
    chains = []
    for i in range(len(t)):
        if used[i]:
            continue
        chain = [i]
        used[i] = True
        while (j := next_at_step(t, chain[-1], step_s)) is not None and not used[j]:
            chain.append(j)
            used[j] = True
        chains.append(chain)
    return chains


@dataclass
class FrameProduct:
    jpeg: Optional[bytes]
    depth_png: Optional[bytes]
    K_out: np.ndarray
    out_hw: tuple
    missing: list  # human-readable reasons for unavailable items
    valid_share: float = 1.0  # share of output pixels the native image covers (undistorted_region)


class StreamAssembler:
    """Turns one camera stream of FrameRecords into encoded clips (member dicts).

    After iterating :meth:`clips`, ``skipped`` counts clip-level skip reasons and ``examples`` holds one example
    message per reason; ``future_unavailable`` counts clips written with some future frame unavailable.

    ``frame_records`` lists the frames noted bad by :meth:`note_frame` (a source file of the frame exists but
    cannot be read or decoded: kind ``frame``; a quality check flagged an item unavailable: kind ``warning``;
    a file that is simply absent is no record, as partial distributions such as navtrain ship only some
    blobs: the item is unavailable and the clip-skip counts say so), each a dict
    ``{kind, scene, camera, token, timestamp_us, file, reason, clips, flagged}`` where ``clips`` are the keys of
    the clips not written because the frame was one of their observed frames and ``flagged`` the keys of clips
    written with the frame flagged unavailable. Such a frame costs only the clips that use it.
    """

    def __init__(self, source_cls, scene, camera: str, frames: list, opts: ClipOptions, header: dict,
                 drivable=None):
        self.src = source_cls
        self.drivable = drivable  # gwdata.drivable.DrivableArea (world frame) or None
        self.map_clips = 0
        self.scene = scene
        self.camera = camera
        self.frames = frames
        self.opts = opts
        self.header = header  # source, split, converter, options_hash, ego_origin, depth_kind, time_source, heading
        self.skipped = Counter()
        self.examples = {}
        self.future_unavailable = 0
        self.frames_processed = 0
        self.requested, self.emitted = set(), set()
        self.frame_records = []
        self._frame_notes = {}  # stream index -> its records
        self._cache = {}
        self._pose_valid = {}
        self._next_traj = {}  # stream index -> next frame at the trajectory step (None: a gap)
        self._undistort = imaging.Undistorter()
        self._depth_tally = depth_quality.DepthTally(opts.min_depth, opts.max_depth)
        self._depth_stats = None  # () -> SampleStats of the frame whose depth _depth made last
        self._plan = None
        self._times = np.array([f.timestamp_us for f in frames], dtype=np.int64)

    # ---------------------------------------------------------------- per-frame work (once per frame)

    def note_frame(self, j: int, kind: str, file, reason: str) -> None:
        """Record that stream frame ``j`` is bad (see the class docstring); one record per (frame, kind)."""
        if kind not in ("frame", "warning"):
            raise ValueError(f"frame record kind {kind!r}: use 'frame' or 'warning'")
        reason = str(reason).strip().splitlines()[0] if str(reason).strip() else "unknown"
        for rec in self._frame_notes.get(j, []):
            if rec["kind"] == kind:
                if reason not in rec["reason"].split("; "):
                    rec["reason"] += f"; {reason}"
                return
        f = self.frames[j]
        rec = {"kind": kind, "scene": str(self.scene), "camera": self.camera, "token": str(f.token),
               "timestamp_us": int(f.timestamp_us), "file": None if file is None else str(file), "reason": reason,
               "clips": [], "flagged": []}
        self._frame_notes.setdefault(j, []).append(rec)
        self.frame_records.append(rec)

    def _frame_failed(self, j: int, e: BadInput, missing: list) -> None:
        """A source file of frame j is missing or unreadable: the item is unavailable, the frame recorded."""
        msg = str(e)
        missing.append(msg)
        reason = msg[len(e.path) + 2:] if e.path and msg.startswith(f"{e.path}: ") else msg
        self.note_frame(j, "frame", e.path, reason)

    def _native_hw(self, frame, image=None):
        if frame.image_hw is not None:
            hw = tuple(int(x) for x in frame.image_hw)
            if image is not None and image.shape[:2] != hw:
                raise BadInput(f"image is {image.shape[1]}x{image.shape[0]}, the records say {hw[1]}x{hw[0]}",
                               frame.image_path)
            return hw
        return None if image is None else image.shape[:2]

    def _plan_for(self, frame, hw):
        key = (np.asarray(frame.K, np.float64).tobytes(), tuple(hw))
        if self._plan is None or self._plan[0] != key:
            o = self.opts
            try:
                plan = imaging.plan_output(frame.K, hw, width=o.width, size=o.output_size, native=o.native_res)
            except ValueError as e:
                raise BadInput(str(e), frame.image_path) from None
            self._plan = (key, plan)
        return self._plan[1]

    def _product(self, j: int) -> FrameProduct:
        if j in self._cache:
            return self._cache[j]
        f = self.frames[j]
        missing = []
        image, r = None, 1
        try:
            if f.image_path is None:
                missing.append("no image")
            elif not os.path.exists(f.image_path):
                # not an error: partial distributions (navtrain) ship only some blobs; the item is unavailable
                missing.append(f"image {f.image_path} missing")
            else:
                image, r = self._read_image(f)  # BGR, decoded at 1/r scale
        except BadInput as e:  # one unreadable image costs only the clips that observe this frame
            image = None
            self._frame_failed(j, e, missing)
        hw = self._native_hw(f, image if r == 1 else None) or self._stream_hw()
        if hw is None:
            raise BadInput(f"no image of camera {self.camera} exists to take the native size from")
        plan = self._plan_for(f, hw)
        jpeg = None
        if image is not None:  # BGR end to end (decode, resample, encode): no channel swap on the hot path
            if imaging.has_distortion(f.distortion):
                out = self._undistort(image, f.K, f.distortion, plan, reduce=r)
            else:
                out = imaging.resample_image(image, plan, reduce=r)
            jpeg = clipfmt.encode_jpeg_bgr(out)
        try:
            depth = self._depth(f, plan, hw, missing)
        except BadInput as e:
            depth = None
            self._frame_failed(j, e, missing)
        valid_share = 1.0
        if imaging.has_distortion(f.distortion):  # pincushion corners show no scene: they carry no depth
            inside = undistorted_region.valid_mask(f.K, f.distortion, plan, hw, imaging.Undistorter.oversample_for(r),
                                                   reduce=r)
            valid_share = undistorted_region.share(inside)
            if depth is not None:
                depth = np.where(inside, depth, 0).astype(np.float32)
        if depth is not None:  # source depth (nearly) empty after the range cut is a unit/option error, not data
            src_file = f.depth_path or f.lidar[0].path
            problem = self._depth_tally.check(depth, self._depth_stats, src_file)
            if problem:
                depth = None
                missing.append(problem)
                self.note_frame(j, "warning", src_file, problem)
        prod = FrameProduct(jpeg, clipfmt.encode_depth_png(depth) if depth is not None else None, plan.K_out,
                            tuple(plan.out_hw), missing, valid_share)
        self._cache[j] = prod
        self.frames_processed += 1
        return prod

    def _read_image(self, f):
        """(BGR image, r) of frame f, checked against the native size its records give. A JPEG is decoded at
        1/r scale when the records give that size and the output is small enough (imaging.jpeg_reduction)."""
        if f.image_hw is None:
            image, r = self.src.read_image_bgr(f.image_path)
            self._native_hw(f, image)
            return image, r
        hw = tuple(int(x) for x in f.image_hw)
        image, r = self.src.read_image_bgr(f.image_path, imaging.jpeg_reduction(hw, self._plan_for(f, hw)))
        if r == 1:
            self._native_hw(f, image)
        elif image.shape[:2] != imaging.reduced_hw(hw, r):
            H, W = image.shape[:2]
            raise BadInput(f"image decodes to {W}x{H} at 1/{r} scale, the records say {hw[1]}x{hw[0]}",
                           f.image_path)
        return image, r

    def _stream_hw(self):
        for f in self.frames:
            if f.image_hw is not None:
                return tuple(f.image_hw)
        for f in self.frames:
            if f.image_path and os.path.exists(f.image_path):
                try:
                    return self.src.read_image_bgr(f.image_path)[0].shape[:2]
                except BadInput:  # recorded when that frame itself is processed
                    continue
        return None

    def _depth(self, f, plan, native_hw, missing):
        o = self.opts
        if f.depth_path is not None:
            if not os.path.exists(f.depth_path):
                missing.append(f"depth {f.depth_path} missing")
                return None
            raw = np.asarray(self.src.read_depth(f.depth_path), dtype=np.float32)
            if raw.shape != tuple(native_hw):
                raise BadInput(f"depth is {raw.shape[1]}x{raw.shape[0]}, image is {native_hw[1]}x{native_hw[0]}",
                               f.depth_path)
            if imaging.has_distortion(f.distortion):  # the camera's, not the frame's problem: fails the scene
                raise GwdataError(f"dense depth of a distorted camera ({self.camera}) is not supported", f.depth_path)
            self._depth_stats = lambda raw=raw: depth_quality.dense_stats(raw, o.min_depth, o.max_depth)
            return imaging.resample_depth(raw, plan, max_depth=o.max_depth)  # masks the raw values it samples
        if not f.lidar:
            missing.append("no depth source")
            return None
        clouds = []  # (points in the sensor frame, T_cam_sensor)
        T_world_cam = None if f.T_world_ego is None else f.T_world_ego @ f.T_ego_cam
        for ref in f.lidar:
            if not os.path.exists(ref.path):
                missing.append(f"point cloud {ref.path} missing")
                return None
            # sources reject NaN poses; this guard keeps a bad one from silently emptying a depth map
            if any(T is not None and not np.all(np.isfinite(T)) for T in (ref.T_world_ego, f.T_world_ego)):
                missing.append(f"point cloud {ref.path}: ego pose not finite")
                return None
            pts = self.src.read_points(ref.path)
            if ref.T_world_ego is not None and T_world_cam is not None:
                # time-aware chain: sensor -> ego(t_lidar) -> world -> ego(t_cam) -> camera
                T_cam_sensor = geometry.invert_se3(T_world_cam) @ ref.T_world_ego @ ref.T_ego_sensor
            else:
                T_cam_sensor = geometry.invert_se3(f.T_ego_cam) @ ref.T_ego_sensor
            clouds.append((pts, T_cam_sensor))

        if len(clouds) == 1:  # the common case: transform and projection in one pass
            depth, seen = geometry.project_to_depth_counted(clouds[0][0], plan.K_out, plan.out_hw, o.min_depth,
                                                            o.max_depth, T_cam_points=clouds[0][1])
        else:
            pts = np.concatenate([geometry.transform_points(T, p) for p, T in clouds])
            depth, seen = geometry.project_to_depth_counted(pts, plan.K_out, plan.out_hw, o.min_depth, o.max_depth)
        # the depth check's counts come from the projection itself: no second pass over the points
        self._depth_stats = lambda: depth_quality.SampleStats(seen.in_view, seen.kept, seen.median_in_view)
        return depth

    # ---------------------------------------------------------------- per-clip geometry

    def _pose_ok(self, j):
        if j not in self._pose_valid:
            T = self.frames[j].T_world_ego
            self._pose_valid[j] = T is not None and geometry.is_finite_pose(T)
        return self._pose_valid[j]

    def _future_slots(self, c: int, count: int) -> list:
        """The next ``count`` frames after ``c`` at 0.5 s steps (e.g. nuScenes' next 8 keyframes), each chosen
        from the previous one like clip frames; slots after a gap are None."""
        slots, last = [], c
        for _ in range(count):
            if last is not None:  # each clip asks for the same chains (trajectory, agents): look each step up once
                if last not in self._next_traj:
                    self._next_traj[last] = next_at_step(self._times, last, clipfmt.TRAJECTORY_STEP_S)
                last = self._next_traj[last]
            slots.append(last)
        return slots

    def _trajectory(self, c: int):
        slots = self._future_slots(c, clipfmt.TRAJECTORY_POSES)
        if not self._pose_ok(c) or any(s is None or not self._pose_ok(s) for s in slots):
            return None
        fut = np.stack([self.frames[s].T_world_ego for s in slots])
        return geometry.trajectory_from_poses(fut, self.frames[c].T_world_ego, self.header.get("heading", "zyx"))

    def _agents(self, c: int):
        cur = self.frames[c]
        if cur.agents is None or not self._pose_ok(c):
            return None
        slots = [c] + self._future_slots(c, clipfmt.TRAJECTORY_POSES)
        ids, category, seen = [], {}, []  # seen: (slot position, that slot's agents)
        for p, s in enumerate(slots):
            if s is not None and self.frames[s].agents is not None:
                a = self.frames[s].agents
                cats = a.categories or ["unknown"] * len(a.track_ids)
                for t, cat in zip(a.track_ids, cats):
                    if t not in category:
                        ids.append(t)
                        category[t] = cat
                if len(a.track_ids):
                    seen.append((p, a))
        boxes = np.zeros((len(slots), len(ids), 7), np.float64)
        valid = np.zeros((len(slots), len(ids)), bool)
        if seen:  # every slot's boxes in one transform: per-slot numpy calls cost more than the maths
            col = {t: k for k, t in enumerate(ids)}
            b = np.concatenate([np.asarray(a.boxes_world, dtype=np.float64).reshape(-1, 7) for _, a in seen])
            p = np.concatenate([np.full(len(a.track_ids), pos) for pos, a in seen])
            k = np.array([col[t] for _, a in seen for t in a.track_ids])
            T_cur_world = geometry.invert_se3(cur.T_world_ego)
            yaw_cur = geometry.yaw_of(cur.T_world_ego, self.header.get("heading", "zyx"))
            boxes[p, k, :3] = geometry.transform_points(T_cur_world, b[:, :3])
            boxes[p, k, 3:6] = b[:, 3:6]
            boxes[p, k, 6] = geometry.wrap_angle(b[:, 6] - yaw_cur)
            valid[p, k] = True
        return {"boxes": boxes.astype(np.float32), "valid": valid, "track_ids": np.array(ids, dtype=str),
                "categories": np.array([category[t] for t in ids], dtype=str)}

    def _ego_status(self, c: int, trajectory):
        s = self.frames[c].signals
        vals = [s.get(k, np.nan) for k in ("vx", "vy", "ax", "ay", "steering", "yaw_rate")]
        cmd = s.get("command")
        if cmd is None:
            cmd = geometry.driving_command_from_trajectory(trajectory)
        status = np.array(list(vals) + list(np.asarray(cmd, np.float32)), np.float32)
        valid = np.isfinite(status)
        return status, valid

    def _skip(self, reason: str, example: str):
        self.skipped[reason] += 1
        self.examples.setdefault(reason, example)

    def clips(self, want_tokens=None):
        """Yield encoded clips (ordered member dicts) of this stream.

        With ``want_tokens``, only clips whose current frame is one of them; ``requested`` then holds the wanted
        tokens this stream has and ``emitted`` those that became a clip's current frame.
        """
        o = self.opts
        F = o.n_frames
        if want_tokens is not None:
            self.requested = {f.token for f in self.frames if f.token in want_tokens}
        for seg in select_frames(self._times, o.step_s):
            if len(seg) < F:
                self._skip(SKIP_SHORT_CHAIN, f"{self.scene}/{self.camera}: {len(seg)} "
                           f"frames at {o.step_s}s steps from frame {self.frames[seg[0]].token}, a clip needs {F}")
                continue
            for a in range(0, len(seg) - F + 1, o.stride):
                idx = seg[a:a + F]
                for j in [j for j in self._cache if j < idx[0]]:
                    del self._cache[j]  # windows only move forward: bound memory on long logs
                c = idx[o.n_obs - 1]
                token = self.frames[c].token
                if want_tokens is not None and token not in want_tokens:
                    continue
                clip = self._clip(idx, c)
                if clip is not None:
                    self.emitted.add(token)
                    yield clip
        problem = self._depth_tally.scene_problem()  # every frame's depth empty: the scene, not a frame, is bad
        if problem:
            raise BadInput(f"{self.scene}/{self.camera}: {problem}", self._depth_tally.first_file)

    def _clip_key(self, c: int) -> str:
        return clipfmt.sanitize_key(f"{self.scene}_{self.camera}_{self.frames[c].token}")

    def _clip(self, idx: list, c: int):
        o = self.opts
        frames = [self.frames[j] for j in idx]
        prods = [self._product(j) for j in idx]
        key = self._clip_key(c)
        lacking = [k for k in range(o.n_obs) if prods[k].jpeg is None or prods[k].depth_png is None]
        if lacking:
            k = lacking[0]
            recs = [r for kk in lacking for r in self._frame_notes.get(idx[kk], [])]
            for r in recs:
                if key not in r["clips"]:
                    r["clips"].append(key)
            self._skip(SKIP_OBSERVED_MISSING,
                       f"{self.scene}/{self.camera} frame {frames[k].token}: {'; '.join(prods[k].missing)}")
            return None
        trajectory = self._trajectory(c)
        if trajectory is None and o.require_trajectory:
            self._skip(SKIP_NO_TRAJECTORY, f"{self.scene}/{self.camera} {frames[0].token}")
            return None
        F = len(idx)
        pose_ok = [self._pose_ok(j) for j in idx]
        nan44 = np.full((4, 4), np.nan)
        T_world_ego = np.stack([f.T_world_ego if ok else nan44 for f, ok in zip(frames, pose_ok)])
        T_ego_cam = np.stack([np.asarray(f.T_ego_cam, np.float64) for f in frames])
        rel = geometry.relative_poses(T_world_ego @ T_ego_cam)
        K_out = np.stack([p.K_out for p in prods])
        hw = prods[0].out_hw
        if any(p.out_hw != hw for p in prods):
            raise BadInput(f"{self.scene}/{self.camera}: frames of one clip have different output sizes "
                           f"{sorted({p.out_hw for p in prods})} (native size or intrinsics change mid-stream)")
        pose_enc = np.full((F, 9), np.nan)
        ok_rel = np.isfinite(rel).all(axis=(1, 2))
        if ok_rel.any():
            pose_enc[ok_rel] = geometry.extrinsic_to_pose_encoding(rel[ok_rel], K_out[ok_rel], hw)
        if pose_ok[self.opts.n_obs - 1]:
            T_cur_ego = geometry.invert_se3(T_world_ego[o.n_obs - 1]) @ T_world_ego
        else:
            T_cur_ego = np.full((F, 4, 4), np.nan)
        agents = self._agents(c)
        drivable = None
        if self.drivable is not None and pose_ok[o.n_obs - 1]:  # in the trajectory's SE(2) frame
            drivable = self.drivable.around(geometry.se2_from_poses(T_world_ego[o.n_obs - 1],
                                                                    self.header.get("heading", "zyx")))
            self.map_clips += 1
        status, status_valid = self._ego_status(c, trajectory)
        image_av = [p.jpeg is not None for p in prods]
        depth_av = [p.depth_png is not None for p in prods]
        if not all(image_av) or not all(depth_av):
            self.future_unavailable += 1
            for k in range(F):
                if not (image_av[k] and depth_av[k]):
                    for r in self._frame_notes.get(idx[k], []):
                        r["flagged"].append(key)
        cur = self.frames[c]
        h = self.header
        meta = {
            "schema_version": clipfmt.SCHEMA_VERSION, "source": h["source"], "split": h["split"],
            "scene": str(self.scene), "camera": self.camera,
            "key": key,
            "current_token": str(cur.token), "frame_tokens": [str(f.token) for f in frames],
            "timestamps_us": [int(f.timestamp_us) for f in frames], "n_obs": o.n_obs, "n_fut": o.n_fut,
            "step_s": o.step_s, "image_hw": [int(hw[0]), int(hw[1])], "ego_origin": h["ego_origin"],
            "depth_kind": h["depth_kind"], "converter": h["converter"], "options_hash": h["options_hash"],
            "time_source": h.get("time_source", "timestamp"),
            "valid_share": [p.valid_share for p in prods],
            "available": {"image": image_av, "depth": depth_av, "pose": pose_ok,
                          "trajectory": trajectory is not None, "ego_status": bool(np.isfinite(status[0])),
                          "agents": agents is not None},
        }
        if drivable is not None:  # absent rather than false without a map: clips of other sources keep their bytes
            meta["available"]["map"] = True
        arrays = {"intrinsics": K_out, "T_ego_cam": T_ego_cam, "rel_pose": rel, "pose_enc": pose_enc,
                  "T_cur_ego": T_cur_ego,
                  "trajectory": trajectory if trajectory is not None else np.full((8, 3), np.nan),
                  "ego_status": status, "ego_status_valid": status_valid, "agents": agents, "map": drivable}
        return clipfmt.assemble_members(meta, arrays, [p.jpeg for p in prods], [p.depth_png for p in prods])

"""Check one chunk of a dataset's clips (a worker's job): decode each stored frame once, run every per-frame,
per-transition and per-clip check, and return mergeable, bounded results.

Frames shared by overlapping clips are decoded and checked once: decoded frames are cached by (scene, camera,
frame token, CRC32 of the stored bytes), and warp transitions by their two tokens and the bytes of their
``rel_pose``. Caches hold one stream at a time (they are cleared when the scene or camera changes) and at most
a few clips' frames, so memory stays bounded.
"""

from __future__ import annotations

import re
import time
import zipfile
import zlib
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import NamedTuple

import cv2
import numpy as np

from .. import clip as clipfmt
from ..dataset import open_dataset
from ..errors import GwdataError
from ..shards import RangeReader
from . import alignment, chain, drivable_area, integrity, schema, values, warp
from .batch import layout_of
from .catalog import new_checks
from .findings import FAIL, PASS, Histogram, status_of
from .sparse import SparseDepth
from .thresholds import thresholds_for

SMALL_FIELDS = ("meta", "intrinsics", "T_ego_cam", "rel_pose", "pose_enc", "T_cur_ego", "trajectory",
                "ego_status", "ego_status_valid", "agents", "map")
DEPTH_BINS = np.concatenate([[0.0], np.geomspace(0.1, 300.0, 61)])
WARP_BINS = np.concatenate([[0.0], np.geomspace(1e-4, 2.0, 57)])


@dataclass
class ChunkResult:
    """What a worker returns for its clips (everything mergeable; sizes independent of the clip count)."""
    depth_kind: str
    checks: dict
    depth_hist: Histogram = field(default_factory=lambda: Histogram(DEPTH_BINS))
    warp_hist: Histogram = field(default_factory=lambda: Histogram(WARP_BINS))
    align: dict = field(default_factory=dict)        # "scene/camera" -> AlignmentAccumulator
    formats: set = field(default_factory=set)        # distinct (schema, n_obs, n_fut, step, H, W, depth_kind)
    clips: int = 0
    frames: int = 0
    transitions: int = 0
    decode_s: float = 0.0
    check_s: float = 0.0

    def merge(self, other: "ChunkResult"):
        for k, c in other.checks.items():
            self.checks[k].merge(c)
        self.depth_hist.merge(other.depth_hist)
        self.warp_hist.merge(other.warp_hist)
        for k, acc in other.align.items():
            if k in self.align:
                self.align[k].merge(acc)
            else:
                self.align[k] = acc
        self.formats |= other.formats
        for k in ("clips", "frames", "transitions", "decode_s", "check_s"):
            setattr(self, k, getattr(self, k) + getattr(other, k))


class _LRU(OrderedDict):
    def __init__(self, cap):
        super().__init__()
        self.cap = cap

    def __setitem__(self, k, v):
        super().__setitem__(k, v)
        self.move_to_end(k)
        while len(self) > self.cap:
            self.popitem(last=False)

    put = __setitem__


class _Frame(NamedTuple):
    grey: np.ndarray            # (H, W) uint8, or None
    depth: np.ndarray           # (H, W) float32 metres, or None
    sparse: SparseDepth         # the returns of a sparse depth map, or None
    key: tuple                  # (segment, segment frame, token)


_FRAME_MEMBER = re.compile(r"^f(\d+)(\..+)$")


class ChunkScanner:
    """Runs the checks over clips of one dataset in stored order (one instance per worker job).

    Clips are walked segment by segment (format v2: a segment stores each frame of a stream once). Every member
    is read through :meth:`gwdata.ClipDataset.read_members`, which checks it against the CRC32 in the index; a
    segment frame (segment key, frame number inside the segment) is decoded and checked once however many clips
    hold it.
    """

    BATCH = 64  # clips per batched per-clip check: numpy's per-call cost shared, memory still small

    def __init__(self, manifest_path: str, depth_kind: str):
        self.ds = open_dataset(manifest_path)
        self.kind = depth_kind
        self.th = thresholds_for(depth_kind)
        self.result = ChunkResult(depth_kind, new_checks(self.th))
        self.checks = self.result.checks
        self.reader = RangeReader()
        self.folder = self.ds.folder
        self._segment = None
        self._headers_ok = set()
        self._frames = _LRU(64)
        # frames whose per-frame checks ran (in the first clip holding them that passed the layout check)
        self._checked = _LRU(64)
        self._warps = _LRU(64)
        # member bytes already CRC-checked in this segment, by index entry (offset, size, CRC): overlapping clips
        # share frames, whose members are then read and checked once. A clip adds ~4 entries (its newest frame's two, its own meta and
        # npz), so 128 keep a frame through the 8-16 clips that hold it (~8 MB at 518 wide)
        self._members = _LRU(128)
        self._pending = []  # decoded small fields of clips awaiting the batched per-clip checks
        self._layout = None

    # ------------------------------------------------------------------ integrity of one clip's bytes
    def _headers(self, row: dict) -> list:
        """Problems of the tar headers in front of each member the index lists for this clip."""
        path = str(self.folder / row["shard"])
        start = int(row["segment_start"])
        problems = []
        for name, off, size in zip(row["member_names"], row["member_offsets"], row["member_sizes"]):
            if off in self._headers_ok:  # a segment frame shared with an earlier clip: already checked
                continue
            want = name
            m = _FRAME_MEMBER.match(name)
            if m:  # clip frame i is segment frame segment_start + i
                want = f"f{start + int(m.group(1))}{m.group(2)}"
            try:
                p = integrity.header_problem(path, self.reader.read, int(off), int(size), want, row["segment"])
            except GwdataError as e:
                p = str(e)
            if p:
                problems.append(p)
            else:
                self._headers_ok.add(off)
        return problems

    def _read(self, i: int, row: dict):
        problems = self._headers(row)
        self.checks["integrity.index"].add(row["key"], FAIL if problems else PASS, reason="; ".join(problems[:2]))
        try:
            members = self.ds.read_members(i, _shared=self._members)
        except GwdataError as e:
            self.checks["integrity.members"].add(row["key"], FAIL, reason=str(e))
            return None
        self.checks["integrity.members"].add(row["key"], PASS)
        return None if problems else members

    # ------------------------------------------------------------------ frames (decoded once)
    def _frame(self, meta, i: int, members: dict) -> "_Frame":
        """Clip frame i, decoded (or found in the cache): grey image (the checks need no colour), depth and,
        for sparse depth, its returns."""
        key = (meta.get("segment"), int(meta.get("segment_start", 0)) + i, meta["frame_tokens"][i])
        hit = self._frames.get(key)
        if hit is not None:
            return hit
        jpg = members.get(clipfmt.image_member(i))
        png = members.get(clipfmt.depth_member(i))
        grey = clipfmt.decode_jpeg_grey(jpg) if jpg is not None else None
        depth = clipfmt.decode_depth_png(png) if png is not None else None
        sp = SparseDepth(depth) if depth is not None and self.kind != "dense" else None
        f = _Frame(grey, depth, sp, key)
        self._frames.put(key, f)
        return f

    def scan(self, indices, rows):
        for i, row in zip(indices, rows):
            self._scan_clip(int(i), row)
        t = time.process_time()
        self._flush()
        self.result.check_s += time.process_time() - t
        self.reader.close()
        return self.result

    def _scan_clip(self, i, row):
        r, th, checks = self.result, self.th, self.checks
        t0 = time.process_time()
        if row["segment"] != self._segment:
            self._segment = row["segment"]
            self._headers_ok.clear()
            self._frames.clear()
            self._checked.clear()
            self._warps.clear()
            self._members.clear()
        members = self._read(i, row)
        if members is None:
            checks["integrity.decode"].add(row["key"], FAIL, reason=f"clip {row['key']} in {row['shard']} not "
                                                                    "decoded: its bytes are not intact")
            return
        try:
            clip = clipfmt.decode_clip(members, fields=SMALL_FIELDS)
            meta = clip["meta"]
            F = meta["n_obs"] + meta["n_fut"]
            frames = [self._frame(meta, k, members) for k in range(F)]
        except (ValueError, KeyError, TypeError, OSError, zipfile.BadZipFile, cv2.error) as e:
            checks["integrity.decode"].add(row["key"], FAIL, reason=f"clip {row['key']} in {row['shard']} does not "
                                                                    f"decode ({type(e).__name__}: {e})")
            return
        checks["integrity.decode"].add(row["key"], PASS)
        t1 = time.process_time()
        r.decode_s += t1 - t0
        r.clips += 1
        if not schema.check_layout(clip, checks):
            r.check_s += time.process_time() - t1
            return
        hw = tuple(meta["image_hw"])
        r.formats.add((meta["schema_version"], meta["n_obs"], meta["n_fut"], float(meta["step_s"]), hw,
                       meta["depth_kind"]))
        av = meta["available"]
        key = meta["key"]
        stream_key = f"{meta['scene']}/{meta['camera']}"
        for k, f in enumerate(frames):
            if f.key in self._checked:  # its per-frame checks ran for an earlier clip holding it
                continue
            self._checked.put(f.key, True)
            image, depth = f.grey, f.depth
            item = f"{stream_key}/{meta['frame_tokens'][k]}"
            r.frames += 1
            if not schema.check_frame(item, image, depth, av["image"][k], av["depth"][k], hw, checks):
                continue
            if depth is not None:
                values.check_depth(item, depth, th, checks, r.depth_hist, sparse=f.sparse)
            tok = meta["frame_tokens"][k]
            if image is not None and depth is not None and \
                    (th.align_frame_share <= 1 or zlib.crc32(str(tok).encode()) % th.align_frame_share == 0):
                motion = _motion(clip, k)
                # dense depth is rendered at its image's own instant: its movers are where the image shows them
                movers = _movers(clip, k, th) if self.kind != "dense" else None
                scores, tscores, n = alignment.frame_scores(image, depth, clip["intrinsics"][k], self.kind, th,
                                                            motion, sparse=f.sparse, movers=movers)
                acc = r.align.get(stream_key)
                if acc is None:
                    acc = r.align[stream_key] = alignment.AlignmentAccumulator.empty(th)
                acc.add(meta["frame_tokens"][k], scores, tscores, n, motion is not None)
        self._queue(clip)
        drivable_area.check_clip(clip, th, checks)
        self._warp_clip(clip, frames, key)
        for f in frames:  # the returns' lookup tables are needed in the clip that checks a frame only
            if f.sparse is not None:
                f.sparse.release()
        r.check_s += time.process_time() - t1

    def _queue(self, clip):
        """Queue a clip for the finite, rotation, value and chain checks, which run over many clips at once. A
        batch holds one layout, so each check records its clips in stored order."""
        layout = layout_of(clip["meta"])
        if self._pending and (layout != self._layout or len(self._pending) >= self.BATCH):
            self._flush()
        self._layout = layout
        self._pending.append(clip)

    def _flush(self):
        if self._pending:
            schema.check_clips(self._pending, self.checks, self.th)
            values.check_clips(self._pending, self.th, self.checks)
            chain.check_clips(self._pending, self.th, self.checks)
            self._pending = []

    def _warp_clip(self, clip, frames, key):
        th = self.th
        rel, K = clip["rel_pose"], clip["intrinsics"]
        medians, shares = [], []
        for t in range(1, len(frames)):
            f0, f1 = frames[t - 1], frames[t]
            if f0.depth is None or f1.depth is None or not np.isfinite(rel[t]).all():
                continue
            wkey = (f0.key, f1.key, rel[t].tobytes(), K[t - 1].tobytes(), K[t].tobytes())
            res = self._warps.get(wkey)
            if res is None:
                target = warp.SparseTarget(f1.sparse, th.warp_fit_rel) if f1.sparse is not None else None
                resid = warp.warp_residuals(f0.depth, K[t - 1], f1.depth, K[t], rel[t], self.kind, th,
                                            target=target, source=f0.sparse)
                self.result.warp_hist.add(resid)
                self.result.transitions += 1
                if resid.size >= th.warp_min_points:
                    res = (float(np.median(resid)), float(np.mean(resid <= th.warp_inlier_rel)), resid.size)
                else:
                    res = (float("inf"), 0.0, resid.size)
                self._warps.put(wkey, res)
            medians.append(res[0])
            shares.append(res[1])
        if not medians:
            return
        med, share = float(np.median(medians)), float(np.mean(shares))
        why = (f"median warp residual {med:.2%}, {share:.0%} of co-visible points agree within "
               f"{th.warp_inlier_rel:.0%} over {len(medians)} transitions")
        if not np.isfinite(med):
            why = f"a transition has fewer than {th.warp_min_points} co-visible points; " + why
        self.checks["geometry.warp"].add(key, status_of(med, th.warp_median_max, "max", th.near_threshold),
                                         med if np.isfinite(med) else None, why)
        self.checks["geometry.warp_inliers"].add(key, status_of(share, th.warp_inlier_min, "min",
                                                                th.near_threshold), share, why)


def _motion(clip, k: int):
    """(T_later<-earlier camera motion (4, 4), seconds) around clip frame k from rel_pose, or None."""
    rel = clip["rel_pose"]
    t = np.asarray(clip["meta"]["timestamps_us"], dtype=np.float64) * 1e-6
    F = rel.shape[0]
    for a, b in ((k, k + 1), (k - 1, k)):
        if 0 <= a and b < F and np.isfinite(rel[b]).all() and t[b] > t[a]:
            return rel[b], float(t[b] - t[a])
    return None


def _movers(clip, k: int, th):
    """(T_cur_cam (4, 4), boxes (M, 7)) of the road users moving at clip frame k's time, in the current ego frame,
    or None where the clip has no boxes at that time. A clip's boxes are at the current frame and the trajectory
    times after it (0.5 s apart), so frame k has them when it is the current frame or a future frame on that grid;
    a box whose track has no neighbouring box time to measure its speed by counts as moving."""
    ag = clip.get("agents")
    meta = clip["meta"]
    if ag is None or len(ag["track_ids"]) == 0:
        return None
    step = float(meta["step_s"])
    j = k - (int(meta["n_obs"]) - 1)
    slots = round(j * step / clipfmt.TRAJECTORY_STEP_S) if step > 0 else -1
    if j < 0 or slots >= ag["boxes"].shape[0] or abs(slots * clipfmt.TRAJECTORY_STEP_S - j * step) > 1e-6:
        return None
    boxes, valid = np.asarray(ag["boxes"], np.float64), np.asarray(ag["valid"], bool)
    here = valid[slots]
    if not here.any():
        return None
    speed = np.full(here.shape, np.inf)
    for o in (slots - 1, slots + 1):
        if 0 <= o < boxes.shape[0]:
            both = here & valid[o]
            v = np.linalg.norm(boxes[slots, :, :2] - boxes[o, :, :2], axis=-1) / clipfmt.TRAJECTORY_STEP_S
            speed = np.where(both, np.where(np.isfinite(speed), np.maximum(speed, v), v), speed)
    moving = here & (speed > th.align_mover_speed_mps)
    T = np.asarray(clip["T_cur_ego"][k], np.float64) @ np.asarray(clip["T_ego_cam"][k], np.float64)
    if not np.isfinite(T).all():
        return None
    return T, boxes[slots][moving]


def scan_job(job: dict) -> ChunkResult:
    """Worker entry point: job = {manifest, depth_kind, indices}."""
    scanner = ChunkScanner(job["manifest"], job["depth_kind"])
    cols = ["key", "shard", "segment", "segment_start", "member_names", "member_offsets", "member_sizes"]
    rows = scanner.ds.index.select(cols).take(np.asarray(job["indices"], dtype=np.int64)).to_pylist()
    return scanner.scan(job["indices"], rows)

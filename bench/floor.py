"""The conversion floor: per source frame, the work every converter must do. Shared by every bench script.

Definition (documented in bench/README.md; one frame = one camera image at one timestamp):

1. image: read the file's bytes and decode them with ``cv2.imdecode`` to contiguous 3-channel 8-bit BGR (alpha
   dropped by the decoder). A JPEG decodes at the DCT-reduced scale (1/2, 1/4, 1/8) that the converter's own rule
   picks for this output size (``imaging.jpeg_reduction``); other formats decode at full size.
2. resize: crop and resize to the output plan with the converter's resampler (``imaging.resample_image``), on
   the contiguous decoded array. No undistortion: for a distorted camera that is converter work over the floor.
3. depth: LiDAR sources read the point file, take x, y, z and project them in one vectorised pass (one 4x4
   transform, the pinhole, a z-buffer keeping the nearest point per pixel, the depth-range cut); dense-depth
   sources read the depth array and resample it to the output grid by nearest neighbour with the range cut.
4. encode: the output JPEG (quality ``clip.JPEG_QUALITY``) straight from BGR, and the 16-bit depth PNG in
   1/256 m at the clip format's compression level.

Colour: OpenCV decodes to and encodes from BGR, so no channel swap is work a converter must do; the floor does
none, and a converter that swaps pays for it in its ratio. Not in the floor: clip geometry (poses, encodings,
trajectories, agents), metadata, writing part files and shards, packing, the manifest, and start-up (module
imports, table loading), which the bench scripts report separately.

Everything is timed in CPU seconds of one process with OpenCV and BLAS single-threaded (``cv2.setNumThreads(1)``,
``threadpool_limits(1)``, as the converters run): a real conversion runs one worker per core, so CPU time per
frame is what bounds its throughput. (With numpy's default OpenBLAS threads, spinning after each product, the
floor and the converters both read about twice their single-threaded CPU time.)
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Optional

import cv2
import numpy as np

from gwdata import clip as clipfmt
from gwdata import imaging

# the clip format's PNG level; commits before it was a named constant used 3
PNG_COMPRESSION = getattr(clipfmt, "DEPTH_PNG_COMPRESSION", 3)


def reduction_for(native_hw, plan, is_jpeg: bool) -> int:
    """The JPEG decode reduction the converter picks for this plan (1 on commits without the rule)."""
    rule = getattr(imaging, "jpeg_reduction", None)
    return rule(native_hw, plan) if (rule is not None and is_jpeg) else 1


def decode_bgr(data: bytes, reduce: int = 1) -> np.ndarray:
    flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}[reduce]
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    if img is None:
        raise ValueError("undecodable image")
    return img


def resize(bgr: np.ndarray, plan, reduce: int) -> np.ndarray:
    if reduce == 1:
        return imaging.resample_image(bgr, plan)
    return imaging.resample_image(bgr, plan, reduce=reduce)


def project(points_xyz: np.ndarray, T_cam_sensor: np.ndarray, K: np.ndarray, out_hw, min_depth: float,
            max_depth: float) -> np.ndarray:
    """(3, N) sensor-frame points (rows x, y, z) -> (H, W) float32 z-buffered depth (nearest point per pixel,
    0 = none). One 3x4 matrix (K [R | t]) in float64, rounding to the nearest pixel centre, range cut on z."""
    H, W = int(out_hw[0]), int(out_hw[1])
    M = np.asarray(K, np.float64) @ np.asarray(T_cam_sensor, np.float64)[:3]
    uvw = M[:, :3] @ points_xyz + M[:, 3:]
    z = uvw[2]
    ok = np.flatnonzero((z >= min_depth) & (z <= max_depth))
    z = z[ok]
    u = np.rint(uvw[0, ok] / z)
    v = np.rint(uvw[1, ok] / z)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    pix = (v[inside] * W + u[inside]).astype(np.int64)
    z = z[inside]
    order = np.lexsort((z, pix))  # by pixel, then depth: the first of each pixel's run is the nearest
    pix, z = pix[order], z[order]
    first = np.ones(pix.shape[0], bool)
    first[1:] = pix[1:] != pix[:-1]
    depth = np.zeros(H * W, np.float32)
    depth[pix[first]] = z[first]
    return depth.reshape(H, W)


def resample_nearest(depth: np.ndarray, plan, min_depth: float, max_depth: float) -> np.ndarray:
    """Nearest native sample of each output pixel centre (rows, then columns: only output samples are touched),
    cut to (0, max_depth] like the converters' dense depth (NaN and inf fail the comparisons)."""
    x0, y0, wc, hc = plan.crop
    H, W = plan.out_hw
    u = np.minimum(np.rint((np.arange(W) + 0.5) * (wc / W) - 0.5 + x0).astype(np.int64), depth.shape[1] - 1)
    v = np.minimum(np.rint((np.arange(H) + 0.5) * (hc / H) - 0.5 + y0).astype(np.int64), depth.shape[0] - 1)
    d = np.take(np.asarray(depth, np.float32)[v], u, axis=1)
    d[~((d > 0) & (d <= max_depth))] = 0
    return d


def encode(bgr_out: np.ndarray, depth: np.ndarray) -> tuple:
    ok1, jpg = cv2.imencode(".jpg", bgr_out, [cv2.IMWRITE_JPEG_QUALITY, clipfmt.JPEG_QUALITY])
    q = np.rint(depth * clipfmt.DEPTH_SCALE).astype(np.uint16)
    ok2, png = cv2.imencode(".png", q, [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION])
    if not (ok1 and ok2):
        raise RuntimeError("encoding failed")
    return jpg, png


@dataclass
class FloorFrame:
    """One source frame's floor inputs. ``read_points(bytes) -> (3, N)`` for LiDAR, ``read_depth(path) ->
    (H, W) metres`` for dense depth (exactly one of the two)."""
    image_path: str
    native_hw: tuple
    plan: object
    point_paths: tuple = ()
    T_cam_sensor: tuple = ()
    read_points: Optional[Callable] = None
    depth_path: Optional[str] = None
    read_depth: Optional[Callable] = None


def floor_frame(f: FloorFrame, min_depth: float = 1.0, max_depth: float = 150.0) -> tuple:
    with open(f.image_path, "rb") as fh:
        data = fh.read()
    r = reduction_for(f.native_hw, f.plan, data[:2] == b"\xff\xd8")
    out = resize(decode_bgr(data, r), f.plan, r)
    if f.read_points is not None:
        clouds = []
        for path, T in zip(f.point_paths, f.T_cam_sensor):
            with open(path, "rb") as fh:
                clouds.append((f.read_points(fh.read()), T))
        if len(clouds) == 1:
            depth = project(clouds[0][0], clouds[0][1], f.plan.K_out, f.plan.out_hw, min_depth, max_depth)
        else:  # several sweeps: one cloud in camera coordinates, one projection
            pts = np.concatenate([np.asarray(T)[:3, :3] @ p + np.asarray(T)[:3, 3:] for p, T in clouds], axis=1)
            depth = project(pts, np.eye(4), f.plan.K_out, f.plan.out_hw, min_depth, max_depth)
    else:
        depth = resample_nearest(f.read_depth(f.depth_path), f.plan, min_depth, max_depth)
    return encode(out, depth)


def time_floor(frames, passes: int = 1, min_depth: float = 1.0, max_depth: float = 150.0) -> dict:
    """Run the floor over ``frames`` ``passes`` times; the fastest pass's CPU and wall seconds."""
    from threadpoolctl import threadpool_limits

    best = None
    for _ in range(max(1, passes)):
        with threadpool_limits(limits=1, user_api="blas"):
            c, t = time.process_time(), time.perf_counter()
            for f in frames:
                floor_frame(f, min_depth, max_depth)
            run = (time.process_time() - c, time.perf_counter() - t)
        best = run if best is None or run[0] < best[0] else best
    return {"cpu_seconds": best[0], "seconds": best[1], "frames": len(frames)}


# ---------------------------------------------------------------------------------------------- point readers

def nuscenes_points(data: bytes) -> np.ndarray:
    """``.pcd.bin``: float32 x, y, z, intensity, ring -> (3, N) float64 rows x, y, z."""
    return np.frombuffer(data, dtype="<f4").reshape(-1, 5)[:, :3].T.astype(np.float64)


def pcd_points(data: bytes) -> np.ndarray:
    """Binary PCD -> (3, N) float64 rows x, y, z (header parsed by the project's reader, data viewed in place)."""
    from gwdata.sources import pcd
    rec = pcd.parse_pcd(data)
    xyz = np.empty((3, rec.shape[0]), np.float64)
    for i, k in enumerate("xyz"):
        xyz[i] = rec[k]
    return xyz

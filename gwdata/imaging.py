"""Image-space operations of clip assembly: output-size planning, undistortion, resizing, depth resampling.

Knows no dataset. Pixel centres are integer coordinates; intrinsics follow geometry.scale/crop_intrinsics.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from . import geometry

PATCH = 14  # ViT patch size: output heights are multiples of it
DEFAULT_WIDTH = 518


@dataclass(frozen=True)
class OutputPlan:
    """Integer crop (x0, y0, w, h) of the (undistorted) native image, then a resize to out_hw."""
    crop: tuple
    out_hw: tuple
    K_out: np.ndarray


def _centred_crop(c: float, n: int, want: float) -> tuple:
    """Integer window of length <= want inside [0, n) whose centre is as close as possible to pixel c."""
    half = min(c + 0.5, n - (c + 0.5), want / 2)
    length = max(1, int(np.floor(2 * half + 1e-9)))
    start = int(np.rint(c + 0.5 - length / 2))
    start = min(max(start, 0), n - length)
    return start, length


def plan_output(K, native_hw, width: int = DEFAULT_WIDTH, size=None, native: bool = False) -> OutputPlan:
    """Plan the crop about the principal point and the resize to the model-ready size.

    Args:
        K: (3, 3) native (pinhole, undistorted) intrinsics.
        native_hw: native (H, W).
        width: output width (default 518); the height is the multiple of 14 nearest to width / the native
            image's aspect ratio (the crop about the principal point then takes that aspect).
        size: (W, H) fixed output size for every source: crop to that aspect ratio about the principal point,
            then resize (overrides ``width``).
        native: keep the native pixel grid: only the centring crop, no resampling.
    Returns:
        OutputPlan. The principal point of K_out is centred to within half a native pixel (integer crop).
    """
    H, W = int(native_hw[0]), int(native_hw[1])
    cx, cy = float(K[0, 2]), float(K[1, 2])
    if not (0 <= cx < W and 0 <= cy < H):
        raise ValueError(f"principal point ({cx:.1f}, {cy:.1f}) lies outside the {W}x{H} image: "
                         "intrinsics do not match the image size")
    x0, wc = _centred_crop(cx, W, W)
    y0, hc = _centred_crop(cy, H, H)
    if native:
        out_hw = (hc, wc)
    else:
        if size is not None:
            out_w, out_h = int(size[0]), int(size[1])
        else:
            # from the native image's aspect, not the centred crop's: every camera of a source (whatever its
            # principal point) then gets the same output size and can share a batch
            out_w = int(width)
            out_h = max(PATCH, int(round(out_w * H / W / PATCH)) * PATCH)
        aspect = out_w / out_h
        if wc / hc > aspect:
            x0, wc = _centred_crop(cx, W, hc * aspect)
        else:
            y0, hc = _centred_crop(cy, H, wc / aspect)
        out_hw = (out_h, out_w)
    K_out = geometry.crop_intrinsics(K, x0, y0)
    K_out = geometry.scale_intrinsics(K_out, out_hw[1] / wc, out_hw[0] / hc)
    return OutputPlan(crop=(x0, y0, wc, hc), out_hw=out_hw, K_out=K_out)


class Undistorter:
    """Undistort straight onto the output grid of a plan: one remap, no full-resolution intermediate.

    The remap samples the distorted source at up to twice the output resolution (never finer than the native
    crop) and an area resize brings it to the output size, so downscaling does not alias. The result is the
    pinhole image of ``plan.K_out``. Remap tables are built once per (K, distortion, plan).
    """

    OVERSAMPLE = 2.0

    def __init__(self):
        self._maps = {}

    def __call__(self, image, K, distortion, plan: "OutputPlan"):
        K = np.asarray(K, np.float64)
        d = np.asarray(distortion, dtype=np.float64)
        H, W = plan.out_hw
        x0, y0, wc, hc = plan.crop
        m = max(1.0, min(self.OVERSAMPLE, wc / W, hc / H))
        Wm, Hm = int(round(W * m)), int(round(H * m))
        key = (K.tobytes(), d.tobytes(), plan.crop, plan.out_hw, image.shape[:2])
        if key not in self._maps:
            K_mid = geometry.scale_intrinsics(geometry.crop_intrinsics(K, x0, y0), Wm / wc, Hm / hc)
            self._maps[key] = cv2.initUndistortRectifyMap(K, d, None, K_mid, (Wm, Hm), cv2.CV_16SC2)
        m1, m2 = self._maps[key]
        mid = cv2.remap(image, m1, m2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return mid if (Hm, Wm) == (H, W) else cv2.resize(mid, (W, H), interpolation=cv2.INTER_AREA)


def has_distortion(distortion) -> bool:
    return distortion is not None and bool(np.any(np.asarray(distortion, dtype=np.float64) != 0))


def resample_image(image, plan: OutputPlan) -> np.ndarray:
    x0, y0, wc, hc = plan.crop
    crop = image[y0:y0 + hc, x0:x0 + wc]
    H, W = plan.out_hw
    if (H, W) == (hc, wc):
        return np.ascontiguousarray(crop)
    interp = cv2.INTER_AREA if W < wc else cv2.INTER_LINEAR
    return cv2.resize(crop, (W, H), interpolation=interp)


def resample_depth(depth, plan: OutputPlan, edge_ratio: float = 1.05) -> np.ndarray:
    """Resample dense depth (0 = invalid) to the output grid without blending across depth edges.

    Each output pixel centre maps to a sub-pixel source location (pixel-centre rule). Where its 2x2 source
    neighbours are all valid and within ``edge_ratio`` of each other the value is bilinear (exact float
    weights: cv2.remap quantises them to 1/32 px, centimetres on steep ground); elsewhere it is the nearest
    neighbour, so no value is invented between a foreground edge and the background.
    """
    d = np.asarray(depth, dtype=np.float32)
    x0, y0, wc, hc = plan.crop
    H, W = plan.out_hw
    if (H, W) == (hc, wc):
        return np.ascontiguousarray(d[y0:y0 + hc, x0:x0 + wc])
    u = np.clip((np.arange(W) + 0.5) * (wc / W) - 0.5 + x0, 0, d.shape[1] - 1)
    v = np.clip((np.arange(H) + 0.5) * (hc / H) - 0.5 + y0, 0, d.shape[0] - 1)
    iu, iv = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    ju, jv = np.minimum(iu + 1, d.shape[1] - 1), np.minimum(iv + 1, d.shape[0] - 1)
    fu, fv = (u - iu).astype(np.float32)[None, :], (v - iv).astype(np.float32)[:, None]
    d00, d01 = d[np.ix_(iv, iu)], d[np.ix_(iv, ju)]
    d10, d11 = d[np.ix_(jv, iu)], d[np.ix_(jv, ju)]
    lin = (1 - fv) * ((1 - fu) * d00 + fu * d01) + fv * ((1 - fu) * d10 + fu * d11)
    near = d[np.ix_(np.rint(v).astype(np.int64), np.rint(u).astype(np.int64))]
    lo = np.minimum(np.minimum(d00, d01), np.minimum(d10, d11))
    hi = np.maximum(np.maximum(d00, d01), np.maximum(d10, d11))
    smooth = (lo > 0) & (hi <= lo * edge_ratio)
    return np.where(smooth, lin, near).astype(np.float32)

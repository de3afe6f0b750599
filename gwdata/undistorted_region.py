"""The part of an undistorted output image that the native (distorted) image actually covers.

Undistorting a pincushion lens (k1 > 0) onto a pinhole grid of the same focal length pulls the output corners
from outside the native image: they come out black. LiDAR projected at the pinhole K_out would still land there,
pairing depth with pixels that show nothing, so the clip assembly zeroes depth outside this region and records
its share in the clip meta (``valid_share``). Knows no dataset.
"""

from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from . import geometry


def valid_mask(K, distortion, plan, native_hw, oversample: float, reduce: int = 1) -> np.ndarray:
    """bool (H, W) on ``plan.out_hw``: True where every source sample the undistorted pixel averages lies inside
    the native image (bilinear taps included), i.e. where :class:`gwdata.imaging.Undistorter` blends in no
    border black.

    Args:
        K: (3, 3) native intrinsics; distortion: OpenCV (k1, k2, p1, p2, k3); plan: the imaging.OutputPlan;
        native_hw: native (H, W); oversample: the Undistorter's OVERSAMPLE (its intermediate grid is rebuilt);
        reduce: the image was decoded at 1/reduce scale (imaging.jpeg_reduction): its pixels cover native
            [r i, r i + r), so the covered region ends (r - 1) / 2 native pixels inside the native border.
    """
    K = np.asarray(K, np.float64)
    d = np.asarray(distortion, np.float64).reshape(-1)
    return _mask(K.tobytes(), d.tobytes(), tuple(plan.crop), tuple(plan.out_hw), tuple(int(x) for x in native_hw),
                 float(oversample), int(reduce)).copy()


@lru_cache(maxsize=16)
def _mask(K_bytes, d_bytes, crop, out_hw, native_hw, oversample, reduce):
    K = np.frombuffer(K_bytes, np.float64).reshape(3, 3)
    d = np.frombuffer(d_bytes, np.float64)
    H, W = out_hw
    x0, y0, wc, hc = crop
    # the Undistorter's intermediate grid: remap at up to `oversample` x the output, then an area resize
    m = max(1.0, min(oversample, wc / W, hc / H))
    Wm, Hm = int(round(W * m)), int(round(H * m))
    K_mid = geometry.scale_intrinsics(geometry.crop_intrinsics(K, x0, y0), Wm / wc, Hm / hc)
    mx, my = cv2.initUndistortRectifyMap(K, d, None, K_mid, (Wm, Hm), cv2.CV_32FC1)
    r = int(reduce)
    nh, nw = (-(-int(n) // r) for n in native_hw)  # the decoded image's size (libjpeg rounds up)
    mx, my = (mx + 0.5) / r - 0.5, (my + 0.5) / r - 0.5  # native -> decoded pixel coordinates
    inside = ((mx >= 0) & (mx <= nw - 1) & (my >= 0) & (my <= nh - 1)).astype(np.float32)
    if (Hm, Wm) != (H, W):
        inside = cv2.resize(inside, (W, H), interpolation=cv2.INTER_AREA)
    return inside >= 1.0 - 1e-6  # an output pixel averaging any outside sample is not valid


def share(mask) -> float:
    """Share of True pixels, rounded to 1e-6 (stored in the meta JSON, so rounded for stable bytes)."""
    m = np.asarray(mask, bool)
    return round(float(m.mean()), 6) if m.size else 0.0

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
    pinhole image of ``plan.K_out``. Remap tables are built once per (K, distortion, plan, reduction).

    The source may be a JPEG decoded at 1/``reduce`` scale (:func:`jpeg_reduction`): native pixel x then lies at
    (x + 0.5) / reduce - 0.5 in it, and the tables are mapped accordingly (no geometric change). The reduced
    decode has already averaged r x r blocks and leaves a 1-2x downscale, so the remap then samples straight
    onto the output grid (no oversampling), as :func:`resample_image` does: within 41-42 dB PSNR of the
    full-resolution result on the OpenScene bench frames, at a third of the cost.
    """

    OVERSAMPLE = 2.0

    def __init__(self):
        self._maps = {}

    @classmethod
    def oversample_for(cls, reduce: int = 1) -> float:
        """The oversampling used for an image decoded at 1/``reduce`` scale (for undistorted_region.valid_mask)."""
        return 1.0 if reduce > 1 else cls.OVERSAMPLE

    def __call__(self, image, K, distortion, plan: "OutputPlan", reduce: int = 1):
        K = np.asarray(K, np.float64)
        d = np.asarray(distortion, dtype=np.float64)
        H, W = plan.out_hw
        x0, y0, wc, hc = plan.crop
        m = max(1.0, min(self.oversample_for(reduce), wc / W, hc / H))
        Wm, Hm = int(round(W * m)), int(round(H * m))
        key = (K.tobytes(), d.tobytes(), plan.crop, plan.out_hw, image.shape[:2], int(reduce))
        if key not in self._maps:
            K_mid = geometry.scale_intrinsics(geometry.crop_intrinsics(K, x0, y0), Wm / wc, Hm / hc)
            if reduce == 1:
                self._maps[key] = cv2.initUndistortRectifyMap(K, d, None, K_mid, (Wm, Hm), cv2.CV_16SC2)
            else:
                mx, my = cv2.initUndistortRectifyMap(K, d, None, K_mid, (Wm, Hm), cv2.CV_32FC1)
                mx = (mx + 0.5) / reduce - 0.5
                my = (my + 0.5) / reduce - 0.5
                self._maps[key] = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        m1, m2 = self._maps[key]
        mid = cv2.remap(image, m1, m2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return mid if (Hm, Wm) == (H, W) else cv2.resize(mid, (W, H), interpolation=cv2.INTER_AREA)


def has_distortion(distortion) -> bool:
    return distortion is not None and bool(np.any(np.asarray(distortion, dtype=np.float64) != 0))


MAX_JPEG_REDUCTION = 8  # libjpeg's DCT scaling: 1/2, 1/4, 1/8


def jpeg_reduction(native_hw, plan: OutputPlan) -> int:
    """How much smaller a JPEG may be decoded for ``plan`` (1, 2, 4 or 8; the decoder's DCT scaling).

    The largest power of two that still leaves a downscale (>= 1x) from the reduced crop to the output in
    both axes, so the remaining step of :func:`resample_image` is a bilinear resize by 1-2x. The reduced decode
    is itself an area average of r x r blocks (libjpeg scales in the DCT domain), so the chain stays anti-
    aliased: on the bench's 1600x900 -> 518x294 frames it is within 41-43 dB PSNR (mean abs. error ~1 grey
    level) of a full decode with an area resize, closer than the stored JPEG q95 round trip (~39 dB), with no
    measurable shift (bench/README.md). 1 when the plan keeps the native grid.
    """
    x0, y0, wc, hc = plan.crop
    H, W = plan.out_hw
    if (H, W) == (hc, wc):
        return 1
    factor = min(wc / W, hc / H)
    r = 1
    while r * 2 <= factor and r < MAX_JPEG_REDUCTION:
        r *= 2
    return r


def reduced_hw(native_hw, reduce: int) -> tuple:
    """(H, W) of an image decoded at 1/``reduce`` scale (libjpeg rounds up)."""
    return tuple(-(-int(n) // int(reduce)) for n in native_hw)


def resample_image(image, plan: OutputPlan, reduce: int = 1) -> np.ndarray:
    """Crop and resize an image (H, W, C) uint8 onto the plan's output grid; any channel order.

    Args:
        image: the native image, or with ``reduce`` > 1 the image decoded at 1/reduce scale (pixel i covering
            native pixels [r i, r i + r)).
        plan: from :func:`plan_output`.
    Returns:
        (H_out, W_out, C) contiguous. Native scale: an area resize of the crop. Reduced scale: a bilinear
        resample with the exact map from output pixel centres to reduced-image coordinates (OpenCV's
        warpAffine, coordinates quantised to 1/32 px), so the output grid is the same as at native scale.
    """
    x0, y0, wc, hc = plan.crop
    H, W = plan.out_hw
    if reduce != 1:
        r = float(reduce)
        sx, sy = wc / W, hc / H
        # output pixel k -> native (k + 0.5) sx - 0.5 + x0 -> reduced (native + 0.5) / r - 0.5
        M = np.array([[sx / r, 0.0, (0.5 * sx + x0) / r - 0.5], [0.0, sy / r, (0.5 * sy + y0) / r - 0.5]])
        return cv2.warpAffine(image, M, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)
    crop = image[y0:y0 + hc, x0:x0 + wc]
    if (H, W) == (hc, wc):
        return np.ascontiguousarray(crop)
    interp = cv2.INTER_AREA if W < wc else cv2.INTER_LINEAR
    return cv2.resize(crop, (W, H), interpolation=interp)


def resample_depth(depth, plan: OutputPlan, edge_ratio: float = 1.05, max_depth=None) -> np.ndarray:
    """Resample dense depth (0 = invalid) to the output grid without blending across depth edges.

    Each output pixel centre maps to a sub-pixel source location (pixel-centre rule). Where its 2x2 source
    neighbours are all valid and within ``edge_ratio`` of each other the value is bilinear (exact float
    weights: cv2.remap quantises them to 1/32 px, centimetres on steep ground); elsewhere it is the nearest
    neighbour, so no value is invented between a foreground edge and the background.

    With ``max_depth``, raw depth is accepted: non-finite, non-positive and > max_depth values count as 0
    (invalid). The mask is applied to the gathered samples only, which gives the same result as masking the
    whole native map first at a fraction of the cost.
    """
    d = np.asarray(depth, dtype=np.float32)
    x0, y0, wc, hc = plan.crop
    H, W = plan.out_hw

    def valid(a):  # in place on a fresh array
        if max_depth is not None:
            a[~((a > 0) & (a <= max_depth))] = 0  # NaN and +inf fail one of the comparisons
        return a

    if (H, W) == (hc, wc):
        return valid(d[y0:y0 + hc, x0:x0 + wc].copy())
    u = np.clip((np.arange(W) + 0.5) * (wc / W) - 0.5 + x0, 0, d.shape[1] - 1)
    v = np.clip((np.arange(H) + 0.5) * (hc / H) - 0.5 + y0, 0, d.shape[0] - 1)
    iu, iv = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    ju, jv = np.minimum(iu + 1, d.shape[1] - 1), np.minimum(iv + 1, d.shape[0] - 1)
    fu, fv = (u - iu).astype(np.float32)[None, :], (v - iv).astype(np.float32)[:, None]
    # rows first (contiguous copies), then columns: far cheaper than 2-D fancy-index gathers
    row_i, row_j = d[iv], d[jv]
    d00, d01 = valid(np.take(row_i, iu, axis=1)), valid(np.take(row_i, ju, axis=1))
    d10, d11 = valid(np.take(row_j, iu, axis=1)), valid(np.take(row_j, ju, axis=1))
    lo = np.minimum(np.minimum(d00, d01), np.minimum(d10, d11))
    hi = np.maximum(np.maximum(d00, d01), np.maximum(d10, d11))
    smooth = (lo > 0) & (hi <= lo * edge_ratio)
    # the nearest neighbour is one of the four corners: rint(x) is floor(x) or floor(x) + 1
    right = np.rint(u).astype(np.int64) != iu
    near = np.where(right, d01, d00)
    near_j = np.where(right, d11, d10)
    lower = np.rint(v).astype(np.int64) != iv
    near[lower] = near_j[lower]
    if smooth.any():
        lin = (1 - fv) * ((1 - fu) * d00 + fu * d01) + fv * ((1 - fu) * d10 + fu * d11)
        np.copyto(near, lin, where=smooth)
    return near

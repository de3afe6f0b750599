"""Image-space operations of clip assembly: output-size planning, undistortion, resizing, depth resampling.

Knows no dataset. Pixel centres are integer coordinates; intrinsics follow geometry.scale/crop_intrinsics.
"""

from __future__ import annotations

import functools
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


@functools.lru_cache(maxsize=32)
def _depth_grid(shape: tuple, crop: tuple, out_hw: tuple) -> dict:
    """Index tables of :func:`resample_depth` for one (native shape, plan): a stream reuses them every frame.

    Output pixel centres map to native (k + 0.5) * (w_crop / W) - 0.5 + x0 (clamped to the image); (iv, iu) is
    the top-left of each one's 2x2 neighbours, (nv, nu) its nearest native pixel (one of the four). With a
    ``window`` (the native rows and columns the output touches, when a downscale needs at most
    ``WINDOW_SHARE`` x the output's pixel count from it), the indices are flat into that window; otherwise
    flat into the whole native map, one table per corner.
    """
    x0, y0, wc, hc = crop
    H, W = out_hw
    u = np.clip((np.arange(W) + 0.5) * (wc / W) - 0.5 + x0, 0, shape[1] - 1)
    v = np.clip((np.arange(H) + 0.5) * (hc / H) - 0.5 + y0, 0, shape[0] - 1)
    iu, iv = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    ju, jv = np.minimum(iu + 1, shape[1] - 1), np.minimum(iv + 1, shape[0] - 1)
    nu = np.where(np.rint(u).astype(np.int64) != iu, ju, iu)
    nv = np.where(np.rint(v).astype(np.int64) != iv, jv, iv)
    g = {"down": wc >= W and hc >= H, "fu": (u - iu).astype(np.float32)[None, :],
         "fv": (v - iv).astype(np.float32)[:, None], "window": None}
    r0, r1, c0, c1 = int(iv.min()), int(jv.max()) + 1, int(iu.min()), int(ju.max()) + 1
    if g["down"] and (r1 - r0) * (c1 - c0) <= WINDOW_SHARE * H * W:
        n = c1 - c0
        g["window"] = (slice(r0, r1), slice(c0, c1))
        g["block"] = ((iv - r0)[:, None] * n + (iu - c0)[None, :]).reshape(-1)
        g["near"] = ((nv - r0)[:, None] * n + (nu - c0)[None, :]).reshape(-1)
    else:
        n = shape[1]
        g["corners"] = [(r[:, None] * n + c[None, :]).reshape(-1) for r, c in ((iv, iu), (iv, ju), (jv, iu), (jv, ju))]
        g["near"] = (nv[:, None] * n + nu[None, :]).reshape(-1)
    return g


WINDOW_SHARE = 2.5  # see _depth_grid: a larger window costs more in its passes than four corner gathers
_BLOCK_2X2 = np.ones((2, 2), np.uint8)


def resample_depth(depth, plan: OutputPlan, edge_ratio: float = 1.05, max_depth=None) -> np.ndarray:
    """Resample dense depth (0 = invalid) to the output grid without blending across depth edges.

    Each output pixel centre maps to a sub-pixel source location (pixel-centre rule). Where its 2x2 source
    neighbours are all valid and within ``edge_ratio`` of each other the value is bilinear; elsewhere it is the
    nearest neighbour, so no value is invented between a foreground edge and the background. The bilinear
    weights are exact floats (when downscaling, cv2.resize on float32, which agrees with the float formula to an
    ulp; cv2.remap would quantise them to 1/32 px, centimetres on steep ground).

    Non-finite and non-positive values, and with ``max_depth`` values above it, count as 0 (invalid), so raw
    depth is accepted. Masking touches only the samples used (the window the output covers, or the four
    gathered neighbours), which gives the same result as masking the whole native map first.
    """
    d = np.asarray(depth, dtype=np.float32)
    x0, y0, wc, hc = plan.crop
    H, W = plan.out_hw
    top = np.float32(np.inf if max_depth is None else max_depth)

    def valid(a):  # in place on a fresh array
        a[~((a > 0) & (a <= top))] = 0  # NaN fails both comparisons
        return a

    if (H, W) == (hc, wc):
        return valid(d[y0:y0 + hc, x0:x0 + wc].copy())
    g = _depth_grid(tuple(d.shape), tuple(int(x) for x in plan.crop), (int(H), int(W)))
    ratio = np.float32(edge_ratio)
    corners = None
    if g["window"] is not None:  # a mild downscale: a few whole-array passes over the touched window
        S = valid(d[g["window"]].copy())
        # min and max of each 2x2 block, anchored at its top-left; the clamped last row/column repeats itself
        lo = cv2.erode(S, _BLOCK_2X2, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
        hi = cv2.dilate(S, _BLOCK_2X2, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
        smooth = np.take(((lo > 0) & (hi <= lo * ratio)).reshape(-1), g["block"]).reshape(H, W)
        out = np.take(S.reshape(-1), g["near"]).reshape(H, W)
    else:  # a strong reduction or an upscale: gather only each output pixel's four neighbours
        flat = d.reshape(-1)
        corners = [valid(np.take(flat, i)) for i in g["corners"]]
        lo = np.minimum(np.minimum(corners[0], corners[1]), np.minimum(corners[2], corners[3]))
        hi = np.maximum(np.maximum(corners[0], corners[1]), np.maximum(corners[2], corners[3]))
        smooth = ((lo > 0) & (hi <= lo * ratio)).reshape(H, W)
        out = valid(np.take(flat, g["near"])).reshape(H, W)
    if smooth.any():
        if g["down"]:  # the formula's sample positions, on the unmasked crop (a masked neighbour is not smooth)
            lin = cv2.resize(d[y0:y0 + hc, x0:x0 + wc], (W, H), interpolation=cv2.INTER_LINEAR)
        else:
            fu, fv = g["fu"], g["fv"]
            d00, d01, d10, d11 = (c.reshape(H, W) for c in corners)
            lin = (1 - fv) * ((1 - fu) * d00 + fu * d01) + fv * ((1 - fu) * d10 + fu * d11)
        np.copyto(out, lin, where=smooth)
    return out


def mask_pixels(mask) -> tuple:
    """(rows, cols) int64 of the True pixels of a 2-D mask in row-major order, as ``np.nonzero`` gives them.

    A flat index and a divmod: numpy 1.26's 2-D nonzero takes ~7x longer (0.5 ms for a 518x294 mask).
    """
    m = np.asarray(mask)
    return np.divmod(np.flatnonzero(m), m.shape[1])


_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}  # frame headers; C4, C8, CC are DHT, JPG, DAC


def jpeg_shape(data: bytes):
    """(H, W, components) from a JPEG's frame header (SOFn), without decoding; None when there is none."""
    n = len(data)
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker == 0x01 or 0xD0 <= marker <= 0xD8:  # markers without a length
            i += 2
            continue
        if marker in _SOF:
            if i + 10 > n:
                return None
            return (int.from_bytes(data[i + 5:i + 7], "big"), int.from_bytes(data[i + 7:i + 9], "big"), data[i + 9])
        if marker == 0xDA:  # scan data before any frame header
            return None
        i += 2 + int.from_bytes(data[i + 2:i + 4], "big")
    return None

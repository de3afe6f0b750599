"""Level 4, warp consistency: frame t-1's point map carried through ``rel_pose[t]`` into frame t must meet the
depth frame t measured, wherever both see the same static surface.

The warped points are projected with frame t's intrinsics and compared with frame t's depth interpolated at
their sub-pixel positions. Inverse depth is interpolated, because it is affine in the image for a plane, so
ground and walls interpolate exactly:

- dense depth: bilinear between the 4 neighbouring pixels, only where the 4 agree within ``warp_edge_ratio``;
- sparse LiDAR depth: a least-squares plane fitted to the inverse depth of the valid pixels in a small window
  (:class:`SparseTarget`), only where the fit is supported and has a small residual (no depth step inside).

The residual of a point is |z_warped - z_t| / z_t. Moving agents and disocclusions are outliers; the figures
are the median residual and the share of points within ``warp_inlier_rel`` of the depth, over at most
``warp_max_points`` points of frame t-1 per transition (a LiDAR frame has a few thousand; the statistics of a
thousand are as stable, and the planar fits cost per point).
"""

from __future__ import annotations

import numpy as np

from ..imaging import mask_pixels


def _bilinear_inverse_depth(depth, u, v, ratio):
    H, W = depth.shape
    u0 = np.clip(np.floor(u).astype(np.int64), 0, W - 2)
    v0 = np.clip(np.floor(v).astype(np.int64), 0, H - 2)
    fu, fv = u - u0, v - v0
    z = np.stack([depth[v0, u0], depth[v0, u0 + 1], depth[v0 + 1, u0], depth[v0 + 1, u0 + 1]], 1)
    ok = (z > 0).all(1)
    zmax, zmin = z.max(1), np.where(ok, z.min(1), 1)
    ok &= zmax <= ratio * zmin
    inv = np.where(z > 0, 1.0 / np.where(z > 0, z, 1), 0)
    w = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv], 1)
    return (inv * w).sum(1), ok


class SparseTarget:
    """Local planar fits of inverse depth around the valid pixels of a sparse depth map.

    At a query point the valid pixels of a (2 rx + 1) x (2 ry + 1) window around its nearest pixel are fitted
    with an affine function of (u, v) by least squares, which is exact for a planar surface (inverse depth is
    affine in the image for a plane), and the fit is evaluated at the sub-pixel query position. Window sums
    come from prefix sums of the returns' moments, two lookups per window row and query (through a dense table
    of how many returns precede each pixel, not a search). A fit is refused where fewer than 6
    pixels support it, where they do not span both image directions (one scan line), or where its RMS residual
    exceeds ``fit_rel`` of the value (the window straddles a depth step).
    """

    MIN_SUPPORT = 6

    def __init__(self, depth, fit_rel: float):
        H, W = depth.shape
        self.rx, self.ry = max(2, int(np.ceil(0.012 * W))), max(3, int(np.ceil(0.04 * H)))
        self.fit_rel = fit_rel
        self.W, self.H = W, H
        v, u = mask_pixels(depth > 0)  # row-major: sorted by (row, column)
        inv = 1.0 / depth[v, u].astype(np.float64)
        uc, vc = u - W / 2.0, v - H / 2.0  # centred coordinates keep the sums well conditioned
        terms = np.stack([np.ones_like(inv), uc, vc, uc * uc, uc * vc, vc * vc, inv, inv * uc, inv * vc, inv * inv], 1)
        # prefix sums of the 10 moments over the returns in row-major order: the returns of one row inside a
        # column range are one contiguous run, so a window sum is two lookups per row of the window.
        # before[r * W + c]: the number of returns ahead of pixel (r, c) in row-major order (c = W: the row's end)
        self.before = np.concatenate([[0], np.cumsum((depth > 0).reshape(-1), dtype=np.int64)])
        self.prefix = np.concatenate([np.zeros((1, 10)), np.cumsum(terms, 0)])

    def _window_sums(self, pu, pv):
        u0, u1 = np.clip(pu - self.rx, 0, self.W), np.clip(pu + self.rx + 1, 0, self.W)
        r = pv[None, :] + np.arange(-self.ry, self.ry + 1)[:, None]  # (rows, N): every window row at once
        base = np.clip(r, 0, self.H - 1) * self.W
        lo = self.before[base + u0]
        hi = np.where((r >= 0) & (r < self.H), self.before[base + u1], lo)  # rows off the image: empty
        return self.prefix[hi].sum(axis=0) - self.prefix[lo].sum(axis=0)

    def interpolate(self, u, v):
        """Inverse depth at points (N,) and whether it is usable."""
        pu = np.clip(np.rint(u).astype(np.int64), 0, self.W - 1)
        pv = np.clip(np.rint(v).astype(np.int64), 0, self.H - 1)
        S = self._window_sums(pu, pv)                          # (N, 10)
        n, su, sv, suu, suv, svv, si, siu, siv, sii = S.T
        uc, vc = u - self.W / 2, v - self.H / 2
        # normal equations of i ~ a + b (u - uc) + c (v - vc) over the window
        du, dv = su - n * uc, sv - n * vc
        duu = suu - 2 * uc * su + n * uc * uc
        duv = suv - uc * sv - vc * su + n * uc * vc
        dvv = svv - 2 * vc * sv + n * vc * vc
        A = np.stack([np.stack([n, du, dv], -1), np.stack([du, duu, duv], -1), np.stack([dv, duv, dvv], -1)], -2)
        b = np.stack([si, siu - uc * si, siv - vc * si], -1)
        ok = n >= self.MIN_SUPPORT
        # both directions must be spanned: the smaller eigenvalue of the centred second moments
        cuu, cuv, cvv = duu - du * du / np.maximum(n, 1), duv - du * dv / np.maximum(n, 1), dvv - dv * dv / np.maximum(n, 1)
        tr, det = cuu + cvv, cuu * cvv - cuv * cuv
        lam = tr / 2 - np.sqrt(np.maximum(tr * tr / 4 - det, 0))
        ok &= lam / np.maximum(n, 1) >= 0.5
        A[~ok] = np.eye(3)
        beta = np.linalg.solve(A, b[..., None])[..., 0]
        value = beta[:, 0]
        rss = sii - 2 * (beta * b).sum(1) + np.einsum("ni,nij,nj->n", beta, A, beta)
        rms = np.sqrt(np.maximum(rss, 0) / np.maximum(n, 1))
        ok &= (value > 0) & (rms <= self.fit_rel * np.abs(value))
        return np.where(ok, value, 0.0), ok


def warp_residuals(depth_prev, K_prev, depth_cur, K_cur, rel, kind: str, th, target=None):
    """Relative residuals (N,) of frame t-1's points warped into frame t, and the co-visible point count.

    Args:
        depth_prev, depth_cur: (H, W) float32 metres, 0 = unknown.
        K_prev, K_cur: (3, 3) intrinsics. rel: (4, 4) T_cam_t <- cam_t-1.
        kind: 'lidar' (sparse) or 'dense'. target: an optional prebuilt :class:`SparseTarget` of depth_cur.
    Returns:
        residuals float64 (N,) over the co-visible points.
    """
    H, W = depth_cur.shape
    step = int(np.ceil(np.sqrt(H * W / 10000))) if kind == "dense" else 1
    # dense: a regular grid of about 10000 pixels keeps frames cheap; the median is stable
    v, u = mask_pixels(depth_prev[::step, ::step] > 0)
    if v.size > th.warp_max_points:  # an even stride over the row-major returns: the statistics are stable
        keep = np.linspace(0, v.size - 1, th.warp_max_points).astype(np.int64)
        v, u = v[keep], u[keep]
    v, u = v * step, u * step
    z = depth_prev[v, u].astype(np.float64)
    K = np.asarray(K_prev, dtype=np.float64)
    x = (u - K[0, 2] - K[0, 1] * (v - K[1, 2]) / K[1, 1]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    P = np.stack([x, y, z], 1) @ rel[:3, :3].T + rel[:3, 3]
    front = P[:, 2] > 0.1
    P = P[front]
    Kc = np.asarray(K_cur, dtype=np.float64)
    uu = Kc[0, 0] * P[:, 0] / P[:, 2] + Kc[0, 1] * P[:, 1] / P[:, 2] + Kc[0, 2]
    vv = Kc[1, 1] * P[:, 1] / P[:, 2] + Kc[1, 2]
    inside = (uu >= 0) & (uu <= W - 1) & (vv >= 0) & (vv <= H - 1)
    uu, vv, zw = uu[inside], vv[inside], P[inside, 2]
    if kind == "dense":
        inv, ok = _bilinear_inverse_depth(depth_cur, uu, vv, th.warp_edge_ratio)
    else:
        if target is None:
            target = SparseTarget(depth_cur, th.warp_fit_rel)
        inv, ok = target.interpolate(uu, vv)
    ok &= inv > 0
    zt = 1.0 / inv[ok]
    return np.abs(zw[ok] - zt) / zt

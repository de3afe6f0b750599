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
from .sparse import SparseDepth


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
    affine in the image for a plane), and the fit is evaluated at the sub-pixel query position. The returns of
    one window row form one contiguous run in row-major order, found by two lookups in
    :meth:`SparseDepth.before`; a window holds ~10 returns, so its moments are summed over them directly,
    centred on the query (well conditioned). A fit is refused where fewer than 6 pixels support it, where they
    do not span both image directions (one scan line), or where its RMS residual exceeds ``fit_rel`` of the
    value (the window straddles a depth step).
    """

    MIN_SUPPORT = 6
    # window returns gathered at once, about (9 float64 moments each: ~14 MB); more are taken query chunk by query
    # chunk (near-dense depth of the sparse kind at native size reaches ~3000 returns per window)
    MAX_PAIRS = 200_000

    def __init__(self, depth, fit_rel: float):
        """``depth``: (H, W) float32 metres (0 = unknown) or its :class:`SparseDepth`."""
        sp = depth if isinstance(depth, SparseDepth) else SparseDepth(depth)
        H, W = sp.shape
        self.rx, self.ry = max(2, int(np.ceil(0.012 * W))), max(3, int(np.ceil(0.04 * H)))
        self.fit_rel = fit_rel
        self.W, self.H = W, H
        self.sparse = sp
        self.u, self.v = sp.u.astype(np.float64), sp.v.astype(np.float64)
        self.inv = 1.0 / sp.z.astype(np.float64)

    def _counts(self, pu, pv):
        """(first return (N, rows) int64, returns (N, rows)) of every window row of each query."""
        u0, u1 = np.clip(pu - self.rx, 0, self.W), np.clip(pu + self.rx + 1, 0, self.W)
        before, p = self.sparse.before(self.ry)  # padded: window rows off the image hold no returns
        base = (pv[:, None] + (p + np.arange(-self.ry, self.ry + 1))[None, :]) * self.W  # (N, rows) at once
        lo = before[base + u0[:, None]]
        return lo.astype(np.int64), (before[base + u1[:, None]] - lo).astype(np.int64)

    @staticmethod
    def _gather(lo, cnt):
        # run k of cnt[k] returns starts at lo[k]: index = position in the output - output start + lo
        start = np.cumsum(cnt) - cnt
        return np.arange(int(cnt.sum())) + np.repeat(lo - start, cnt)

    def _moments(self, u, v, lo, cnt):
        """Sums (9, N) of du, dv, du^2, du dv, dv^2, i, i du, i dv, i^2 over each query's window returns (du, dv
        centred on the query), for window runs ``lo``, ``cnt`` (N, rows)."""
        N = u.size
        n = cnt.sum(1)
        S = np.zeros((9, N))
        idx = self._gather(lo.ravel(), cnt.ravel())
        if idx.size:
            q = np.repeat(np.arange(N), n)
            du, dv, iv = self.u[idx] - u[q], self.v[idx] - v[q], self.inv[idx]
            terms = np.stack([du, dv, du * du, du * dv, dv * dv, iv, iv * du, iv * dv, iv * iv])
            has = n > 0
            S[:, has] = np.add.reduceat(terms, (np.cumsum(n) - n)[has], axis=1)
        return S, n

    def interpolate(self, u, v):
        """Inverse depth at points (N,) and whether it is usable."""
        u, v = np.asarray(u, dtype=np.float64).reshape(-1), np.asarray(v, dtype=np.float64).reshape(-1)
        N = u.size
        if N == 0:
            return np.zeros(0), np.zeros(0, bool)
        pu = np.clip(np.rint(u).astype(np.int64), 0, self.W - 1)
        pv = np.clip(np.rint(v).astype(np.int64), 0, self.H - 1)
        lo, cnt = self._counts(pu, pv)
        per_query = cnt.sum(1)
        # query chunks of about MAX_PAIRS window returns: a query joins the chunk its first return falls in
        chunk = (np.cumsum(per_query) - per_query) // self.MAX_PAIRS
        bounds = np.r_[0, np.flatnonzero(np.diff(chunk)) + 1, N]
        parts = [self._moments(u[a:b], v[a:b], lo[a:b], cnt[a:b]) for a, b in zip(bounds[:-1], bounds[1:])]
        S = np.concatenate([p[0] for p in parts], axis=1)
        n = np.concatenate([p[1] for p in parts])
        su, sv, suu, suv, svv, si, siu, siv, sii = S
        n = n.astype(np.float64)
        ok = n >= self.MIN_SUPPORT
        # both directions must be spanned: the smaller eigenvalue of the centred second moments
        nn = np.maximum(n, 1)
        cuu, cuv, cvv = suu - su * su / nn, suv - su * sv / nn, svv - sv * sv / nn
        tr, det2 = cuu + cvv, cuu * cvv - cuv * cuv
        lam = tr / 2 - np.sqrt(np.maximum(tr * tr / 4 - det2, 0))
        ok &= lam / nn >= 0.5
        # normal equations of i ~ a + b du + c dv (symmetric 3 x 3), solved by cofactors; a is the value
        c00, c01, c02 = suu * svv - suv * suv, sv * suv - su * svv, su * suv - sv * suu
        c11, c12, c22 = n * svv - sv * sv, su * sv - n * suv, n * suu - su * su
        det = n * c00 + su * c01 + sv * c02
        ok &= np.abs(det) > 0
        det = np.where(ok, det, 1.0)
        a = (c00 * si + c01 * siu + c02 * siv) / det
        b = (c01 * si + c11 * siu + c12 * siv) / det
        c = (c02 * si + c12 * siu + c22 * siv) / det
        rss = sii - (a * si + b * siu + c * siv)  # A beta = rhs: beta' A beta = beta' rhs
        rms = np.sqrt(np.maximum(rss, 0) / nn)
        ok &= (a > 0) & (rms <= self.fit_rel * np.abs(a))
        return np.where(ok, a, 0.0), ok


def warp_residuals(depth_prev, K_prev, depth_cur, K_cur, rel, kind: str, th, target=None, source=None):
    """Relative residuals (N,) of frame t-1's points warped into frame t over the co-visible points.

    Args:
        depth_prev, depth_cur: (H, W) float32 metres, 0 = unknown.
        K_prev, K_cur: (3, 3) intrinsics. rel: (4, 4) T_cam_t <- cam_t-1.
        kind: 'lidar' (sparse) or 'dense'.
        target: an optional prebuilt :class:`SparseTarget` of depth_cur (lidar);
        source: an optional :class:`SparseDepth` of depth_prev (lidar).
    Returns:
        residuals float64 (N,) over the co-visible points.
    """
    H, W = depth_cur.shape
    if kind == "dense":
        step = int(np.ceil(np.sqrt(H * W / 10000)))
        # a regular grid of about 10000 pixels keeps frames cheap; the median is stable
        v, u = mask_pixels(depth_prev[::step, ::step] > 0)
        v, u = v * step, u * step
    else:
        source = source if source is not None else SparseDepth(depth_prev)
        v, u = source.v, source.u
    if v.size > th.warp_max_points:  # an even stride over the row-major points: the statistics are stable
        keep = np.linspace(0, v.size - 1, th.warp_max_points).astype(np.int64)
        v, u = v[keep], u[keep]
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

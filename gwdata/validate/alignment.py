"""Level 4, image-depth alignment: depth discontinuities must sit on image edges.

Per frame, depth-edge points are found (the near side of a depth step of at least ``align_depth_step``; dense
depth: between adjacent pixels, also against unknown depth such as sky; sparse LiDAR: between consecutive
returns along a scan line, the next return to the right within 2 % of the width in the same row or one row
away). Each is placed midway between the two depths,
where the true boundary lies on average. The image's gradient magnitude (3x3 Sobel of the grey image) is normalised to mean 1, so an edge point that lands at random scores 1.

The score of a candidate alignment (shift sx, sy in pixels and zoom z about the principal point,
p' = c + (1 + z)(p - c) + s) is the mean normalised gradient under the moved edge points. Score grids are
accumulated per scene and camera over all its frames (a 32-beam sweep leaves a few dozen edge points per frame;
a 25 ms time offset moves them by 1-2 px, mostly radially, i.e. a zoom) into 16 blocks keyed by frame token,
so the block bootstrap gives a 95 % confidence interval of the estimated shift and zoom. A correct clip peaks at
zero; the reported shift/zoom is the correction that best moves the depth onto the image.

A converter's timing or calibration mistake is systematic: it shows in every scene of a (source, camera). So
each finished scene/camera keeps only a :class:`StreamRecord` (its 16 blocks' time curves, ~5.4 KB) and the
time offset is judged on the estimate pooled per camera over every scene (:func:`pool`: a bootstrap over
scenes, over the blocks of its scenes when it has fewer than :data:`MIN_SCENES_FOR_SCENE_BOOTSTRAP`). A scene
whose own estimate disagrees with the pool is a warning naming it (:func:`disagreement`).
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..imaging import mask_pixels
from .sparse import SparseDepth

BLOCKS = 16
BOOTSTRAP = 200
MIN_SCENES_FOR_SCENE_BOOTSTRAP = 4  # fewer scenes: resample the blocks of all of them
MAX_EDGE_POINTS = 800


def grid(th):
    """(x shifts (S,), y shifts (Sy,), zooms (Z,)) searched: integer pixel shifts (y only where the kind's
    edges can see it, else just 0), zooms from the thresholds."""
    s = np.arange(-th.align_shift_grid_px, th.align_shift_grid_px + 1, dtype=np.float64)
    z0, z1, dz = th.align_zoom_grid
    z = np.round(np.arange(z0, z1 + dz / 2, dz), 6)
    return s, (s if th.align_estimate_y else np.zeros(1)), z


def gradient_map(image) -> np.ndarray:
    """Normalised gradient magnitude (H, W) float32 of a uint8 image, grey (H, W) or BGR (H, W, 3) (OpenCV's
    order): mean 1 (all zeros for a flat image)."""
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    # 8-bit in, float out: the same sums, no float copy
    gx = cv2.Sobel(grey, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(grey, cv2.CV_32F, 0, 1, ksize=3)
    g = cv2.magnitude(gx, gy)  # no extra blur: a wider basin flattens the peak and biases sub-pixel estimates
    m = float(g.mean())
    if m <= 1e-6:
        return np.zeros_like(g)
    g /= np.float32(m)
    return g


def depth_edges(depth, kind: str, th, sparse=None) -> tuple:
    """Depth-edge points (x (N,), y (N,)) float64 in pixels of a depth map (H, W), 0 = unknown, and the depth of
    their near side z (N,). ``sparse``: the map's :class:`SparseDepth` where already found (lidar)."""
    H, W = depth.shape
    step = 1 + th.align_depth_step
    xs, ys, zs = [], [], []
    if kind == "dense":
        for axis in (1, 0):
            a = depth[:, :-1] if axis == 1 else depth[:-1, :]
            b = depth[:, 1:] if axis == 1 else depth[1:, :]
            # 0 = unknown: a known/unknown pair is an edge (lo = 0), its near side the known one
            lo, hi = np.minimum(a, b), np.maximum(a, b)
            edge = (hi > 0) & (hi >= step * lo)
            v, u = mask_pixels(edge)
            near = lo[v, u]
            near = np.where(near > 0, near, hi[v, u])
            xs.append(u + 0.5 if axis == 1 else u.astype(np.float64))
            ys.append(v.astype(np.float64) if axis == 1 else v + 0.5)
            zs.append(near.astype(np.float64))
    else:
        # pair each return with its next return to the right on the same scan line: the first valid pixel
        # within ``gap`` columns, in the same row or one row up or down (scan lines cross rows slowly)
        gap = max(3, int(np.ceil(0.02 * W)))
        sp = sparse if sparse is not None else SparseDepth(depth)
        v, u, zr = sp.v, sp.u, sp.z
        # the same row first (ties keep it): in row-major order a return's next one on its row is the next return
        nxt = np.minimum(np.arange(1, v.size + 1), max(v.size - 1, 0))
        dx = u[nxt] - u
        found = (v[nxt] == v) & (dx >= 1) & (dx <= gap)
        best = np.where(found, dx, gap + 1)
        pick = np.where(found, nxt, -1)
        dy_of = np.zeros(v.size, np.int64)
        for dy in (-1, 1):
            row = v + dy
            j = sp.first_at_or_after(row, u + 1)  # u + 1 = W: the row's end
            ok = j < v.size
            jj = np.where(ok, j, 0)
            dx = u[jj] - u
            ok &= (v[jj] == row) & (dx < best)
            best = np.where(ok, dx, best)
            pick = np.where(ok, jj, pick)
            dy_of = np.where(ok, dy, dy_of)
        found = pick >= 0
        za, zb = zr[found], zr[pick[found]]
        dxq, dyq = best[found], dy_of[found]
        v, u = v[found], u[found]
        edge = np.maximum(za, zb) >= step * np.minimum(za, zb)
        xs.append(u[edge] + 0.5 * dxq[edge].astype(np.float64))
        ys.append(v[edge] + 0.5 * dyq[edge].astype(np.float64))
        zs.append(np.minimum(za, zb)[edge].astype(np.float64))
    x, y, z = np.concatenate(xs), np.concatenate(ys), np.concatenate(zs)
    if x.size > MAX_EDGE_POINTS:  # deterministic thinning of dense edge sets
        keep = np.linspace(0, x.size - 1, MAX_EDGE_POINTS).astype(np.int64)
        x, y, z = x[keep], y[keep], z[keep]
    return x, y, z


def time_grid(th) -> np.ndarray:
    """Searched time offsets (D,) in seconds between a frame's depth and its image."""
    t0, t1, dt = th.align_time_grid
    return np.round(np.arange(t0, t1 + dt / 2, dt), 6)


def _fractional(M, a) -> tuple:
    """(R (A, 3, 3), t (A, 3)) of the rigid motion M (4, 4) scaled to the fractions ``a`` (A,): rotation angle
    and translation times a (Rodrigues' formula about M's rotation axis)."""
    a = np.asarray(a, dtype=np.float64)
    R = M[:3, :3]
    ang = float(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    t = a[:, None] * M[:3, 3]
    if ang < 1e-12:
        return np.broadcast_to(np.eye(3), (a.size, 3, 3)), t
    k = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2 * np.sin(ang))
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    th = (a * ang)[:, None, None]
    return np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * (Kx @ Kx), t


def time_shifted(P, K, motion, times) -> tuple:
    """Pixels (tx, ty), each (D, N), of camera points P (N, 3) taken ``times`` (D,) s after their image, moved
    back into the camera at the image's time by its own motion ``motion`` = (M (4, 4), dt): inv(M^(d / dt))."""
    M, dt = motion
    Ra, ta = _fractional(M, np.asarray(times, dtype=np.float64) / dt)
    Q = (P[None] - ta[:, None]) @ Ra  # row vectors: (P - t) R = (R^T (P - t))^T, into the camera at t
    zq = np.maximum(Q[..., 2], 1e-3)
    return K[0, 0] * Q[..., 0] / zq + K[0, 2], K[1, 1] * Q[..., 1] / zq + K[1, 2]


def _sample(G, mx, my, n):
    vals = cv2.remap(G, np.ascontiguousarray(mx, dtype=np.float32).reshape(-1, n),
                     np.ascontiguousarray(my, dtype=np.float32).reshape(-1, n), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)
    return vals.reshape(mx.shape).sum(-1).astype(np.float64)


def in_boxes(points, boxes, margin: float) -> np.ndarray:
    """(N,) bool: which of ``points`` (N, 3) lie inside any of ``boxes`` (M, 7) [x, y, z, length, width,
    height, yaw] grown by ``margin`` on every side; points and boxes in one frame (z up, yaw about z)."""
    points = np.asarray(points, dtype=np.float64)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    if points.size == 0 or boxes.size == 0:
        return np.zeros(len(points), bool)
    d = points[:, None, :] - boxes[None, :, :3]            # (N, M, 3)
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    lx = c * d[..., 0] + s * d[..., 1]                     # into each box's own axes
    ly = -s * d[..., 0] + c * d[..., 1]
    inside = (np.abs(lx) <= boxes[:, 3] / 2 + margin) & (np.abs(ly) <= boxes[:, 4] / 2 + margin) & \
             (np.abs(d[..., 2]) <= boxes[:, 5] / 2 + margin)
    return inside.any(axis=1)


def frame_scores(image, depth, K, kind: str, th, motion=None, sparse=None, movers=None) -> tuple:
    """Scores of one frame (uint8 image, grey or BGR; depth (H, W), with its :class:`SparseDepth` where already
    found): (summed scores over the shift/zoom grid (S, Sy, Z), summed scores over the time-offset grid (D,) or
    zeros, number of edge points).

    ``motion`` = (M (4, 4), dt): the camera's motion T_later<-earlier over dt seconds around this frame (from
    rel_pose), which turns a time offset d between depth and image into a rigid correction of the depth points:
    depth taken at t + d is moved into the camera at t by inv(M^(d / dt)).

    ``movers`` = (T_box_cam (4, 4), boxes (M, 7)): the boxes of road users moving at this frame's time in a frame
    that T_box_cam maps this camera into. Depth-edge points within ``align_mover_margin_m`` of them leave both
    curves: the time correction models the camera's own motion only (an agent's edges move with the agent and pull
    the estimate toward whatever offset its motion mimics), and with ``--lidar-sweeps`` an agent's returns from
    the other sweeps lie up to a sweep interval's travel off it. The frame keeps the weight of all its points.
    """
    shifts, yshifts, zooms = grid(th)
    times = time_grid(th)
    H, W = depth.shape
    x, y, z = depth_edges(depth, kind, th, sparse)
    margin = shifts.max() + np.abs(zooms).max() * max(W, H) / 2 + 1
    keep = (x >= margin) & (x <= W - 1 - margin) & (y >= margin) & (y <= H - 1 - margin)
    x, y, z = x[keep], y[keep], z[keep]
    S, Sy, Z = len(shifts), len(yshifts), len(zooms)
    n = x.size
    if n == 0:
        return np.zeros((S, Sy, Z)), np.zeros(len(times)), 0
    G = gradient_map(image)
    K = np.asarray(K, dtype=np.float64)
    cx, cy = K[0, 2], K[1, 2]
    P = np.stack([(x - cx) / K[0, 0] * z, (y - cy) / K[1, 1] * z, z], 1)
    still = np.ones(n, bool)
    if movers is not None and len(movers[1]):
        T = np.asarray(movers[0], dtype=np.float64)
        still = ~in_boxes(P @ T[:3, :3].T + T[:3, 3], movers[1], th.align_mover_margin_m)
    gs = still if still.any() else np.ones(n, bool)  # a frame of movers only: scored as before
    ns = int(gs.sum())
    zx = cx + (1 + zooms[:, None]) * (x[gs][None] - cx)        # (Z, N)
    zy = cy + (1 + zooms[:, None]) * (y[gs][None] - cy)
    mx = zx[None, None] + shifts[:, None, None, None]     # (S, 1, Z, N)
    my = zy[None, None] + yshifts[None, :, None, None]    # (1, Sy, Z, N)
    mx, my = np.broadcast_arrays(mx, my)
    grid_scores = _sample(G, mx, my, ns) * (n / ns)  # the frame keeps the weight of its n points
    time_scores = np.zeros(len(times))
    if motion is not None and np.isfinite(motion[0]).all() and motion[1] > 0:
        tx, ty = time_shifted(P, K, motion, times)
        # the time curve: the gradient blurred (a LiDAR edge point sits anywhere between two returns, ~2.6 px
        # apart at 518 wide, so an unblurred 1-px gradient ridge turns each point's curve into a spike train;
        # the blur scales with the width as that spacing does), and each point weighted by how far the searched offsets move it (a far point or one near the
        # principal point of a forward-driving camera barely moves: its score says nothing about time)
        sigma = th.align_time_blur_px + th.align_time_blur_width * W
        k = 2 * int(np.ceil(2.5 * sigma)) + 1  # OpenCV's default 8-sigma kernel costs twice as much at 2 px
        Gt = cv2.GaussianBlur(G, (k, k), sigma) if sigma > 0 else G
        w = np.where(still, np.hypot(tx[-1] - tx[0], ty[-1] - ty[0]), 0.0)
        if w.sum() > 1e-9:
            vals = cv2.remap(Gt, np.ascontiguousarray(tx, dtype=np.float32), np.ascontiguousarray(ty, dtype=np.float32),
                             cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
            time_scores = (vals * w[None]).sum(-1) * (n / w.sum())  # the frame keeps the weight of its n points
    return grid_scores, time_scores, n


@dataclass
class AlignmentAccumulator:
    """Score grids of one scene and camera, summed into bootstrap blocks; mergeable across workers."""
    sums: np.ndarray
    tsums: np.ndarray
    counts: np.ndarray = None
    tcounts: np.ndarray = None
    frames: int = 0

    def __post_init__(self):
        if self.counts is None:
            self.counts = np.zeros(BLOCKS, np.int64)
        if self.tcounts is None:
            self.tcounts = np.zeros(BLOCKS, np.int64)

    @classmethod
    def empty(cls, th):
        s, sy, z = grid(th)
        return cls(np.zeros((BLOCKS, len(s), len(sy), len(z))), np.zeros((BLOCKS, len(time_grid(th)))))

    def add(self, token: str, scores, tscores, n: int, timed: bool):
        b = zlib.crc32(str(token).encode()) % BLOCKS
        self.sums[b] += scores
        self.counts[b] += n
        if timed:
            self.tsums[b] += tscores
            self.tcounts[b] += n
        self.frames += 1

    def merge(self, other: "AlignmentAccumulator"):
        self.sums += other.sums
        self.tsums += other.tsums
        self.counts += other.counts
        self.tcounts += other.tcounts
        self.frames += other.frames

    @property
    def points(self) -> int:
        return int(self.counts.sum())

    def curve(self, weights=None) -> np.ndarray:
        w = np.ones(BLOCKS) if weights is None else weights
        n = float((self.counts * w).sum())
        return np.tensordot(w, self.sums, axes=1) / max(n, 1.0)

    def time_curve(self, weights=None) -> np.ndarray:
        w = np.ones(BLOCKS) if weights is None else weights
        n = float((self.tcounts * w).sum())
        return np.tensordot(w, self.tsums, axes=1) / max(n, 1.0)


def _beats_zero(curves, times, t_hat) -> float:
    """Share of bootstrap curves (B, D) that score higher at the estimate ``t_hat`` than at offset 0: a paired
    test of "no offset" against the estimate, robust where the draws' peaks split between two modes."""
    at = np.array([np.interp(t_hat, times, c) for c in curves])
    zero = np.array([np.interp(0.0, times, c) for c in curves])
    return float(np.mean(at > zero))


def _peak(curve, axes):
    """Sub-grid argmax (sx, sy, zoom) of a score grid, parabolic along each axis; and whether it is interior
    (an axis searched at a single value is interior by definition)."""
    peaks, interior = _peaks(np.asarray(curve)[None], axes)
    return [float(v) for v in peaks[0]], bool(interior[0])


def _peaks(curves, axes):
    """:func:`_peak` of each of B score grids (B, S, Sy, Z) at once: (peaks (B, 3), interior (B,))."""
    B = curves.shape[0]
    flat = curves.reshape(B, -1)
    i = np.unravel_index(np.argmax(flat, axis=1), curves.shape[1:])  # the first maximum, as np.argmax
    rows = np.arange(B)
    out = np.empty((B, 3))
    interior = np.ones(B, bool)
    c = flat[rows, np.ravel_multi_index(i, curves.shape[1:])]
    for ax in range(3):
        vals = np.asarray(axes[ax], dtype=np.float64)
        k = i[ax]
        if len(vals) == 1:
            out[:, ax] = vals[0]
            continue
        inner = (k > 0) & (k < len(vals) - 1)
        lo, hi = list(i), list(i)
        lo[ax], hi[ax] = np.maximum(k - 1, 0), np.minimum(k + 1, len(vals) - 1)
        a, b = curves[(rows, *lo)], curves[(rows, *hi)]
        den = a - 2 * c + b
        with np.errstate(divide="ignore", invalid="ignore"):
            off = np.where(den < 0, 0.5 * (a - b) / np.where(den < 0, den, -1.0), 0.0)
        out[:, ax] = vals[k] + np.where(inner, np.clip(off, -0.5, 0.5) * (vals[1] - vals[0]), 0.0)
        interior &= inner
    return out, interior


@dataclass
class AlignmentEstimate:
    shift: tuple            # (sx, sy) px
    zoom: float
    shift_ci: tuple         # ((lo, hi) x, (lo, hi) y)
    zoom_ci: tuple
    contrast: float         # score at the best alignment (1 = random)
    score_at_zero: float
    interior: bool
    points: int
    frames: int
    blocks: int
    time_offset: float = 0.0   # s: depth taken this long after its image (through the clip's own motion)
    time_ci: tuple = (-np.inf, np.inf)
    time_beats_zero: float = 0.0  # share of bootstrap draws whose curve scores higher at the estimate than at 0
    time_interior: bool = True
    time_points: int = 0
    curve_shift_x: list = field(default_factory=list)   # score vs sx at sy = 0, zoom = 0
    curve_zoom: list = field(default_factory=list)      # score vs zoom at sx = sy = 0
    curve_time: list = field(default_factory=list)      # score vs time offset

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def estimate(acc: AlignmentAccumulator, th, seed: int = 0) -> AlignmentEstimate:
    axes = grid(th)
    shifts, yshifts, zooms = axes
    curve = acc.curve()
    (sx, sy, z), interior = _peak(curve, axes)
    i0 = (len(shifts) // 2, len(yshifts) // 2, int(np.argmin(np.abs(zooms))))
    times = time_grid(th)
    taxes = (times, np.zeros(1), np.zeros(1))
    tcurve = acc.time_curve()
    (toff, _, _), tin = _peak(tcurve[:, None, None], taxes)
    nonempty = np.flatnonzero(acc.counts > 0)
    rng = np.random.default_rng(seed)
    draws, tdraws, tbeat = [], [], 0.0
    if nonempty.size >= 4:  # all resamples at once: the same draws as one choice() per resample
        picks = rng.choice(nonempty, (BOOTSTRAP, nonempty.size))
        w = np.zeros((BOOTSTRAP, BLOCKS))
        np.add.at(w, (np.arange(BOOTSTRAP)[:, None], picks), 1.0)
        n = np.maximum(w @ acc.counts, 1.0)
        curves = np.tensordot(w, acc.sums, axes=1) / n[:, None, None, None]
        draws = _peaks(curves, axes)[0]
        tn = np.maximum(w @ acc.tcounts, 1.0)
        tcurves = np.tensordot(w, acc.tsums, axes=1) / tn[:, None]
        tdraws = _peaks(tcurves[:, :, None, None], taxes)[0][:, 0]
        tbeat = _beats_zero(tcurves, times, toff)
    if len(draws):
        d = np.asarray(draws)
        lo, hi = np.percentile(d, 2.5, axis=0), np.percentile(d, 97.5, axis=0)
        ci = [(float(lo[k]), float(hi[k])) for k in range(3)]
        if not th.align_estimate_y:
            ci[1] = (0.0, 0.0)
        tci = (float(np.percentile(tdraws, 2.5)), float(np.percentile(tdraws, 97.5)))
    else:
        ci = [(-np.inf, np.inf)] * 3
        tci = (-np.inf, np.inf)
    return AlignmentEstimate(
        shift=(float(sx), float(sy)), zoom=float(z), shift_ci=(ci[0], ci[1]), zoom_ci=ci[2],
        contrast=float(curve.max()), score_at_zero=float(curve[i0]), interior=bool(interior), points=acc.points,
        frames=acc.frames, blocks=int(nonempty.size), time_offset=float(toff), time_ci=tci, time_beats_zero=tbeat,
        time_interior=bool(tin), time_points=int(acc.tcounts.sum()), curve_shift_x=curve[:, i0[1], i0[2]].tolist(),
        curve_zoom=curve[i0[0], i0[1], :].tolist(), curve_time=tcurve.tolist())


def min_contrast(th, width: int) -> float:
    """The edge-score minimum for images ``width`` pixels wide."""
    return th.align_min_contrast if width >= th.align_narrow_px else th.align_min_contrast_narrow


def scene_verdict(est: AlignmentEstimate, th, width: int):
    """(status, figure, reason) of one scene/camera estimate for images ``width`` pixels wide. The time offset
    and the edge score are judged on the camera's pool (:func:`pooled_verdict`); a scene is judged here only on
    what its own edges measure well: shift and zoom for dense depth (``align_judge_shift_zoom``). ``figure``:
    the worst share of the shift/zoom limits (at most 1.0 where the CI holds 0), None where not judged."""
    from .findings import FAIL, PASS, WARN
    where = (f"time offset {_ms(est.time_offset)} ms [95% CI {_ms(est.time_ci[0])}, {_ms(est.time_ci[1])}], "
             f"shift ({est.shift[0]:+.2f}, {est.shift[1]:+.2f}) px, zoom {est.zoom:+.2%} [95% CI "
             f"{est.zoom_ci[0]:+.2%}, {est.zoom_ci[1]:+.2%}], edge score {est.contrast:.2f} over {est.points} edge "
             f"points in {est.frames} frames")
    if (not th.align_judge_shift_zoom or est.points < th.align_min_edge_points or width < th.align_min_width_px
            or est.contrast < min_contrast(th, width)):
        return PASS, None, where
    zoom_max = th.align_zoom_max_px / (width / 2)

    def off(value, ci, limit):
        return abs(value) > limit and _ci_excludes(ci, 0.0)

    parts = (("x shift", est.shift[0], est.shift_ci[0], th.align_shift_max_px),
             ("y shift", est.shift[1], est.shift_ci[1], th.align_shift_max_px), ("zoom", est.zoom, est.zoom_ci, zoom_max))
    figure = max(abs(v) / lim if _ci_excludes(ci, 0.0) else min(abs(v) / lim, 1.0) for _, v, ci, lim in parts)
    bad = [] if est.interior else ["best shift/zoom at the edge of the searched range"]
    bad += [name for name, v, ci, lim in parts if off(v, ci, lim)]
    if bad:
        return FAIL, max(figure, 1.0 + 1e-9), f"depth is misaligned with the image: {', '.join(bad)} ({where})"
    if figure > th.near_threshold:
        return WARN, figure, f"shift/zoom near a threshold ({where})"
    return PASS, figure, where


@dataclass
class StreamRecord:
    """What stays of one scene/camera once its estimate is made: the blocks' summed time curves (BLOCKS, D),
    their edge-point counts (BLOCKS,), and the point-weighted edge score at the best shift/zoom. Its size is
    fixed (16 x 41 floats for the default time grid, ~5.4 KB), so the pool grows with the scenes, not the frames.
    """
    scene: str
    camera: str
    tsums: np.ndarray
    tcounts: np.ndarray
    contrast: float
    points: int
    frames: int

    @classmethod
    def of(cls, stream: str, acc: AlignmentAccumulator, est: AlignmentEstimate) -> "StreamRecord":
        scene, _, camera = stream.rpartition("/")
        return cls(scene, camera, acc.tsums.copy(), acc.tcounts.copy(), est.contrast, est.points, est.frames)


@dataclass
class PooledEstimate:
    """The time offset of one (source, camera) pooled over its scenes, with a 95 % bootstrap CI."""
    camera: str
    scenes: int
    unit: str               # what the bootstrap resampled: "scenes" or "blocks"
    time_offset: float
    time_ci: tuple
    time_beats_zero: float  # share of bootstrap draws scoring higher at the estimate than at 0
    time_interior: bool
    time_points: int
    points: int
    frames: int
    contrast: float         # point-weighted mean of the scenes' edge scores at their best shift/zoom
    curve_time: list = field(default_factory=list)

    def to_dict(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in self.__dict__.items()}


def pool(records: list, th, seed: int = 0) -> PooledEstimate:
    """Pool the time curves of one camera's scenes (``records``) and bootstrap the peak: over scenes when
    there are at least :data:`MIN_SCENES_FOR_SCENE_BOOTSTRAP`, else over the non-empty blocks of all of them."""
    times = time_grid(th)
    taxes = (times, np.zeros(1), np.zeros(1))
    if len(records) >= MIN_SCENES_FOR_SCENE_BOOTSTRAP:
        units_s = np.stack([r.tsums.sum(0) for r in records])
        units_n = np.array([r.tcounts.sum() for r in records], dtype=np.float64)
        unit = "scenes"
    else:
        units_s = np.concatenate([r.tsums for r in records])
        units_n = np.concatenate([r.tcounts for r in records]).astype(np.float64)
        unit = "blocks"
    total_n = float(units_n.sum())
    tcurve = units_s.sum(0) / max(total_n, 1.0)
    (toff, _, _), tin = _peak(tcurve[:, None, None], taxes)
    live = np.flatnonzero(units_n > 0)
    tci, beat = (-np.inf, np.inf), 0.0
    if live.size >= 4 or (unit == "scenes" and live.size >= 2):
        rng = np.random.default_rng(seed)
        picks = rng.choice(live, (BOOTSTRAP, live.size))
        w = np.zeros((BOOTSTRAP, units_n.size))
        np.add.at(w, (np.arange(BOOTSTRAP)[:, None], picks), 1.0)
        curves = (w @ units_s) / np.maximum(w @ units_n, 1.0)[:, None]
        draws = _peaks(curves[:, :, None, None], taxes)[0][:, 0]
        tci = (float(np.percentile(draws, 2.5)), float(np.percentile(draws, 97.5)))
        beat = _beats_zero(curves, times, toff)
    pts = np.array([r.points for r in records], dtype=np.float64)
    contrast = float((pts * [r.contrast for r in records]).sum() / max(pts.sum(), 1.0))
    return PooledEstimate(camera=records[0].camera, scenes=len(records), unit=unit, time_offset=float(toff),
                          time_ci=tci, time_beats_zero=beat, time_interior=bool(tin), time_points=int(total_n), points=int(pts.sum()),
                          frames=int(sum(r.frames for r in records)), contrast=contrast, curve_time=tcurve.tolist())


def _ci_excludes(ci, value) -> bool:
    return not (ci[0] <= value <= ci[1])


def _ms(v) -> str:
    return f"{1000 * v:+.1f}"


def pooled_verdict(p: PooledEstimate, th, width: int):
    """(status, figure, reason) of one camera's pooled estimate for images ``width`` pixels wide. ``figure``:
    the worst share of a judged limit (time offset / its threshold, the edge-score minimum / the edge score;
    a time offset whose CI holds 0 counts at most 1.0), None without a verdict; status ``skip`` where the check
    cannot judge at this width."""
    from .findings import FAIL, PASS, SKIP, WARN
    floor = min_contrast(th, width)
    where = (f"time offset {_ms(p.time_offset)} ms [95% CI {_ms(p.time_ci[0])}, {_ms(p.time_ci[1])}] against "
             f"{1000 * th.align_time_max_s:.0f} ms, beats 0 in {p.time_beats_zero:.0%} of draws, edge score {p.contrast:.2f} (min {floor}), "
             f"{p.time_points} edge points in {p.frames} frames of {p.scenes} scene(s), CI over {p.unit}")
    if width < th.align_min_width_px:
        return SKIP, None, f"not judged at {width} px (sub-pixel effects dominate below {th.align_min_width_px} px; {where})"
    if p.points < th.align_min_edge_points:
        return WARN, None, f"too few depth-edge points for a verdict ({where})"
    share_c = floor / max(p.contrast, 1e-9)
    share_t = abs(p.time_offset) / th.align_time_max_s
    if p.time_points < th.align_min_edge_points:
        share_t = 0.0
    elif p.time_beats_zero < th.align_time_beat_share:
        share_t = min(share_t, 1.0)
    figure = max(share_c, share_t)
    if p.contrast < floor:
        return FAIL, figure, f"depth edges do not follow image edges ({where})"
    if p.time_points >= th.align_min_edge_points:
        if not p.time_interior:
            return FAIL, max(figure, 1.0 + 1e-9), f"time offset beyond the searched range ({where})"
        if abs(p.time_offset) > th.align_time_max_s and p.time_beats_zero >= th.align_time_beat_share:
            return FAIL, figure, f"depth is misaligned with the image: time offset between depth and image ({where})"
    near = th.near_threshold
    if abs(p.time_offset) > near * th.align_time_max_s or p.contrast < floor / near:
        return WARN, figure, f"alignment near a threshold ({where})"
    return PASS, figure, where


def disagreement(rec: StreamRecord, est: AlignmentEstimate, p: PooledEstimate, th, seed: int = 0):
    """A reason when one scene's time offset disagrees with its camera's pool, else None: the scene's estimate is
    beyond the threshold, and in ``align_time_beat_share`` of a bootstrap over the scene's blocks its curve
    scores higher at its own estimate than at the pooled one (and than at 0): the paired test the pool's verdict
    uses against 0, which a split percentile CI of a short scene's peak does not give."""
    if p.scenes < 2 or est.time_points < th.align_min_edge_points / 4 or abs(est.time_offset) <= th.align_time_max_s:
        return None
    live = np.flatnonzero(rec.tcounts > 0)
    if live.size < 4:
        return None
    rng = np.random.default_rng(seed)
    picks = rng.choice(live, (BOOTSTRAP, live.size))
    w = np.zeros((BOOTSTRAP, rec.tcounts.size))
    np.add.at(w, (np.arange(BOOTSTRAP)[:, None], picks), 1.0)
    curves = (w @ rec.tsums) / np.maximum(w @ rec.tcounts, 1.0)[:, None]
    times = time_grid(th)
    at = np.array([np.interp(est.time_offset, times, c) for c in curves])
    ref = np.array([np.interp(p.time_offset, times, c) for c in curves])
    zero = np.array([np.interp(0.0, times, c) for c in curves])
    share = float(min(np.mean(at > ref), np.mean(at > zero)))
    if share < th.align_time_beat_share:
        return None
    return (f"this scene's time offset {_ms(est.time_offset)} ms [95% CI {_ms(est.time_ci[0])}, "
            f"{_ms(est.time_ci[1])}] beats the {p.scenes}-scene pool of {p.camera} ({_ms(p.time_offset)} ms) in "
            f"{share:.0%} of draws: one log worth a look")

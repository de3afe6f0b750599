"""Vectorised ray casting against the synthetic world's primitives: one plane (the ground) and oriented boxes.

All quantities are float64 world coordinates (metres). Directions need not be unit length on input; the
returned distances are Euclidean metres along the ray. Surface ids: -1 = miss (sky), 0 = ground, k >= 1 = box
k - 1 of the :class:`BoxArrays` passed in.

Box faces are numbered 0..5 = +x, -x, +y, -y, +z, -z of the box's own frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SKY = -1
GROUND = 0
_EPS_T = 1e-9  # hits closer than this are treated as the ray starting on (or inside) the surface


@dataclass(frozen=True)
class BoxArrays:
    """Structure-of-arrays for B oriented boxes.

    centers: (B, 3) box centres, world.  rotations: (B, 3, 3) R_world_box (columns = box axes in world).
    half: (B, 3) half extents along the box axes (length/2, width/2, height/2).
    """

    centers: np.ndarray
    rotations: np.ndarray
    half: np.ndarray

    def __len__(self) -> int:
        return int(self.centers.shape[0])

    @property
    def radii(self) -> np.ndarray:
        """(B,) bounding-sphere radii."""
        return np.linalg.norm(self.half, axis=1)


def unit(v) -> np.ndarray:
    """Normalise vectors (..., 3) to unit length (float64)."""
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def ray_plane(origins, dirs, normal, offset: float) -> np.ndarray:
    """Distance t >= 0 along unit rays to the plane n.x = offset, inf where parallel or behind.

    origins, dirs: (N, 3); normal: (3,) unit. Returns (N,) float64.
    """
    n = np.asarray(normal, dtype=np.float64)
    denom = dirs @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (offset - origins @ n) / denom
    return np.where(np.isfinite(t) & (t > _EPS_T), t, np.inf)


def ray_boxes(origins, dirs, boxes: BoxArrays, tmax=None):
    """Nearest hit of each unit ray against the boxes (slab method in each box's frame).

    origins, dirs: (N, 3); tmax: optional (N,) distances beyond which hits are not wanted (e.g. the ground hit).
    Returns (t (N,) inf for miss, box index (N,) -1 for miss, face (N,) -1 for miss).
    Only ray/box pairs whose bounding sphere is hit in range are slab-tested, so the cost is
    O(N * B) cheap dot products plus O(pairs) slab tests; callers cull boxes per chunk first (see :func:`cast`).
    """
    n = origins.shape[0]
    t = np.full(n, np.inf)
    best = np.full(n, -1, np.int64)
    face = np.full(n, -1, np.int64)
    if len(boxes) == 0 or n == 0:
        return t, best, face
    tmax = np.full(n, np.inf) if tmax is None else np.asarray(tmax, dtype=np.float64)
    # bounding-sphere pre-test for every (ray, box): perpendicular distance and range, coordinates shifted to
    # the first origin to keep the dot products well conditioned
    o_ref = origins[0]
    o = origins - o_ref
    c = boxes.centers - o_ref
    r = boxes.radii * (1 + 1e-9) + 1e-6
    proj = dirs @ c.T - (dirs * o).sum(1)[:, None]  # (N, B) distance along the ray to the centre's foot
    w2 = (c * c).sum(1)[None] - 2 * (o @ c.T) + (o * o).sum(1)[:, None]  # |c - o|^2
    perp2 = w2 - proj ** 2
    near = np.sqrt(np.maximum(w2, 0)) - r[None]  # no hit can be closer than this
    mask = (perp2 <= r[None] ** 2) & (proj >= -r[None]) & (near < tmax[:, None])
    ri, bi = np.nonzero(mask)
    if ri.size == 0:
        return t, best, face
    R = boxes.rotations[bi]
    # local = R^T (p - c); written as (p - c) @ R for row vectors
    o_l = np.einsum("pk,pkj->pj", origins[ri] - boxes.centers[bi], R)
    d_l = np.einsum("pk,pkj->pj", dirs[ri], R)
    h = boxes.half[bi]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d_l
        t1 = (-h - o_l) * inv
        t2 = (h - o_l) * inv
    # fmin/fmax ignore the NaN of 0 * inf (ray parallel to a slab and exactly on its boundary)
    tmin = np.fmin(t1, t2)
    tfar = np.fmax(t1, t2).min(axis=1)
    ax = np.argmax(tmin, axis=1)
    rows = np.arange(ri.size)
    tnear = tmin[rows, ax]
    hit = (tnear <= tfar) & (tnear > _EPS_T)
    ri, bi, tnear, ax, d_ax = ri[hit], bi[hit], tnear[hit], ax[hit], d_l[rows[hit], ax[hit]]
    if ri.size == 0:
        return t, best, face
    np.minimum.at(t, ri, tnear)
    win = tnear == t[ri]
    best[ri[win]] = bi[win]
    # a ray moving along +axis enters through the -axis face (odd index)
    face[ri[win]] = 2 * ax[win] + (d_ax[win] > 0)
    return t, best, face


def direction_order(origins, dirs) -> np.ndarray:
    """A permutation grouping rays with nearby origins and directions, so chunks are angularly compact.

    Key = origin cell (10 m) then a Morton (Z-order) code of quantised azimuth/elevation.
    """
    cell = np.floor(origins / 10.0).astype(np.int64)
    _, cell_id = np.unique(cell, axis=0, return_inverse=True)
    az = np.arctan2(dirs[:, 1], dirs[:, 0])
    el = np.arcsin(np.clip(dirs[:, 2], -1.0, 1.0))
    qa = np.clip(((az + np.pi) / (2 * np.pi) * 1024).astype(np.int64), 0, 1023)
    qe = np.clip(((el + np.pi / 2) / np.pi * 1024).astype(np.int64), 0, 1023)
    code = np.zeros_like(qa)
    for bit in range(10):
        code |= ((qa >> bit) & 1) << (2 * bit)
        code |= ((qe >> bit) & 1) << (2 * bit + 1)
    key = cell_id.reshape(-1).astype(np.int64) * (1 << 20) + code
    return np.argsort(key, kind="stable")


def _cull(oc, dc, tmax_chunk, boxes: BoxArrays, radii) -> np.ndarray:
    """Indices of boxes whose bounding sphere may be hit by some ray of the chunk before ``tmax_chunk``.

    Conservative test against the cone that contains the chunk's directions, with the sphere radius inflated by
    the spread of the chunk's origins.
    """
    o_ref = oc[0]
    rho = float(np.sqrt(((oc - o_ref) ** 2).sum(axis=1).max()))
    w = boxes.centers - o_ref
    dist = np.linalg.norm(w, axis=1)
    r = radii * (1 + 1e-6) + rho + 1e-6
    keep = dist - r <= tmax_chunk
    s = dc.sum(axis=0)
    ns = np.linalg.norm(s)
    if ns > 1e-6 * len(dc):
        m = s / ns
        cos_a = float(np.clip((dc @ m).min(), -1.0, 1.0))
        alpha = np.arccos(cos_a)
        inside = dist <= r
        with np.errstate(invalid="ignore", divide="ignore"):
            beta = np.arcsin(np.clip(r / dist, 0.0, 1.0))
            gamma = np.arccos(np.clip((w @ m) / dist, -1.0, 1.0))
        keep &= inside | (gamma <= alpha + beta + 1e-9)
    return np.nonzero(keep)[0]


def cast(origins, dirs, boxes: BoxArrays, ground: bool = True, chunk: int = 4096, order=None):
    """Cast rays against the ground plane z = 0 and the boxes.

    Args:
        origins: (N, 3) or (3,) ray origins, world.
        dirs: (N, 3) ray directions, world (any positive length).
        boxes: the boxes of the scene at this instant.
        ground: include the plane z = 0.
        chunk: rays processed together (bounds memory to O(chunk * boxes-in-view)).
        order: optional permutation of the rays that makes consecutive chunks angularly compact (e.g. image
            tiles); computed with :func:`direction_order` when None.
    Returns:
        (distance (N,) float64 metres, inf for a miss; surface id (N,) int64; face (N,) int64, -1 unless a box).
    """
    d = unit(np.asarray(dirs, dtype=np.float64).reshape(-1, 3))
    o = np.broadcast_to(np.asarray(origins, dtype=np.float64), d.shape)
    n = d.shape[0]
    dist = np.full(n, np.inf)
    sid = np.full(n, SKY, np.int64)
    face = np.full(n, -1, np.int64)
    if ground:
        tg = ray_plane(o, d, (0.0, 0.0, 1.0), 0.0)
        hit = np.isfinite(tg)
        dist[hit] = tg[hit]
        sid[hit] = GROUND
    if len(boxes) == 0 or n == 0:
        return dist, sid, face
    if order is None:
        order = direction_order(o, d)
    radii = boxes.radii
    for start in range(0, n, chunk):
        idx = order[start:start + chunk]
        oc, dc = o[idx], d[idx]
        cand = _cull(oc, dc, float(dist[idx].max()), boxes, radii)
        if cand.size == 0:
            continue
        sub = BoxArrays(boxes.centers[cand], boxes.rotations[cand], boxes.half[cand])
        t, b, f = ray_boxes(oc, dc, sub, tmax=dist[idx])
        closer = t < dist[idx]
        if not np.any(closer):
            continue
        sel = idx[closer]
        dist[sel] = t[closer]
        sid[sel] = cand[b[closer]] + 1
        face[sel] = f[closer]
    return dist, sid, face

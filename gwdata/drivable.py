"""Drivable-area polygons: a world-frame set queried around a pose, its packed per-clip form, footprint tests.

Geometry only: no dataset, no model. A source builds a :class:`DrivableArea` from whatever map it reads (world
frame, metres, float64); the clip assembly stores :meth:`DrivableArea.around` a pose as vertex arrays in that
pose's SE(2) frame (x forward, y left), and readers test footprints against them with :func:`footprints_inside`.

Packed form (the decoded clip's ``map``; every array C-contiguous, no objects)::

    vertices      (V, 2) float32   ring vertices in the clip's current ego frame, m; rings are not closed
    ring_start    (R + 1,) int32   ring r is vertices[ring_start[r]:ring_start[r + 1]]
    ring_polygon  (R,) int32       the polygon ring r belongs to; a polygon's first ring is its exterior,
                                   later ones its holes (polygons in order, their rings contiguous)
    layer         (P,) str         the map layer each polygon came from
    id            (P,) str         its id in that layer

Containment is strict, as shapely's ``contains`` (and NAVSIM's ``shapely.vectorized.contains``) decides it: a
point on a polygon's boundary is not inside it.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.geometry import Polygon

from .clip import MAP_ARRAYS


class DrivableArea:
    """Drivable polygons in a world frame, with a spatial index.

    Args:
        polygons: shapely Polygons (world frame, metres; MultiPolygons are split into their parts).
        layers, ids: one layer name and one id per polygon given.
        half_size: the half side (m) of the square :meth:`around` queries by default.
    """

    def __init__(self, polygons, layers, ids, half_size: float = 100.0):
        self.half_size = float(half_size)
        geoms, lay, pid = [], [], []
        for g, layer, i in zip(polygons, layers, ids):
            parts = list(g.geoms) if g.geom_type == "MultiPolygon" else [g]
            for p in parts:
                if p.geom_type != "Polygon":
                    raise ValueError(f"{layer} {i}: a {p.geom_type}, not a polygon")
                if not p.is_empty:
                    geoms.append(p)
                    lay.append(str(layer))
                    pid.append(str(i))
        self.polygons = np.array(geoms, dtype=object)
        self.layers = lay
        self.ids = pid
        self._tree = shapely.STRtree(self.polygons)

    def __len__(self) -> int:
        return len(self.polygons)

    def query_box(self, x0, y0, x1, y1) -> np.ndarray:
        """Indices (ascending) of the polygons intersecting the axis-aligned box [x0, x1] x [y0, y1]."""
        idx = self._tree.query(shapely.box(x0, y0, x1, y1), predicate="intersects")
        return np.sort(np.asarray(idx, dtype=np.int64))

    def around(self, pose_xy_yaw, half_size=None) -> dict:
        """The packed polygons intersecting the square of +-``half_size`` m (world axes) around a pose, in that
        pose's SE(2) frame: p_local = R(-yaw) (p_world - xy). Whole polygons, never clipped to the square."""
        x, y, yaw = (float(v) for v in pose_xy_yaw)
        half_size = self.half_size if half_size is None else float(half_size)
        idx = self.query_box(x - half_size, y - half_size, x + half_size, y + half_size)
        c, s = math.cos(yaw), math.sin(yaw)
        rings, owner = [], []
        for k, i in enumerate(idx):
            p = self.polygons[i]
            for r in [p.exterior, *p.interiors]:
                xy = np.asarray(r.coords, dtype=np.float64)[:-1, :2]  # shapely closes rings: drop the repeat
                dx, dy = xy[:, 0] - x, xy[:, 1] - y
                rings.append(np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1))
                owner.append(k)
        return pack(rings, owner, [self.layers[i] for i in idx], [self.ids[i] for i in idx])


def pack(rings, ring_polygon, layers, ids) -> dict:
    """Packed arrays (module docstring) from ring vertex arrays (each (n, 2), not closed) and their owners."""
    lengths = [len(r) for r in rings]
    verts = np.concatenate(rings).astype(np.float32) if rings else np.zeros((0, 2), np.float32)
    return {"vertices": np.ascontiguousarray(verts.reshape(-1, 2)),
            "ring_start": np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32),
            "ring_polygon": np.asarray(ring_polygon, dtype=np.int32).reshape(-1),
            "layer": np.asarray(layers, dtype=str).reshape(-1), "id": np.asarray(ids, dtype=str).reshape(-1)}


def packed_problem(m: dict):
    """One-line reason a packed map is malformed (missing arrays, inconsistent offsets), or None."""
    if not isinstance(m, dict) or any(k not in m for k in MAP_ARRAYS):
        return f"map lacks some of {', '.join(MAP_ARRAYS)}"
    v, rs, rp, lay, pid = (np.asarray(m[k]) for k in MAP_ARRAYS)
    if v.ndim != 2 or v.shape[1] != 2 or not np.isfinite(v).all():
        return f"map vertices have shape {v.shape} or are not finite"
    if rs.ndim != 1 or rs.size != rp.size + 1 or rs[0] != 0 or rs[-1] != len(v) or np.any(np.diff(rs) < 3):
        return "map ring offsets do not cut the vertices into rings of at least 3 vertices"
    P = lay.size
    if pid.size != P or (rp.size and (rp[0] != 0 or np.any(np.diff(rp) < 0) or np.any(np.diff(rp) > 1)
                                      or rp[-1] != P - 1)) or (rp.size == 0 and P):
        return "map rings and polygons disagree (each polygon needs its rings, in order)"
    return None


def polygons_of(m: dict) -> list:
    """Shapely Polygons of a packed map (local frame, float64 from the stored float32)."""
    v = np.asarray(m["vertices"], np.float64)
    rs, rp = np.asarray(m["ring_start"]), np.asarray(m["ring_polygon"])
    out, rings = [], []
    for r in range(len(rp)):
        ring = v[rs[r]:rs[r + 1]]
        if r > 0 and rp[r] != rp[r - 1]:
            out.append(Polygon(rings[0], rings[1:]))
            rings = []
        rings.append(ring)
    if rings:
        out.append(Polygon(rings[0], rings[1:]))
    return out


def points_inside(polygons, points) -> np.ndarray:
    """Whether each point (..., 2) lies strictly inside at least one of ``polygons`` (shapely Polygons) -> (...)."""
    pts = np.asarray(points, np.float64)
    flat = pts.reshape(-1, 2)
    inside = np.zeros(len(flat), bool)
    shapely.prepare(list(polygons))  # an edge index per polygon: a test costs log(vertices), not all of them
    for p in polygons:
        todo = ~inside
        if not todo.any():
            break
        inside[todo] = shapely.contains_xy(p, flat[todo, 0], flat[todo, 1])
    return inside.reshape(pts.shape[:-1])


def footprint_corners(poses, front: float, rear: float, half_width: float) -> np.ndarray:
    """Corners (..., 4, 2) of a vehicle box at poses (..., 3) (x, y, heading): front-left, front-right,
    rear-right, rear-left, with the box reaching ``front`` m ahead of the pose origin, ``rear`` m behind it and
    ``half_width`` m to each side."""
    p = np.asarray(poses, np.float64)
    f = np.stack([np.cos(p[..., 2]), np.sin(p[..., 2])], axis=-1)  # forward
    left = np.stack([-f[..., 1], f[..., 0]], axis=-1)
    lon = np.array([front, front, -rear, -rear])
    lat = np.array([half_width, -half_width, -half_width, half_width])
    return p[..., None, :2] + lon[:, None] * f[..., None, :] + lat[:, None] * left[..., None, :]


def footprints_inside(polygons, poses, front: float, rear: float, half_width: float) -> np.ndarray:
    """(...) bool: every corner of the box at each pose (..., 3) lies inside some polygon (each corner may lie in
    a different one), NAVSIM's drivable-area rule."""
    return points_inside(polygons, footprint_corners(poses, front, rear, half_width)).all(axis=-1)

"""Approximation of NAVSIM's PDM score per trajectory proposal, from what one clip holds.

NAVSIM (v1 PDMS, navsim ``pdm_scorer.py``) scores a proposal by simulating it at 10 Hz with an LQR tracker and a
kinematic bicycle model on the nuPlan map, then combines

    PDMS = NC * DAC * (5 EP + 5 TTC + 2 C) / 12

with NC no at-fault collision, DAC drivable-area compliance, EP ego progress, TTC time-to-collision within
bound and C comfort. A clip carries no simulator, no route and, unless converted with maps, no map, so this
module scores the proposal's own poses against the clip's agent boxes and, where it has one, its drivable area
(docs/training.md, "Score targets", lists every difference from NAVSIM):

- **states**: the current ego pose (origin) plus the T = 8 proposal poses at 0.5 s, i.e. the 9 times at which
  ``agents["boxes"]`` are given; velocities and accelerations come from a C2 not-a-knot cubic spline through
  those poses, sampled at NAVSIM's 10 Hz for comfort.
- **footprint**: nuPlan's Chrysler Pacifica box (5.176 m x 2.297 m), placed from ``meta["ego_origin"]``: its
  centre is 1.461 m ahead of a rear-axle origin and at a box-centre origin.
- **NC**: an oriented-box overlap with an agent counts as at fault unless the ego is stopped, or the agent is
  behind the ego (rear-ended), or the contact is lateral (not on the front bumper) with a moving agent; an
  agent once hit without fault is ignored afterwards. A lateral contact is at fault where the footprint is off
  the clip's drivable area (with a map; without one never); NAVSIM's "in multiple lanes" half of that rule needs
  lanes, which clips do not store. Every clip agent is a road user: score 0.
- **TTC**: the ego box at each time, pushed along its heading at its speed by 0 and 0.5 s (NAVSIM: 0, 0.3, 0.6,
  0.9 s at 10 Hz), overlapping an agent box of that later time that lies ahead (within 30 degrees of the ego's
  heading) -> 0.
- **EP**: progress of the proposal's end pose along the expert trajectory's polyline, normalised by the
  expert's own progress (NAVSIM: by the PDM-Closed proposal's) as NAVSIM normalises: ``m p / max(P, m p)``
  when that maximum exceeds 5 m, else 1 (0 where m = NC * DAC = 0).
- **C**: NAVSIM's six comfort bounds (pdm_comfort_metrics.py) on the spline's longitudinal and lateral
  acceleration, acceleration-magnitude jerk, longitudinal jerk, yaw rate and yaw acceleration, all strict.
- **DAC**: where the clip holds its drivable area (``batch["map"]``, the polygons NAVSIM's +-100 m query
  returns: roadblocks, intersections, car parks), the poses interpolated to 10 Hz (linearly in x, y and the
  unwrapped heading; that nuPlan's ``InterpolatedTrajectory`` interpolates states linearly is unverified here,
  and NAVSIM then tracks the result with its LQR/bicycle simulator, which is not modelled) and every corner of
  the footprint at each of them must lie strictly inside some drivable polygon (``_calculate_ego_area``: a
  corner in no polygon is off road; ``_calculate_drivable_area_compliance``: off road at any time -> 0).
  Without a map DAC := 1; :func:`map_flags` says which clips of a batch used one. With a map, a lateral contact
  at a pose whose footprint is off the drivable area is at fault (NAVSIM's ``NON_DRIVABLE_AREA`` rule).

Frames: everything is in the clip's current ego frame (FLU, x forward, y left), headings in radians, CCW.
Vectorised over (B, R) in float64 numpy; the torch entry point converts at its boundary.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from gwdata import drivable

STEP_S = 0.5  # clip trajectories and agent boxes: 0.5 s apart (docs/clip-format.md)
DENSE_STEP_S = 0.1  # NAVSIM simulates and scores at 10 Hz

# nuPlan's get_pacifica_parameters(): width 2 * 1.1485, rear axle -> front bumper 4.049, -> rear bumper 1.127.
EGO_WIDTH = 2 * 1.1485
EGO_FRONT = 4.049
EGO_REAR = 1.127
EGO_LENGTH = EGO_FRONT + EGO_REAR
REAR_AXLE_TO_CENTRE = EGO_LENGTH / 2 - EGO_REAR  # 1.461 m
# meta["ego_origin"] -> how far the footprint centre lies ahead of the ego origin (docs/conventions.md)
ORIGIN_TO_CENTRE = {"rear_axle": REAR_AXLE_TO_CENTRE, "rear_axle_ground": REAR_AXLE_TO_CENTRE,
                    "box_bottom_centre": 0.0}

# NAVSIM pdm_comfort_metrics.py limits
MAX_LON_ACCEL = 2.40  # m/s^2
MIN_LON_ACCEL = -4.05  # m/s^2
MAX_ABS_LAT_ACCEL = 4.89  # m/s^2
MAX_ABS_MAG_JERK = 8.37  # m/s^3
MAX_ABS_LON_JERK = 4.13  # m/s^3
MAX_ABS_YAW_ACCEL = 1.93  # rad/s^2
MAX_ABS_YAW_RATE = 0.95  # rad/s

# NAVSIM pdm_scorer.py / nuPlan thresholds
EGO_STOPPED_SPEED = 5e-2  # m/s: a collision at this ego speed or below is not the ego's fault
TRACK_STOPPED_SPEED = 5e-2  # m/s: hitting an agent this slow is at fault
TTC_STOPPED_SPEED = 5e-3  # m/s: TTC is not checked for an ego this slow
TTC_OFFSETS = (0, 1)  # steps of STEP_S ahead (0 and 0.5 s: the 0.5 s grid inside NAVSIM's 1 s window)
AHEAD_DEG = 30.0
BEHIND_DEG = 150.0
PROGRESS_DISTANCE_THRESHOLD = 5.0  # m
WEIGHTS = {"ep": 5.0, "ttc": 5.0, "comfort": 2.0}

SUBSCORES = ("nc", "dac", "ep", "ttc", "comfort")


# --------------------------------------------------------------------------------------------------------------
# Oriented boxes


def boxes_overlap(ca, ha, la, wa, cb, hb, lb, wb) -> np.ndarray:
    """Whether oriented rectangles A and B overlap (touching counts), by the separating-axis test.

    Args (broadcast against each other): centres ``ca``, ``cb`` (..., 2); headings ``ha``, ``hb`` (...) in
    radians; half-lengths ``la``, ``lb`` along the heading and half-widths ``wa``, ``wb`` across it (...). A
    half-extent of 0 makes a segment. Any NaN gives False.
    """
    ca, cb = np.asarray(ca, np.float64), np.asarray(cb, np.float64)
    la, wa, lb, wb = (np.asarray(v, np.float64) for v in (la, wa, lb, wb))
    ha, hb = np.asarray(ha, np.float64), np.asarray(hb, np.float64)
    d = cb - ca
    shape = np.broadcast_shapes(d.shape[:-1], ha.shape, hb.shape, la.shape, wa.shape, lb.shape, wb.shape)
    if shape == ():  # one pair: np.nonzero needs at least one axis
        return boxes_overlap(ca[None], ha[None], la[None], wa[None], cb[None], hb[None], lb[None], wb[None])[0]
    # most pairs are far apart: the bounding circles reject them before the 4-axis test
    with np.errstate(invalid="ignore"):
        near = np.broadcast_to((d ** 2).sum(-1) <= (np.hypot(la, wa) + np.hypot(lb, wb)) ** 2, shape)
    out = np.zeros(shape, bool)
    idx = np.nonzero(near)
    if idx[0].size == 0:
        return out

    def take(x):
        return np.broadcast_to(x, shape)[idx]

    dx, dy = take(d[..., 0]), take(d[..., 1])
    ha, hb, la, wa, lb, wb = (take(v) for v in (ha, hb, la, wa, lb, wb))
    delta = hb - ha
    c, s = np.abs(np.cos(delta)), np.abs(np.sin(delta))
    cos_a, sin_a, cos_b, sin_b = np.cos(ha), np.sin(ha), np.cos(hb), np.sin(hb)
    # centre offset in A's axes and in B's axes
    ax, ay = cos_a * dx + sin_a * dy, -sin_a * dx + cos_a * dy
    bx, by = cos_b * dx + sin_b * dy, -sin_b * dx + cos_b * dy
    out[idx] = ((np.abs(ax) <= la + lb * c + wb * s) & (np.abs(ay) <= wa + lb * s + wb * c)
                & (np.abs(bx) <= lb + la * c + wa * s) & (np.abs(by) <= wb + la * s + wa * c))
    return out


def relative_angle(origin_xy, heading, target_xy) -> np.ndarray:
    """Angle (rad, in [0, pi]) between a heading and the direction from ``origin_xy`` to ``target_xy`` (..., 2);
    NaN where the points coincide (then neither 'ahead' nor 'behind' holds, as in nuPlan)."""
    d = np.asarray(target_xy, np.float64) - np.asarray(origin_xy, np.float64)
    n = np.linalg.norm(d, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        cosang = (np.cos(heading) * d[..., 0] + np.sin(heading) * d[..., 1]) / n
        return np.arccos(np.clip(cosang, -1.0, 1.0))


# --------------------------------------------------------------------------------------------------------------
# Kinematics: a C2 cubic spline through the 9 poses


@functools.lru_cache(maxsize=16)
def _spline_system(n: int, h: float, clamped: bool) -> np.ndarray:
    """Inverse of the (n+1)x(n+1) moment system of a cubic spline on n uniform segments of length h.

    Rows: start = clamped slope (2 M0 + M1 = 6/h ((y1 - y0)/h - v0)) or not-a-knot; interior
    M_{i-1} + 4 M_i + M_{i+1} = 6/h^2 (y_{i-1} - 2 y_i + y_{i+1}); end = not-a-knot (the third derivative is
    continuous at the last interior knot). Not-a-knot ends invent no boundary value (a natural end would force
    zero acceleration there) and reproduce any cubic exactly.
    """
    A = np.zeros((n + 1, n + 1))
    if clamped:
        A[0, :2] = (2.0, 1.0)
    else:
        A[0, :3] = (1.0, -2.0, 1.0)
    for i in range(1, n):
        A[i, i - 1:i + 2] = (1.0, 4.0, 1.0)
    A[n, n - 2:n + 1] = (1.0, -2.0, 1.0)
    inv = np.linalg.inv(A)
    inv.setflags(write=False)  # cached and shared
    return inv


def spline_derivatives(y, h: float, v0=None, samples_per_step: int = 5) -> np.ndarray:
    """Value and first three derivatives of a cubic spline through uniform knots, sampled densely.

    Args:
        y: (..., n+1) knot values at t = 0, h, ..., n h (float64).
        h: knot spacing in seconds.
        v0: (...) start slope, NaN/None = not-a-knot start.
        samples_per_step: dense samples per knot interval (5 at h = 0.5 s gives NAVSIM's 10 Hz).
    Returns:
        (4, ..., n*samples_per_step + 1): y, y', y'', y''' at t = k h / samples_per_step. The third derivative
        is piecewise constant; at a knot it takes the following segment's value (the last one: the last
        segment's).
    """
    y = np.asarray(y, np.float64)
    n = y.shape[-1] - 1
    if n < 2:
        raise ValueError(f"a spline needs at least 3 knots, got {n + 1}")
    rhs = np.zeros(y.shape)
    rhs[..., 1:n] = 6.0 / h ** 2 * (y[..., :-2] - 2 * y[..., 1:-1] + y[..., 2:])
    v0 = np.full(y.shape[:-1], np.nan) if v0 is None else np.broadcast_to(np.asarray(v0, np.float64), y.shape[:-1])
    clamp = np.isfinite(v0)
    rhs_c = rhs.copy()
    rhs_c[..., 0] = 6.0 / h * ((y[..., 1] - y[..., 0]) / h - np.where(clamp, v0, 0.0))
    M = np.where(clamp[..., None], rhs_c @ _spline_system(n, h, True).T, rhs @ _spline_system(n, h, False).T)
    k = np.arange(n * samples_per_step + 1)
    seg = np.minimum(k // samples_per_step, n - 1)
    s = (k - seg * samples_per_step) * (h / samples_per_step)
    y0, y1 = y[..., seg], y[..., seg + 1]
    m0, m1 = M[..., seg], M[..., seg + 1]
    b = (y1 - y0) / h - h * (2 * m0 + m1) / 6.0
    j = (m1 - m0) / h
    val = y0 + b * s + m0 / 2 * s ** 2 + j / 6 * s ** 3
    d1 = b + m0 * s + j / 2 * s ** 2
    d2 = m0 + j * s
    return np.stack([val, d1, d2, j])


def kinematics(poses, v0=None, yaw_rate0=None, h: float = STEP_S) -> dict:
    """Dense motion of ego poses from a spline through x, y and the unwrapped heading.

    Args:
        poses: (..., n+1, 3) (x, y, heading) at t = 0, h, ..., n h; pose 0 is the current pose.
        v0: (..., 2) optional current velocity (vx, vy) in the same frame to clamp the start slope to; NaN or
            None = a not-a-knot start (from the poses alone).
        yaw_rate0: (...) optional current yaw rate, likewise.
    Returns dict of (..., 5n+1) arrays at 10 Hz (for h = 0.5 s): ``speed`` (m/s), ``lon_accel``, ``lat_accel``
    (m/s^2 along and across the pose heading), ``mag_jerk`` (d|a|/dt), ``lon_jerk`` (m/s^3), ``yaw_rate``
    (rad/s), ``yaw_accel`` (rad/s^2), and ``knot`` = the dense index of each pose.
    """
    p = np.asarray(poses, np.float64)
    batch = p.shape[:-2]
    v0 = np.full(batch + (2,), np.nan) if v0 is None else np.broadcast_to(np.asarray(v0, np.float64), batch + (2,))
    w0 = np.full(batch, np.nan) if yaw_rate0 is None else np.broadcast_to(np.asarray(yaw_rate0, np.float64), batch)
    both = np.isfinite(v0).all(axis=-1)
    x = spline_derivatives(p[..., 0], h, np.where(both, v0[..., 0], np.nan))
    y = spline_derivatives(p[..., 1], h, np.where(both, v0[..., 1], np.nan))
    th = spline_derivatives(np.unwrap(p[..., 2], axis=-1), h, w0)
    heading, yaw_rate, yaw_accel = th[0], th[1], th[2]
    f = np.stack([np.cos(heading), np.sin(heading)])  # forward unit vector
    left = np.stack([-f[1], f[0]])
    vel, acc, jerk = np.stack([x[1], y[1]]), np.stack([x[2], y[2]]), np.stack([x[3], y[3]])
    lon_accel = (acc * f).sum(0)
    lat_accel = (acc * left).sum(0)
    amag = np.sqrt((acc ** 2).sum(0))
    # d|a|/dt = a.j / |a|, bounded by |j|; where |a| vanishes the ratio is taken as 0
    mag_jerk = np.where(amag > 1e-9, (acc * jerk).sum(0) / np.maximum(amag, 1e-9), 0.0)
    # d/dt (a . f) = j . f + a . df/dt, df/dt = yaw_rate * left
    lon_jerk = (jerk * f).sum(0) + yaw_rate * lat_accel
    steps = (x.shape[-1] - 1) // (p.shape[-2] - 1)
    return {"speed": np.sqrt((vel ** 2).sum(0)), "lon_accel": lon_accel, "lat_accel": lat_accel,
            "mag_jerk": mag_jerk, "lon_jerk": lon_jerk, "yaw_rate": yaw_rate, "yaw_accel": yaw_accel,
            "knot": np.arange(p.shape[-2]) * steps}


def comfort(kin: dict) -> np.ndarray:
    """NAVSIM's six comfort bounds held at every dense sample -> (...) float 1.0 / 0.0."""
    ok = ((kin["lon_accel"] > MIN_LON_ACCEL) & (kin["lon_accel"] < MAX_LON_ACCEL)
          & (np.abs(kin["lat_accel"]) < MAX_ABS_LAT_ACCEL) & (np.abs(kin["mag_jerk"]) < MAX_ABS_MAG_JERK)
          & (np.abs(kin["lon_jerk"]) < MAX_ABS_LON_JERK) & (np.abs(kin["yaw_accel"]) < MAX_ABS_YAW_ACCEL)
          & (np.abs(kin["yaw_rate"]) < MAX_ABS_YAW_RATE))
    return ok.all(axis=-1).astype(np.float64)


# --------------------------------------------------------------------------------------------------------------
# Collisions


def ego_boxes(poses, origin_to_centre) -> tuple:
    """Ego footprint centres (..., 2) and headings (...) of poses (..., 3); ``origin_to_centre`` (broadcast to
    poses[..., 0]) in metres along the heading."""
    p = np.asarray(poses, np.float64)
    off = np.asarray(origin_to_centre, np.float64)
    c = p[..., :2] + off[..., None] * np.stack([np.cos(p[..., 2]), np.sin(p[..., 2])], axis=-1)
    return c, p[..., 2]


def agent_speeds(boxes, valid, h: float = STEP_S) -> np.ndarray:
    """Agent speeds (B, T, N) in m/s by differences of box centres over time (central where both neighbours
    are valid, else one-sided); NaN where an agent is seen at one time only."""
    c = np.where(valid[..., None], boxes[..., :2], np.nan).astype(np.float64)
    fwd = np.full(c.shape, np.nan)
    fwd[:, :-1] = (c[:, 1:] - c[:, :-1]) / h
    bwd = np.full(c.shape, np.nan)
    bwd[:, 1:] = fwd[:, :-1]
    cen = (fwd + bwd) / 2
    v = np.where(np.isfinite(cen), cen, np.where(np.isfinite(fwd), fwd, bwd))
    return np.linalg.norm(v, axis=-1)


def overlaps(poses, boxes, valid, origin_to_centre, shift=None) -> np.ndarray:
    """Ego footprint at each pose against the agent boxes of the same time.

    Args:
        poses: (B, R, T, 3) ego poses; boxes (B, T, N, 7) [x, y, z, l, w, h, yaw]; valid (B, T, N);
        origin_to_centre: (B,) metres; shift: optional (B, R, T) metres to push the ego box along its heading.
    Returns: (B, R, T, N) bool.
    """
    c, hd = ego_boxes(poses, np.asarray(origin_to_centre, np.float64)[:, None, None])
    if shift is not None:
        c = c + shift[..., None] * np.stack([np.cos(hd), np.sin(hd)], axis=-1)
    b = boxes.astype(np.float64)[:, None]  # (B, 1, T, N, 7)
    hit = boxes_overlap(c[..., None, :], hd[..., None], EGO_LENGTH / 2, EGO_WIDTH / 2,
                        b[..., :2], b[..., 6], b[..., 3] / 2, b[..., 4] / 2)
    return hit & valid[:, None]


def no_at_fault_collision(poses, speeds, boxes, valid, origin_to_centre, hit=None, off_road=None) -> tuple:
    """NC per proposal (B, R) in {0, 1} and the first at-fault time index (B, R) (-1 = none), see the module
    docstring; ``speeds`` (B, R, T) ego speeds at the poses; ``hit`` (B, R, T, N): :func:`overlaps`, if known;
    ``off_road`` (B, R, T) bool: the footprint leaves the drivable area there (a lateral contact is then at
    fault, NAVSIM's non-drivable-area rule); None = never."""
    B, R, T, _ = poses.shape
    if hit is None:
        hit = overlaps(poses, boxes, valid, origin_to_centre)
    at_fault = np.zeros_like(hit)
    idx = np.nonzero(hit)
    if idx[0].size:  # classify only the contacts
        bi, ri, ti, ni = idx
        pose, box = poses[bi, ri, ti], boxes[bi, ti, ni].astype(np.float64)
        c, hd = ego_boxes(pose, np.asarray(origin_to_centre, np.float64)[bi])
        # the front bumper: a segment across the box's front edge
        front = c + (EGO_LENGTH / 2) * np.stack([np.cos(hd), np.sin(hd)], axis=-1)
        bumper = boxes_overlap(front, hd, 0.0, EGO_WIDTH / 2, box[:, :2], box[:, 6], box[:, 3] / 2, box[:, 4] / 2)
        with np.errstate(invalid="ignore"):
            track_stopped = agent_speeds(boxes, valid)[bi, ti, ni] <= TRACK_STOPPED_SPEED  # NaN: moving
            behind = relative_angle(pose[:, :2], pose[:, 2], box[:, :2]) > math.radians(BEHIND_DEG)
        ego_stopped = speeds[bi, ri, ti] <= EGO_STOPPED_SPEED
        off = off_road[bi, ri, ti] if off_road is not None else np.zeros(bi.shape, bool)
        # lateral = neither a stopped track, nor from behind, nor on the bumper: at fault only off road
        at_fault[idx] = ~ego_stopped & (track_stopped | (~behind & bumper) | (~behind & ~bumper & off))
    ignored = np.zeros((B, R, boxes.shape[2]), bool)
    first = np.full((B, R), -1)
    for t in range(T):
        h = hit[:, :, t] & ~ignored
        fault = (h & at_fault[:, :, t]).any(-1)
        first = np.where((first < 0) & fault, t, first)
        ignored |= h & ~at_fault[:, :, t]  # once hit without fault, an agent no longer counts
    return np.where(first >= 0, 0.0, 1.0), first


def time_to_collision(poses, speeds, boxes, valid, origin_to_centre, hit=None) -> np.ndarray:
    """TTC-within-bound per proposal (B, R) in {0, 1}, see the module docstring; ``hit``: :func:`overlaps`
    (the zero push), if known."""
    B, R, T, _ = poses.shape
    if hit is None:
        hit = overlaps(poses, boxes, valid, origin_to_centre)
    ignored = np.zeros((B, R, boxes.shape[2]), bool)
    ttc = np.ones((B, R))
    moving = speeds >= TTC_STOPPED_SPEED
    for t in range(T):
        for k in TTC_OFFSETS:
            if t + k >= T:
                continue
            if k == 0:
                h = hit[:, :, t].copy()
            else:
                shift = (speeds[:, :, t] * k * STEP_S)[..., None]
                h = overlaps(poses[:, :, t:t + 1], boxes[:, t + k:t + k + 1], valid[:, t + k:t + k + 1],
                             origin_to_centre, shift)[:, :, 0]  # (B, R, N)
            h &= ~ignored & moving[:, :, t, None]
            bi, ri, ni = np.nonzero(h)
            if bi.size == 0:
                continue
            pose = poses[bi, ri, t]
            with np.errstate(invalid="ignore"):
                ahead = relative_angle(pose[:, :2], pose[:, 2], boxes[bi, t + k, ni, :2].astype(np.float64)) \
                    < math.radians(AHEAD_DEG)
            ttc[bi[ahead], ri[ahead]] = 0.0
            ignored[bi[~ahead], ri[~ahead], ni[~ahead]] = True
    return ttc


# --------------------------------------------------------------------------------------------------------------
# Drivable area


def dense_poses(poses, samples_per_step: int = int(round(STEP_S / DENSE_STEP_S))) -> np.ndarray:
    """Poses (..., n+1, 3) at STEP_S -> (..., n*k+1, 3) at STEP_S / k: linear in x, y and the unwrapped heading."""
    p = np.asarray(poses, np.float64).copy()
    p[..., 2] = np.unwrap(p[..., 2], axis=-1)
    n = p.shape[-2] - 1
    u = np.arange(n * samples_per_step + 1) / samples_per_step
    i = np.minimum(np.floor(u).astype(int), n - 1)
    w = (u - i)[:, None]
    return p[..., i, :] * (1 - w) + p[..., i + 1, :] * w


def on_drivable_area(poses, polygons, origin_to_centre: float) -> np.ndarray:
    """(R, 5T+1) bool at 10 Hz: every footprint corner of one clip's proposals ``poses`` (R, T+1, 3) (current
    pose first), interpolated by :func:`dense_poses`, lies inside its drivable ``polygons`` (shapely, current ego
    frame). DAC is its all() over time; sample 5k is pose k."""
    return drivable.footprints_inside(polygons, dense_poses(poses), front=origin_to_centre + EGO_LENGTH / 2,
                                      rear=EGO_LENGTH / 2 - origin_to_centre, half_width=EGO_WIDTH / 2)


def map_flags(batch: dict) -> np.ndarray:
    """(B,) bool: which clips of a collated batch hold a drivable area (their DAC comes from the map)."""
    maps = batch.get("map")
    B = len(batch.get("meta") or []) or (len(maps) if maps is not None else 0)
    if maps is None:
        return np.zeros(B, bool)
    return np.array([m is not None for m in maps], bool)


# --------------------------------------------------------------------------------------------------------------
# Progress


def progress_along(path_xy, points_xy) -> np.ndarray:
    """Arc length (B, R) of each point's closest point on a polyline.

    Args: path_xy (B, P, 2) polyline vertices; points_xy (B, R, 2). The projection is clamped to the polyline
    (a point past its end gets the full length). NaN where the path is not finite.
    """
    a, b = path_xy[:, :-1], path_xy[:, 1:]  # (B, S, 2)
    seg = b - a
    length = np.linalg.norm(seg, axis=-1)  # (B, S)
    cum = np.concatenate([np.zeros(length.shape[:1] + (1,)), np.cumsum(length, axis=-1)[:, :-1]], axis=-1)
    rel = points_xy[:, :, None] - a[:, None]  # (B, R, S, 2)
    denom = np.maximum(length ** 2, 1e-12)[:, None]
    u = np.clip((rel * seg[:, None]).sum(-1) / denom, 0.0, 1.0)
    u = np.where(length[:, None] > 0, u, 0.0)
    dist = np.linalg.norm(rel - u[..., None] * seg[:, None], axis=-1)
    best = np.argmin(np.where(np.isfinite(dist), dist, np.inf), axis=-1)  # (B, R)
    s = np.take_along_axis(cum[:, None] + u * length[:, None], best[..., None], axis=-1)[..., 0]
    return np.where(np.isfinite(path_xy).all(axis=(1, 2))[:, None], s, np.nan)


# --------------------------------------------------------------------------------------------------------------
# Entry points


def _np(x):
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def clip_inputs(batch: dict) -> dict:
    """The arrays the scorer reads from a collated batch (torch or numpy), as float64/bool numpy."""
    meta = batch.get("meta") or []
    traj = _np(batch["trajectory"]).astype(np.float64)
    B = traj.shape[0]
    ag = batch.get("agents") or {}
    if "boxes" in ag:
        boxes, valid = _np(ag["boxes"]).astype(np.float64), _np(ag["valid"]).astype(bool)
    else:
        boxes, valid = np.zeros((B, traj.shape[1] + 1, 0, 7)), np.zeros((B, traj.shape[1] + 1, 0), bool)
    valid = valid & np.isfinite(boxes).all(-1)
    origin = []
    for b in range(B):
        name = meta[b].get("ego_origin", "rear_axle") if b < len(meta) else "rear_axle"
        origin.append(ORIGIN_TO_CENTRE.get(name, REAR_AXLE_TO_CENTRE))
    maps = batch.get("map") or [None] * B
    polygons = [drivable.polygons_of({k: _np(v) for k, v in m.items()}) if m is not None else None for m in maps]
    return {"trajectory": traj, "boxes": boxes, "valid": valid, "origin_to_centre": np.asarray(origin, np.float64),
            "polygons": polygons}


def with_current_pose(trajectories) -> np.ndarray:
    """(B, R, T, 3) future poses -> (B, R, T+1, 3) with the current pose (0, 0, 0) first."""
    t = np.asarray(trajectories, np.float64)
    return np.concatenate([np.zeros(t.shape[:-2] + (1, 3)), t], axis=-2)


def pdm_subscores(proposals, inputs: dict) -> dict:
    """Numpy core of :func:`score_targets`: proposals (B, R, T, 3) float64 and :func:`clip_inputs`' dict.

    Returns (B, R) float64 arrays ``score``, ``nc``, ``dac``, ``ep``, ``ttc``, ``comfort``, plus ``collision``
    (bool, the ego box overlaps any agent box at any of the T+1 times, fault or not), ``progress`` (metres
    along the expert path) and ``dac_from_map`` (B,) bool (DAC from the clip's map; elsewhere DAC := 1). Where
    the expert trajectory is unknown, ``ep`` and ``score`` are NaN.
    """
    prop = np.asarray(proposals, np.float64)
    B, R, T, _ = prop.shape
    boxes, valid = inputs["boxes"], inputs["valid"]
    if boxes.shape[1] != T + 1:
        raise ValueError(f"proposals have {T} poses but the agent boxes cover {boxes.shape[1]} times "
                         f"(the current one + {boxes.shape[1] - 1})")
    poses = with_current_pose(prop)
    # From the poses alone: clamping the start to the clip's ego status flagged logged expert drives as
    # uncomfortable, because status and waypoint timing disagree by a few per cent (nuScenes keyframes are only
    # about 0.5 s apart), which a 0.5 s spline turns into a jerk spike.
    kin = kinematics(poses)
    speeds = kin["speed"][..., kin["knot"]]  # (B, R, T+1)
    o2c = inputs["origin_to_centre"]
    dac = np.ones((B, R))
    off_road = np.zeros((B, R, T + 1), bool)
    polygons = inputs.get("polygons") or [None] * B
    from_map = np.array([p is not None for p in polygons], bool)
    for b in np.flatnonzero(from_map):
        on = on_drivable_area(poses[b], polygons[b], float(o2c[b]))  # (R, 5T+1)
        dac[b] = on.all(axis=-1)
        off_road[b] = ~on[:, kin["knot"]]
    hit = overlaps(poses, boxes, valid, o2c)  # (B, R, T+1, N)
    nc, _ = no_at_fault_collision(poses, speeds, boxes, valid, o2c, hit, off_road)
    ttc = time_to_collision(poses, speeds, boxes, valid, o2c, hit)
    comf = comfort(kin)
    expert = np.concatenate([np.zeros((B, 1, 2)), inputs["trajectory"][:, :, :2]], axis=1)  # (B, T+1, 2)
    p = np.maximum(progress_along(expert, prop[:, :, -1, :2]), 0.0)
    p_exp = np.linalg.norm(np.diff(expert, axis=1), axis=-1).sum(-1)[:, None]  # its own end's arc length
    m = nc * dac
    mp = m * p
    norm = np.maximum(p_exp, mp)
    with np.errstate(invalid="ignore", divide="ignore"):
        ep = np.where(norm > PROGRESS_DISTANCE_THRESHOLD, mp / norm, np.where(m > 0, 1.0, 0.0))
    ep = np.where(np.isfinite(p_exp) & np.isfinite(p), ep, np.nan)
    wsum = sum(WEIGHTS.values())
    score = m * (WEIGHTS["ep"] * ep + WEIGHTS["ttc"] * ttc + WEIGHTS["comfort"] * comf) / wsum
    collision = hit.any(axis=(-1, -2))
    return {"score": score, "nc": nc, "dac": dac, "ep": ep, "ttc": ttc, "comfort": comf,
            "collision": collision, "progress": p, "dac_from_map": from_map}


def score_targets(proposals, batch: dict) -> dict:
    """PDM-score approximation per proposal: the scoring head's BCE targets.

    Args:
        proposals: (B, R, T, 3) (x, y, heading) in the current ego frame at 0.5 s steps (T = 8), torch or
            numpy; gradients are not kept (targets).
        batch: a collated batch (``gwdata.mix.collate``): ``trajectory`` (B, 8, 3) the expert, ``agents``
            {``boxes`` (B, 9, N, 7), ``valid`` (B, 9, N)}, ``meta[b]["ego_origin"]`` and, optionally, ``map``
            (B packed drivable areas or None).
    Returns:
        dict of (B, R) ``score`` = NC * DAC * (5 EP + 5 TTC + 2 C) / 12 and the sub-scores ``nc``, ``dac``,
        ``ep``, ``ttc``, ``comfort``, in [0, 1]; torch float32 on the proposals' device when the proposals
        are a tensor, else float64 numpy. ``score`` and ``ep`` are NaN for clips without an expert trajectory
        (mask them out of the loss). Which clips' DAC came from their map is :func:`map_flags` of the batch
        (the others keep DAC := 1).
    """
    out = pdm_subscores(_np(proposals).astype(np.float64), clip_inputs(batch))
    out = {k: out[k] for k in ("score",) + SUBSCORES}
    if hasattr(proposals, "detach"):
        import torch

        return {k: torch.as_tensor(v, dtype=torch.float32, device=proposals.device) for k, v in out.items()}
    return out

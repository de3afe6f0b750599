"""Geometry core: rotations, rigid transforms, projection, point maps, pose encoding, SE(2) trajectories.

Conventions (docs/conventions.md):
- ``T_a_b`` is a 4x4 float64 matrix mapping homogeneous points from frame b into frame a (column vectors).
- Cameras use OpenCV axes (x right, y down, z forward); ego frames are FLU (x forward, y left, z up).
- Quaternion orders are always explicit in the function name: ``wxyz`` (nuScenes, nuPlan/OpenScene, DGP read
  by key) or ``xyzw`` (VGGT pose encoding, SciPy).
- Integer pixel coordinates are pixel centres: pixel (0, 0) covers [-0.5, 0.5]^2.
- World maths stays float64; callers cast to float32 only after poses are made relative.

This module knows no dataset and no model.
"""

from __future__ import annotations

import math

import numpy as np

# --------------------------------------------------------------------------------------------------------------
# Quaternions


def quat_wxyz_to_matrix(q) -> np.ndarray:
    """Unit quaternion(s) [w, x, y, z] (..., 4) -> rotation matrices (..., 3, 3), float64.

    The input is normalised first; q and -q give the same matrix.
    """
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(~np.isfinite(n)) or np.any(n < 1e-12):
        raise ValueError("quaternion is zero or not finite")
    w, x, y, z = np.moveaxis(q / n, -1, 0)
    R = np.empty(q.shape[:-1] + (3, 3), dtype=np.float64)
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def matrix_to_quat_wxyz(R) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions [w, x, y, z] (..., 4) with w >= 0.

    Uses the numerically stable branch on the largest diagonal term (Shepperd's method).
    """
    R = np.asarray(R, dtype=np.float64)
    batch = R.shape[:-2]
    M = R.reshape(-1, 3, 3)
    m00, m11, m22 = M[:, 0, 0], M[:, 1, 1], M[:, 2, 2]
    trace = m00 + m11 + m22
    cand = np.stack([trace, m00, m11, m22], axis=-1)
    which = np.argmax(cand, axis=-1)
    q = np.empty((M.shape[0], 4), dtype=np.float64)
    for k in range(4):
        sel = which == k
        if not np.any(sel):
            continue
        m = M[sel]
        if k == 0:
            s = np.sqrt(1.0 + m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]) * 2
            q[sel] = np.stack([0.25 * s, (m[:, 2, 1] - m[:, 1, 2]) / s, (m[:, 0, 2] - m[:, 2, 0]) / s,
                               (m[:, 1, 0] - m[:, 0, 1]) / s], axis=-1)
        elif k == 1:
            s = np.sqrt(1.0 + m[:, 0, 0] - m[:, 1, 1] - m[:, 2, 2]) * 2
            q[sel] = np.stack([(m[:, 2, 1] - m[:, 1, 2]) / s, 0.25 * s, (m[:, 0, 1] + m[:, 1, 0]) / s,
                               (m[:, 0, 2] + m[:, 2, 0]) / s], axis=-1)
        elif k == 2:
            s = np.sqrt(1.0 + m[:, 1, 1] - m[:, 0, 0] - m[:, 2, 2]) * 2
            q[sel] = np.stack([(m[:, 0, 2] - m[:, 2, 0]) / s, (m[:, 0, 1] + m[:, 1, 0]) / s, 0.25 * s,
                               (m[:, 1, 2] + m[:, 2, 1]) / s], axis=-1)
        else:
            s = np.sqrt(1.0 + m[:, 2, 2] - m[:, 0, 0] - m[:, 1, 1]) * 2
            q[sel] = np.stack([(m[:, 1, 0] - m[:, 0, 1]) / s, (m[:, 0, 2] + m[:, 2, 0]) / s,
                               (m[:, 1, 2] + m[:, 2, 1]) / s, 0.25 * s], axis=-1)
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q[q[:, 0] < 0] *= -1
    return q.reshape(batch + (4,))


def quat_xyzw_to_matrix(q) -> np.ndarray:
    """Unit quaternion(s) [x, y, z, w] (..., 4) -> rotation matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=np.float64)
    return quat_wxyz_to_matrix(np.concatenate([q[..., 3:4], q[..., :3]], axis=-1))


def matrix_to_quat_xyzw(R) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions [x, y, z, w] (..., 4) with w >= 0 (VGGT order)."""
    q = matrix_to_quat_wxyz(R)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def rotation_z(yaw) -> np.ndarray:
    """Rotation(s) about +z by ``yaw`` radians (counter-clockwise seen from above), (..., 3, 3)."""
    yaw = np.asarray(yaw, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.zeros(yaw.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1], R[..., 1, 0], R[..., 1, 1], R[..., 2, 2] = c, -s, s, c, 1.0
    return R


# --------------------------------------------------------------------------------------------------------------
# Rigid transforms


def rotation_angle(R) -> np.ndarray:
    """Rotation angle(s) in radians, in [0, pi], of (..., 3, 3) rotation matrices."""
    tr = np.trace(np.asarray(R, np.float64), axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))


def make_se3(R, t) -> np.ndarray:
    """Rotation (..., 3, 3) and translation (..., 3) -> homogeneous T (..., 4, 4), float64."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    batch = np.broadcast_shapes(R.shape[:-2], t.shape[:-1])
    T = np.zeros(batch + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def pose_from_quat_wxyz(q_wxyz, t) -> np.ndarray:
    """T (4, 4) float64 from a [w, x, y, z] quaternion and a translation (3,): the one place sources build poses.

    Raises ValueError when the values are not 4 + 3 finite numbers or the quaternion is (near) zero, so a NaN
    pose becomes a clear error at the source boundary instead of silently emptying depth maps downstream.
    """
    q = np.asarray(q_wxyz, dtype=np.float64).reshape(-1)
    t = np.asarray(t, dtype=np.float64).reshape(-1)
    if q.shape != (4,) or t.shape != (3,):
        raise ValueError(f"a pose needs 4 quaternion and 3 translation values, got {q.size} and {t.size}")
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
        raise ValueError(f"pose is not finite (rotation {q.tolist()}, translation {t.tolist()})")
    return make_se3(quat_wxyz_to_matrix(q), t)


def invert_se3(T) -> np.ndarray:
    """Inverse of rigid transform(s) T (..., 4, 4): inv(T_a_b) = T_b_a, computed as [R^T | -R^T t]."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    Rt = np.swapaxes(R, -1, -2)
    return make_se3(Rt, -np.einsum("...ij,...j->...i", Rt, t))


def transform_points(T, points) -> np.ndarray:
    """Apply T_a_b (4, 4) to points (..., 3) in frame b -> points in frame a, float64."""
    T = np.asarray(T, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 2:  # (3, 3) @ (3, N) is several times faster than (N, 3) @ (3, 3) in numpy
        return (T[:3, :3] @ p.T).T + T[:3, 3]
    return p @ T[:3, :3].T + T[:3, 3]


def is_finite_pose(T) -> bool:
    """True when T is a finite 4x4 rigid transform (orthonormal rotation, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    # np.allclose's own tolerances (atol + rtol |b|, rtol 1e-5) written out: allclose costs ~0.1 ms a call
    return bool(np.all(np.abs(R @ R.T - _EYE3) <= 1e-6 + 1e-5 * _EYE3)
                and np.all(np.abs(T[3] - _LAST_ROW) <= 1e-8 + 1e-5 * _LAST_ROW) and np.linalg.det(R) > 0)


_EYE3 = np.eye(3)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def relative_poses(T_world_cam) -> np.ndarray:
    """Adjacent-frame motion (F, 4, 4): out[t] = T_cam_t_cam_{t-1} = inv(T_world_cam_t) @ T_world_cam_{t-1}.

    out[0] is the identity. It maps points in frame t-1's camera coordinates into frame t's.
    NaN poses propagate to the two relative poses that touch them.
    """
    T = np.asarray(T_world_cam, dtype=np.float64)
    out = np.repeat(np.eye(4)[None], T.shape[0], axis=0)
    if T.shape[0] > 1:
        out[1:] = invert_se3(T[1:]) @ T[:-1]
    return out


# --------------------------------------------------------------------------------------------------------------
# Projection and point maps


class ProjectionCounts:
    """What one projection saw, for depth-quality checks that must not project again.

    ``in_view``: points in front of the camera (z > 0) whose projection falls inside the image; ``kept``: of
    those, the ones inside the depth range (the ones the map is made of, before the z-buffer).
    """

    __slots__ = ("in_view", "kept", "_z", "_inside")

    def __init__(self, in_view: int, kept: int, z=None, inside=None):
        self.in_view, self.kept, self._z, self._inside = int(in_view), int(kept), z, inside

    def median_in_view(self) -> float:
        """Median camera z of the in-view points (NaN when none); computed on demand."""
        if self.in_view == 0:
            return float("nan")
        return float(np.median(self._z[self._inside]))


def project_to_depth(points, K, image_hw, min_depth: float = 1.0, max_depth: float = 150.0,
                     T_cam_points=None) -> np.ndarray:
    """Z-buffered sparse depth map from points (OpenCV camera axes), in one vectorised pass.

    Args:
        points: (N, 3) points in the camera frame, or in frame b when ``T_cam_points`` (T_cam_b) is given.
        K: (3, 3) pinhole intrinsics of the target image.
        image_hw: (H, W) of the target image.
        min_depth, max_depth: valid camera-z range in metres (inclusive).
        T_cam_points: optional (4, 4) T_cam_b; applied in the same pass as K (no (N, 3) intermediate).
    Returns:
        (H, W) float32 depth (camera z) with 0 where no point lands. Each point goes to the pixel whose centre
        is nearest to its projection; where several land on one pixel the nearest (smallest z) wins. Points
        with a non-finite coordinate are dropped.
    """
    return project_to_depth_counted(points, K, image_hw, min_depth, max_depth, T_cam_points)[0]


def project_to_depth_counted(points, K, image_hw, min_depth: float = 1.0, max_depth: float = 150.0,
                             T_cam_points=None):
    """:func:`project_to_depth` and its :class:`ProjectionCounts`, from the same pass: (depth (H, W), counts)."""
    H, W = int(image_hw[0]), int(image_hw[1])
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    depth = np.zeros((H, W), dtype=np.float32)
    P = np.eye(3, 4) if T_cam_points is None else np.asarray(T_cam_points, dtype=np.float64)[:3]
    M = np.asarray(K, dtype=np.float64)[:2] @ P
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite points are dropped below
        uv = M[:, :3] @ p.T  # (2, N): row-wise layout keeps the masks and divisions contiguous
        uv += M[:, 3:]
        z = P[2, :3] @ p.T + P[2, 3]  # camera z
    front = np.flatnonzero(z > 0)  # NaN fails
    if front.size == 0:
        return depth, ProjectionCounts(0, 0)
    z = z[front]
    with np.errstate(invalid="ignore"):  # z = +inf gives NaN pixel coordinates, which fail the image test
        u = np.rint(uv[0, front] / z)
        v = np.rint(uv[1, front] / z)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)  # on floats, before the cast: drops NaN/inf x, y
    keep = inside & (z >= min_depth) & (z <= max_depth)
    counts = ProjectionCounts(np.count_nonzero(inside), np.count_nonzero(keep), z, inside)
    if counts.kept == 0:
        return depth, counts
    pix = (v[keep] * W + u[keep]).astype(np.int64)
    zi = z[keep]
    order = np.lexsort((zi, pix))  # by pixel, then by depth: the first of each pixel run is the nearest
    pix, zi = pix[order], zi[order]
    first = np.ones(pix.shape[0], dtype=bool)
    first[1:] = pix[1:] != pix[:-1]
    depth.reshape(-1)[pix[first]] = zi[first]
    return depth, counts


def unproject_depth(depth, K) -> np.ndarray:
    """Point map (H, W, 3) float32 in camera coordinates from planar depth (H, W), zeros where depth is 0.

    Pixel centres are the integer coordinates: x = (u - cx) z / fx, y = (v - cy) z / fy.
    """
    d = np.asarray(depth, dtype=np.float32)
    H, W = d.shape
    K = np.asarray(K, dtype=np.float64)
    fx, fy, cx, cy, skew = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    v, u = np.mgrid[0:H, 0:W].astype(np.float64)
    y = (v - cy) / fy
    x = (u - cx - skew * y) / fx
    pts = np.empty((H, W, 3), dtype=np.float32)
    pts[..., 0] = x * d
    pts[..., 1] = y * d
    pts[..., 2] = d
    pts[d == 0] = 0
    return pts


def scale_intrinsics(K, sx: float, sy: float) -> np.ndarray:
    """Intrinsics after resizing an image by (sx, sy), pixel-centre convention: c' = s (c + 0.5) - 0.5."""
    K = np.array(K, dtype=np.float64)
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = sx * (K[0, 2] + 0.5) - 0.5
    K[1, 2] = sy * (K[1, 2] + 0.5) - 0.5
    return K


def crop_intrinsics(K, x0: float, y0: float) -> np.ndarray:
    """Intrinsics after cropping an image so that source pixel (x0, y0) becomes pixel (0, 0)."""
    K = np.array(K, dtype=np.float64)
    K[0, 2] -= x0
    K[1, 2] -= y0
    return K


# --------------------------------------------------------------------------------------------------------------
# VGGT 9-D camera encoding: [t (3), q XYZW (4), fov_h, fov_w], [R | t] = camera-from-world (OpenCV).


def extrinsic_to_pose_encoding(T_cam_world, K, image_hw) -> np.ndarray:
    """Encode camera-from-world transforms (..., 4, 4) and intrinsics (..., 3, 3) as VGGT absT_quaR_FoV (..., 9).

    fov_h = 2 atan((H/2) / fy), fov_w = 2 atan((W/2) / fx). The quaternion is XYZW with w >= 0. The encoding
    assumes a centred principal point and zero skew; converters crop about the principal point first.
    """
    T = np.asarray(T_cam_world, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    H, W = float(image_hw[0]), float(image_hw[1])
    q = matrix_to_quat_xyzw(T[..., :3, :3])
    fov_h = 2 * _atan((H / 2) / K[..., 1, 1])
    fov_w = 2 * _atan((W / 2) / K[..., 0, 0])
    return np.concatenate([T[..., :3, 3], q, fov_h[..., None], fov_w[..., None]], axis=-1)


def pose_encoding_to_extrinsic(enc, image_hw):
    """Inverse of :func:`extrinsic_to_pose_encoding`: (..., 9) -> (T_cam_world (..., 4, 4), K (..., 3, 3)).

    The principal point is placed at the exact image centre ((W - 1) / 2, (H - 1) / 2) under the pixel-centre
    convention (VGGT itself uses (W/2, H/2), half a pixel off).
    """
    e = np.asarray(enc, dtype=np.float64)
    H, W = float(image_hw[0]), float(image_hw[1])
    T = make_se3(quat_xyzw_to_matrix(e[..., 3:7]), e[..., :3])
    fy = (H / 2) / np.tan(e[..., 7] / 2)
    fx = (W / 2) / np.tan(e[..., 8] / 2)
    K = np.zeros(e.shape[:-1] + (3, 3))
    K[..., 0, 0], K[..., 1, 1] = fx, fy
    K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = (W - 1) / 2, (H - 1) / 2, 1.0
    return T, K


# --------------------------------------------------------------------------------------------------------------
# SE(2) trajectories (NAVSIM convention) and ego motion


# numpy's SIMD sin/cos/arctan2 loops can round the same input differently depending on an array's memory
# alignment, which broke byte-identical reruns at the 1e-16 level; headings and FoVs (a handful per clip) go
# through libm's scalar functions instead.
_atan2 = np.vectorize(math.atan2, otypes=[np.float64])
_atan = np.vectorize(math.atan, otypes=[np.float64])


def wrap_angle(a):
    """Wrap angles to (-pi, pi] (exact modular arithmetic: no trigonometric round trip)."""
    a = np.asarray(a, dtype=np.float64)
    w = np.pi - np.mod(np.pi - a, 2 * np.pi)
    return np.where(w <= -np.pi, w + 2 * np.pi, w)


HEADING_CONVENTIONS = ("zyx", "pyquaternion")


def yaw_of(T_world_ego, convention: str = "zyx") -> np.ndarray:
    """Heading of transforms (..., 4, 4).

    ``zyx``: atan2(R10, R00), the ZYX Euler yaw (the forward axis projected onto the ground plane).
    ``pyquaternion``: atan2(-R01, R00) = pyquaternion's ``yaw_pitch_roll[0]``, i.e. atan2(2(wz - xy),
    1 - 2(y^2 + z^2)), the yaw of R = Rx Ry Rz. NAVSIM computes headings this way, so NAVSIM-parity
    trajectories use it. Both agree for rotations about z alone and differ by ~1e-4 rad at 1 degree of tilt.
    """
    T = np.asarray(T_world_ego, dtype=np.float64)
    if convention == "zyx":
        return _atan2(T[..., 1, 0], T[..., 0, 0])
    if convention == "pyquaternion":
        return _atan2(-T[..., 0, 1], T[..., 0, 0])
    raise ValueError(f"unknown heading convention {convention!r}; known: {HEADING_CONVENTIONS}")


def se2_from_poses(T_world_ego, convention: str = "zyx") -> np.ndarray:
    """Global 2-D poses (..., 3) = (x, y, yaw) of ego transforms (..., 4, 4)."""
    T = np.asarray(T_world_ego, dtype=np.float64)
    return np.stack([T[..., 0, 3], T[..., 1, 3], yaw_of(T, convention)], axis=-1)


def se2_relative(poses, origin) -> np.ndarray:
    """Express global SE(2) poses (N, 3) in the frame of ``origin`` (3,), heading wrapped to (-pi, pi]."""
    p = np.asarray(poses, dtype=np.float64)
    x0, y0, th0 = (float(v) for v in origin)
    dx, dy = p[:, 0] - x0, p[:, 1] - y0
    c, s = math.cos(th0), math.sin(th0)
    return np.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(p[:, 2] - th0)], axis=-1)


def trajectory_from_poses(T_world_ego_future, T_world_ego_current, convention: str = "zyx") -> np.ndarray:
    """Future ego poses (P, 4, 4) -> (P, 3) (x, y, heading) in the current ego frame (NAVSIM convention)."""
    return se2_relative(se2_from_poses(T_world_ego_future, convention),
                        se2_from_poses(T_world_ego_current, convention))


COMMAND_NAMES = ("left", "straight", "right", "unknown")


def driving_command_from_trajectory(trajectory, lateral_threshold: float = 2.0,
                                    lookahead: float = 20.0) -> np.ndarray:
    """One-hot driving command [left, straight, right, unknown] from a future trajectory (P, 3).

    Rule (documented in docs/conventions.md): walk the trajectory until it has travelled ``lookahead`` metres of
    path (or to its end); the lateral offset y of that point in the current ego frame decides: y >= +threshold
    is left, y <= -threshold is right, else straight. This mirrors NAVSIM's route rule (centreline 20 m ahead,
    +-2 m) with the driven path standing in for the route. A trajectory that is missing or not finite gives
    ``unknown``.
    """
    out = np.zeros(4, dtype=np.float32)
    traj = None if trajectory is None else np.asarray(trajectory, dtype=np.float64)
    if traj is None or traj.size == 0 or not np.all(np.isfinite(traj)):
        out[3] = 1
        return out
    xy = np.concatenate([[[0.0, 0.0]], traj[:, :2]], axis=0)
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    idx = int(np.searchsorted(arc, lookahead))
    y = xy[min(idx, len(xy) - 1), 1]
    out[0 if y >= lateral_threshold else 2 if y <= -lateral_threshold else 1] = 1
    return out


MAX_GAP_STEPS = 1.5  # a finite difference never spans an interval longer than this many stream steps


def ego_motion_from_poses(times_s, T_world_ego, i: int, max_gap_s=None) -> dict:
    """Velocity, acceleration and yaw rate at frame ``i`` by finite differences of ego poses.

    Args:
        times_s: (N,) strictly increasing timestamps in seconds.
        T_world_ego: (N, 4, 4) float64 ego poses.
        i: frame at which to evaluate.
        max_gap_s: longest interval a difference may span; None = MAX_GAP_STEPS x the median interval (the
            stream's step). A longer interval is a gap (dropped frames, a missing pose): no stencil crosses it.
    Returns:
        dict with vx, vy, ax, ay (m/s, m/s^2, in frame i's ego axes) and yaw_rate (rad/s). Uses central
        differences where both neighbours exist within the gap limit, one-sided otherwise; NaN (unknown) when
        no 2-point (velocity, yaw rate) or 3-point (acceleration) stencil without a gap touches frame i.
    """
    t = np.asarray(times_s, dtype=np.float64)
    T = np.asarray(T_world_ego, dtype=np.float64)
    n = len(t)
    nan = float("nan")
    out = dict(vx=nan, vy=nan, ax=nan, ay=nan, yaw_rate=nan)
    if n < 2:
        return out
    if max_gap_s is None:
        max_gap_s = MAX_GAP_STEPS * float(np.median(np.diff(t)))
    ok = np.diff(t) <= max_gap_s * (1 + 1e-9)  # ok[k]: the interval from frame k to k + 1 is no gap
    R_i_T = T[i, :3, :3].T
    pos = T[:, :3, 3]
    yaw = np.unwrap(yaw_of(T))
    before, after = i > 0 and ok[i - 1], i < n - 1 and ok[i]
    if before or after:
        a, b = (i - 1 if before else i), (i + 1 if after else i)
        v_world = (pos[b] - pos[a]) / (t[b] - t[a])
        v = R_i_T @ v_world
        out["vx"], out["vy"] = float(v[0]), float(v[1])
        out["yaw_rate"] = float((yaw[b] - yaw[a]) / (t[b] - t[a]))
    # centre of a three-point stencil holding frame i: i itself, else the next, else the previous frame
    c = next((c for c in (i, i + 1, i - 1) if 1 <= c <= n - 2 and ok[c - 1] and ok[c]), None)
    if c is not None:
        t0, t1, t2 = t[c - 1], t[c], t[c + 1]
        p0, p1, p2 = pos[c - 1], pos[c], pos[c + 1]
        acc_world = 2 * ((p2 - p1) / (t2 - t1) - (p1 - p0) / (t1 - t0)) / (t2 - t0)
        acc = R_i_T @ acc_world
        out["ax"], out["ay"] = float(acc[0]), float(acc[1])
    return out

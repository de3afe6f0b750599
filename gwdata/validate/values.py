"""Level 3, values: depth range and density against the depth kind, plausible intrinsics, pose_enc against
rel_pose, timestamps at the step, vehicle limits, and upright cameras at a plausible height.

Depth is checked once per stored frame (:func:`check_depth`), the rest once per clip (:func:`check_clips`).
"""

from __future__ import annotations

import numpy as np

from .. import geometry
from .batch import add_max_pairs, by_layout, masked_max, stacked
from .findings import FAIL, status_of


def check_depth(item: str, depth, th, checks: dict, hist=None, sparse=None):
    """Density and range of one available depth map (H, W) float32 metres, 0 = unknown (``sparse``: its
    :class:`~gwdata.validate.sparse.SparseDepth` where already found)."""
    if sparse is not None:
        z = sparse.z
        density = z.size / max(depth.size, 1)
    else:
        valid = depth > 0
        density = float(valid.mean())
        z = depth[valid]
    lo, hi = th.depth_density_min, th.depth_density_max
    st = FAIL if (density < lo or density > hi) else status_of(density, lo, "min", th.near_threshold)
    checks["values.depth_density"].add(item, st, density, f"{density:.2%} of pixels hold depth (kind needs "
                                                          f">= {lo:.1%})")
    if not z.size:
        checks["values.depth_range"].add(item, FAIL, 0.0, "no valid depth")
        return
    zmin = float(z.min())
    if z.size > 20000:  # a regular subsample: the median and the histogram do not need every pixel
        z = z[:: z.size // 10000]
    if hist is not None:
        hist.add(z)
    med = float(np.median(z))
    ratio = min(med / th.depth_median_min_m, th.depth_median_max_m / med)
    st = status_of(ratio, 1.0, "min", th.near_threshold)
    if zmin < th.depth_min_m:
        st = FAIL
    checks["values.depth_range"].add(item, st, ratio, f"median depth {med:.3g} m, min {zmin:.3g} m (kind: median "
                                                      f"in [{th.depth_median_min_m}, {th.depth_median_max_m}] m, "
                                                      f"min >= {th.depth_min_m} m)")


def check_clips(clips: list, th, checks: dict):
    """Intrinsics, pose_enc against rel_pose, timestamps, vehicle limits and camera mounting of each clip (decoded
    small fields that passed the schema checks), vectorised over the clips of each layout: numpy's per-call cost,
    not the arithmetic, is what a clip's handful of frames costs."""
    for group in by_layout(clips):
        _check_group(group, th, checks)


def _check_group(clips: list, th, checks: dict):
    meta = [c["meta"] for c in clips]
    keys = [m["key"] for m in meta]
    H, W = meta[0]["image_hw"]
    F = meta[0]["n_obs"] + meta[0]["n_fut"]
    K = stacked(clips, "intrinsics", np.float64)          # (C, F, 3, 3)
    enc = stacked(clips, "pose_enc", np.float64)          # (C, F, 9)
    rel = stacked(clips, "rel_pose")                      # (C, F, 4, 4)
    Tc = stacked(clips, "T_cur_ego")
    Tec = stacked(clips, "T_ego_cam")
    t = np.array([m["timestamps_us"] for m in meta], dtype=np.float64) * 1e-6   # (C, F)
    step = np.array([float(m["step_s"]) for m in meta])

    # intrinsics
    m = th.principal_point_margin_px
    cx, cy, fx, fy = K[..., 0, 2], K[..., 1, 2], K[..., 0, 0], K[..., 1, 1]
    outside = ((cx < -m) | (cx > W - 1 + m) | (cy < -m) | (cy > H - 1 + m)).any(1)
    nonpos = ((fx <= 0) | (fy <= 0)).any(1)
    with np.errstate(divide="ignore", invalid="ignore"):
        aspect = np.abs(fy / fx - 1)
        fov_w = np.degrees(2 * np.arctan(W / 2 / fx))
        ok = np.isfinite(enc).all(axis=2)                  # (C, F)
        fh = (H / 2) / np.tan(enc[..., 7] / 2)
        fw = (W / 2) / np.tan(enc[..., 8] / 2)
        off = np.maximum(np.abs(fh / fy - 1), np.abs(fw / fx - 1))
    positive = ((fx > 0) & (fy > 0)).all(1)  # (NaN focal lengths are neither)
    mismatch = np.where(ok.any(1) & positive, masked_max(off, ok, 0.0), 0.0)
    for c, key in enumerate(keys):
        bad = []
        if outside[c]:
            bad.append(f"principal point outside the {W}x{H} image")
        if nonpos[c]:
            bad.append("focal length not positive")
        else:
            if np.any(aspect[c] > th.aspect_tolerance):
                bad.append(f"fy/fx = {float(np.max(aspect[c])) + 1:.3f}")
            if np.any((fov_w[c] < th.fov_w_min_deg) | (fov_w[c] > th.fov_w_max_deg)):
                bad.append(f"horizontal FoV {float(fov_w[c].min()):.1f} deg outside [{th.fov_w_min_deg}, "
                           f"{th.fov_w_max_deg}]")
        mm = float(mismatch[c])
        st = FAIL if bad else status_of(mm, th.fov_vs_focal_rel, "max", th.near_threshold)
        checks["values.intrinsics"].add(key, st, mm, "; ".join(bad) or f"pose_enc FoV off the focal length by "
                                                                       f"{mm:.1e} (rel)")

    # pose_enc decodes back to rel_pose (its translation is stored as is; its rotation as an XYZW quaternion)
    q = enc[..., 3:7]
    decodable = ok & (np.linalg.norm(np.where(ok[..., None], q, 0), axis=2) > 1e-12)
    dt = np.full(ok.shape, np.inf)
    dr = np.full(ok.shape, np.inf)
    if decodable.any():
        R = geometry.quat_xyzw_to_matrix(q[decodable])
        dt[decodable] = np.abs(enc[..., :3][decodable] - rel[..., :3, 3][decodable]).max(1)
        dr[decodable] = geometry.rotation_angle(np.swapaxes(R, 1, 2) @ rel[..., :3, :3][decodable])
    dt, dr = masked_max(dt, ok, 0.0), masked_max(dr, ok, 0.0)
    add_max_pairs(checks["values.pose_enc"], keys, np.flatnonzero(ok.any(1)), dt, th.pose_enc_translation_m, dr,
                  th.pose_enc_rotation_rad, th.near_threshold,
                  lambda c: f"decoded pose_enc off rel_pose by {dt[c]:.2e} m, {dr[c]:.2e} rad")

    # timestamps at the declared step
    if F > 1:
        dts = np.diff(t, axis=1)
        dev = np.abs(dts - step[:, None]).max(1) / step
        for c, key in enumerate(keys):
            st = FAIL if np.any(dts[c] <= 0) else status_of(float(dev[c]), th.step_tolerance, "max",
                                                             th.near_threshold)
            checks["values.timestamps"].add(key, st, float(dev[c]), f"frame spacing {dts[c].min():.3f}.."
                                                                    f"{dts[c].max():.3f} s at a {step[c]} s step")

    # vehicle limits from the poses (finite differences at the clip step, between consecutive frames with a
    # pose) and from ego_status
    good = np.isfinite(Tc).all(axis=(2, 3))
    n_good = good.sum(1)
    order = np.argsort(~good, axis=1, kind="stable")       # each clip's posed frames first, in frame order
    P = np.take_along_axis(Tc, order[..., None, None], 1)
    tt = np.take_along_axis(t, order, 1)
    pair = np.arange(F - 1)[None] < (n_good - 1)[:, None]   # (C, F-1): both ends posed
    p = P[..., :3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        dt_ = np.diff(tt, axis=1)
        v = np.linalg.norm(np.diff(p, axis=1), axis=2) / dt_
        yaw = geometry.yaw_of(P)
        dd = np.diff(yaw, axis=1)
        dyaw = np.where(np.abs(dd) < np.pi, dd, geometry.wrap_angle(dd))  # np.unwrap's steps
        yr = np.abs(dyaw) / dt_
        Rrel = np.swapaxes(P[:, :-1, :3, :3], 2, 3) @ P[:, 1:, :3, :3]
        # tilt change: rotation between adjacent frames once its yaw part is removed
        tilt = geometry.rotation_angle(np.swapaxes(geometry.rotation_z(np.where(pair, dyaw, 0)), 2, 3) @
                                       np.where(pair[..., None, None], Rrel, np.eye(3)))
        vv = np.diff(p, axis=1) / dt_[..., None]
        acc = np.linalg.norm(np.diff(vv, axis=1), axis=2) / (0.5 * (tt[:, 2:] - tt[:, :-2]))
    triple = np.arange(F - 2)[None] < (n_good - 2)[:, None]
    pose_figures = [("speed", masked_max(v, pair), th.speed_max), ("yaw rate", masked_max(yr, pair), th.yaw_rate_max),
                    ("tilt change", masked_max(tilt, pair), th.tilt_step_max_rad),
                    ("acceleration", masked_max(acc, triple), th.accel_max)]
    es, ev = stacked(clips, "ego_status", np.float64), stacked(clips, "ego_status_valid")
    for c, key in enumerate(keys):
        shares = []
        if n_good[c] >= 2:
            shares += [(float(val[c]) / lim, name, float(val[c]), lim) for name, val, lim in pose_figures
                       if name != "acceleration" or n_good[c] >= 3]
        for i, name, lim in ((0, "ego_status vx", th.speed_max), (2, "ego_status ax", th.accel_max),
                             (5, "ego_status yaw_rate", th.yaw_rate_max)):
            if ev[c, i]:
                shares.append((abs(es[c, i]) / lim, name, float(es[c, i]), lim))
        if shares:
            nan = [x for x in shares if np.isnan(x[0])]
            if nan:  # a figure that cannot be computed (repeated timestamps, NaN) is the worst: a fail
                share, worst = nan[0][0], "{1} {2:.3g} (limit {3:.3g})".format(*nan[0])
            else:
                share = max(x[0] for x in shares)
                worst = max(f"{name} {val:.3g} (limit {lim:.3g})" for s, name, val, lim in shares if s == share)
            checks["values.vehicle_limits"].add(key, status_of(share, 1.0, "max", th.near_threshold), share, worst)

    # camera mounting: upright, plausible height above the ego origin
    down = Tec[..., :3, 1]  # the camera's y axis (image down) in ego coordinates
    tilt_deg = np.degrees(np.arccos(np.clip(-down[..., 2], -1, 1))).max(1)
    height = Tec[..., 2, 3]
    for c, key in enumerate(keys):
        st = status_of(float(tilt_deg[c]), th.camera_down_max_deg, "max", th.near_threshold)
        reason = f"camera y axis {tilt_deg[c]:.1f} deg off ego -z"
        if np.any((height[c] < th.camera_height_min_m) | (height[c] > th.camera_height_max_m)):
            st = FAIL
            reason += f"; camera {float(height[c].min()):.2f} m above the ego origin"
        checks["values.camera_mounting"].add(key, st, float(tilt_deg[c]), reason)

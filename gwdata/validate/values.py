"""Level 3, values: depth range and density against the depth kind, plausible intrinsics, pose_enc against
rel_pose, timestamps at the step, vehicle limits, and upright cameras at a plausible height.

Depth is checked once per stored frame (:func:`check_depth`), the rest once per clip (:func:`check_clip`).
"""

from __future__ import annotations

import numpy as np

from .. import geometry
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


def check_clip(clip: dict, th, checks: dict):
    meta = clip["meta"]
    key = meta["key"]
    H, W = meta["image_hw"]
    F = meta["n_obs"] + meta["n_fut"]
    K = clip["intrinsics"].astype(np.float64)
    enc = clip["pose_enc"].astype(np.float64)

    # intrinsics
    bad = []
    m = th.principal_point_margin_px
    cx, cy, fx, fy = K[:, 0, 2], K[:, 1, 2], K[:, 0, 0], K[:, 1, 1]
    if np.any((cx < -m) | (cx > W - 1 + m) | (cy < -m) | (cy > H - 1 + m)):
        bad.append(f"principal point outside the {W}x{H} image")
    if np.any(fx <= 0) or np.any(fy <= 0):
        bad.append("focal length not positive")
    else:
        if np.any(np.abs(fy / fx - 1) > th.aspect_tolerance):
            bad.append(f"fy/fx = {float(np.max(np.abs(fy / fx - 1))) + 1:.3f}")
        fov_w = np.degrees(2 * np.arctan(W / 2 / fx))
        if np.any((fov_w < th.fov_w_min_deg) | (fov_w > th.fov_w_max_deg)):
            bad.append(f"horizontal FoV {float(fov_w.min()):.1f} deg outside [{th.fov_w_min_deg}, "
                       f"{th.fov_w_max_deg}]")
    ok = np.isfinite(enc).all(axis=1)
    mismatch = 0.0
    if ok.any() and np.all(fx > 0) and np.all(fy > 0):
        fh = (H / 2) / np.tan(enc[ok, 7] / 2)
        fw = (W / 2) / np.tan(enc[ok, 8] / 2)
        mismatch = float(max(np.abs(fh / fy[ok] - 1).max(), np.abs(fw / fx[ok] - 1).max()))
    st = FAIL if bad else status_of(mismatch, th.fov_vs_focal_rel, "max", th.near_threshold)
    checks["values.intrinsics"].add(key, st, mismatch, "; ".join(bad) or f"pose_enc FoV off the focal length by "
                                                                        f"{mismatch:.1e} (rel)")

    # pose_enc decodes back to rel_pose
    rel = clip["rel_pose"]
    if ok.any():
        T, _ = geometry.pose_encoding_to_extrinsic(enc[ok], (H, W))
        dt = float(np.abs(T[:, :3, 3] - rel[ok, :3, 3]).max())
        dr = float(geometry.rotation_angle(np.swapaxes(T[:, :3, :3], 1, 2) @ rel[ok, :3, :3]).max())
        st = status_of(dt, th.pose_enc_translation_m, "max", th.near_threshold)
        if dr > th.pose_enc_rotation_rad:
            st = FAIL
        checks["values.pose_enc"].add(key, st, dt, f"decoded pose_enc off rel_pose by {dt:.2e} m, {dr:.2e} rad")

    # timestamps at the declared step
    t = np.asarray(meta["timestamps_us"], dtype=np.float64) * 1e-6
    step = float(meta["step_s"])
    if F > 1:
        dts = np.diff(t)
        dev = float(np.abs(dts - step).max() / step)
        st = FAIL if np.any(dts <= 0) else status_of(dev, th.step_tolerance, "max", th.near_threshold)
        checks["values.timestamps"].add(key, st, dev, f"frame spacing {dts.min():.3f}..{dts.max():.3f} s at a "
                                                      f"{step} s step")

    # vehicle limits from the poses (finite differences at the clip step) and from ego_status
    Tc = clip["T_cur_ego"]
    good = np.isfinite(Tc).all(axis=(1, 2))
    shares, worst = [], ""
    idx = np.flatnonzero(good)
    if idx.size >= 2:
        p = Tc[idx, :3, 3]
        tt = t[idx]
        dt_ = np.diff(tt)
        v = np.linalg.norm(np.diff(p, axis=0), axis=1) / dt_
        yaw = np.unwrap(geometry.yaw_of(Tc[idx]))
        yr = np.abs(np.diff(yaw)) / dt_
        Rrel = np.swapaxes(Tc[idx[:-1], :3, :3], 1, 2) @ Tc[idx[1:], :3, :3]
        # tilt change: rotation between adjacent frames once its yaw part is removed
        dyaw = np.diff(yaw)
        tilt = geometry.rotation_angle(np.swapaxes(geometry.rotation_z(dyaw), 1, 2) @ Rrel)
        cand = [("speed", v.max(), th.speed_max), ("yaw rate", yr.max(), th.yaw_rate_max),
                ("tilt change", tilt.max(), th.tilt_step_max_rad)]
        if idx.size >= 3:
            vv = np.diff(p, axis=0) / dt_[:, None]
            acc = np.linalg.norm(np.diff(vv, axis=0), axis=1) / (0.5 * (tt[2:] - tt[:-2]))
            cand.append(("acceleration", acc.max(), th.accel_max))
        for name, val, lim in cand:
            shares.append((float(val) / lim, f"{name} {float(val):.3g} (limit {lim:.3g})"))
    es, ev = clip["ego_status"].astype(np.float64), clip["ego_status_valid"]
    for i, name, lim in ((0, "ego_status vx", th.speed_max), (2, "ego_status ax", th.accel_max),
                         (5, "ego_status yaw_rate", th.yaw_rate_max)):
        if ev[i]:
            shares.append((abs(es[i]) / lim, f"{name} {es[i]:.3g} (limit {lim:.3g})"))
    if shares:
        share, worst = max(shares)
        checks["values.vehicle_limits"].add(key, status_of(share, 1.0, "max", th.near_threshold), share, worst)

    # camera mounting: upright, plausible height above the ego origin
    Tec = clip["T_ego_cam"]
    down = Tec[:, :3, 1]  # the camera's y axis (image down) in ego coordinates
    tilt_deg = float(np.degrees(np.arccos(np.clip(-down[:, 2], -1, 1))).max())
    height = Tec[:, 2, 3]
    st = status_of(tilt_deg, th.camera_down_max_deg, "max", th.near_threshold)
    reason = f"camera y axis {tilt_deg:.1f} deg off ego -z"
    if np.any((height < th.camera_height_min_m) | (height > th.camera_height_max_m)):
        st = FAIL
        reason += f"; camera {float(height.min()):.2f} m above the ego origin"
    checks["values.camera_mounting"].add(key, st, tilt_deg, reason)

"""Level 4, chain consistency of one clip's poses (no images or depth needed):

- ``rel_pose`` against the chain ``inv(T_ego_cam_t) inv(T_cur_ego_t) T_cur_ego_t-1 T_ego_cam_t-1``;
- the trajectory against ``T_cur_ego`` of the future frames where they coincide (steps that are multiples of
  the trajectory's 0.5 s);
- ego_status velocity against central differences of the ego positions around the current frame;
- heading against the direction of travel: between adjacent frames a and b, the chord in frame a's ego axes
  must point along the mean heading, up to the slip of an ego origin ahead of the rear axle, atan(l kappa),
  with one lever arm l fitted per clip (0 for rear-axle origins, ~1.4 m for a box-centre origin). For a
  circular arc this is exact; a chord pointing backwards is reverse driving (a warning); a steep chord means
  the ego z axis is not up.
"""

from __future__ import annotations

import numpy as np

from .. import geometry
from .findings import FAIL, PASS, WARN, status_of

TRAJECTORY_STEP_S = 0.5


def check_clip(clip: dict, th, checks: dict):
    meta = clip["meta"]
    key = meta["key"]
    n_obs, n_fut = meta["n_obs"], meta["n_fut"]
    F, c = n_obs + n_fut, n_obs - 1
    Tc, Tec, rel = clip["T_cur_ego"], clip["T_ego_cam"], clip["rel_pose"]
    ok = np.isfinite(Tc).all(axis=(1, 2))
    t = np.asarray(meta["timestamps_us"], dtype=np.float64) * 1e-6

    # rel_pose against the chain of calibrations and ego poses
    pairs = [i for i in range(1, F) if ok[i] and ok[i - 1] and np.isfinite(rel[i]).all()]
    if pairs:
        i = np.array(pairs)
        want = geometry.invert_se3(Tec[i]) @ geometry.invert_se3(Tc[i]) @ Tc[i - 1] @ Tec[i - 1]
        dt = float(np.abs(want[:, :3, 3] - rel[i, :3, 3]).max())
        dr = float(geometry.rotation_angle(np.swapaxes(want[:, :3, :3], 1, 2) @ rel[i, :3, :3]).max())
        st = status_of(dt, th.chain_translation_m, "max", th.near_threshold)
        if dr > th.chain_rotation_rad:
            st = FAIL
        checks["geometry.chain_rel_pose"].add(key, st, dt, f"rel_pose off the pose chain by {dt:.3g} m, "
                                                           f"{np.degrees(dr):.3g} deg")

    # trajectory against the future frames' poses
    m = meta["step_s"] / TRAJECTORY_STEP_S
    if meta["available"]["trajectory"] and n_fut and abs(m - round(m)) < 1e-6 and round(m) >= 1:
        m = int(round(m))
        traj = clip["trajectory"].astype(np.float64)
        k = np.arange(1, n_fut + 1)
        j = k * m - 1
        k, j = k[j < len(traj)], j[j < len(traj)]
        k, j = k[ok[c + k]], j[ok[c + k]]
        T = Tc[c + k]
        dp = np.hypot(T[:, 0, 3] - traj[j, 0], T[:, 1, 3] - traj[j, 1])
        dh = np.min([np.abs(geometry.wrap_angle(geometry.yaw_of(T, conv) - traj[j, 2]))
                     for conv in geometry.HEADING_CONVENTIONS], axis=0) if k.size else dp
        if dp.size:
            e, h = float(dp.max()), float(dh.max())
            st = status_of(e, th.trajectory_position_m, "max", th.near_threshold)
            if h > th.trajectory_heading_rad:
                st = FAIL
            checks["geometry.chain_trajectory"].add(key, st, e, f"trajectory off T_cur_ego by {e:.3g} m, "
                                                                f"{np.degrees(h):.3g} deg")

    # ego_status velocity against central differences of the positions
    valid = clip["ego_status_valid"]
    if valid[0] and valid[1] and ok[c]:
        a, b = (c - 1 if c >= 1 and ok[c - 1] else c), (c + 1 if c + 1 < F and ok[c + 1] else c)
        if b > a:
            v_pose = (Tc[b, :2, 3] - Tc[a, :2, 3]) / (t[b] - t[a])
            v_stat = clip["ego_status"][:2].astype(np.float64)
            err = float(np.linalg.norm(v_pose - v_stat))
            tol = th.velocity_abs + th.velocity_rel * float(np.linalg.norm(v_stat))
            share = err / tol
            checks["geometry.chain_velocity"].add(
                key, status_of(share, 1.0, "max", th.near_threshold), share,
                f"ego_status velocity ({v_stat[0]:.2f}, {v_stat[1]:.2f}) vs poses ({v_pose[0]:.2f}, "
                f"{v_pose[1]:.2f}) m/s")

    # heading against the direction of travel
    errs, kappas, reasons = [], [], []
    status = PASS
    a = np.flatnonzero(ok[:-1] & ok[1:])
    Ra = Tc[a, :3, :3]
    RaT = np.swapaxes(Ra, 1, 2)
    d = np.einsum("nij,nj->ni", RaT, Tc[a + 1, :3, 3] - Tc[a, :3, 3])  # chord in frame a's ego axes
    chord = np.hypot(d[:, 0], d[:, 1])
    dpsi = geometry.yaw_of(geometry.make_se3(RaT @ Tc[a + 1, :3, :3], np.zeros(3)))
    err_all = geometry.wrap_angle(np.arctan2(d[:, 1], d[:, 0]) - dpsi / 2)
    for n in np.flatnonzero(chord >= th.heading_min_chord_m):
        L, err, climb = float(chord[n]), float(err_all[n]), abs(float(d[n, 2]))
        if climb / L > th.slope_max:
            status = FAIL
            reasons.append(f"frames {a[n]}->{a[n] + 1}: chord climbs {climb / L:.0%} in the ego frame (z not up?)")
        if abs(err) > np.pi / 2:
            if status == PASS:
                status = WARN
            reasons.append(f"frames {a[n]}->{a[n] + 1}: travel is backwards ({np.degrees(err):.0f} deg): "
                           "reversing, or a flipped heading")
            continue
        errs.append(err)
        kappas.append(float(dpsi[n]) / L)
    if errs:
        e, k = np.array(errs), np.array(kappas)
        den = float(np.sum(k * k))
        lever = float(np.sum(np.tan(e) * k) / den) if den > 1e-8 else 0.0
        if abs(lever) > th.lever_arm_max_m:
            status = FAIL
            reasons.append(f"heading-vs-travel fits an implausible lever arm of {lever:.1f} m")
            lever = float(np.clip(lever, -th.lever_arm_max_m, th.lever_arm_max_m))
        resid = float(np.abs(geometry.wrap_angle(e - np.arctan(lever * k))).max())
        st = status_of(resid, th.heading_residual_rad, "max", th.near_threshold)
        if status == FAIL or st == FAIL:
            status = FAIL
        elif st == WARN:
            status = WARN
        reasons.insert(0, f"heading off the direction of travel by {np.degrees(resid):.2f} deg "
                          f"(lever arm {lever:.2f} m)")
        checks["geometry.chain_heading"].add(key, status, resid, "; ".join(reasons))
    elif reasons:
        checks["geometry.chain_heading"].add(key, status, None, "; ".join(reasons))

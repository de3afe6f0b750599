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

from .. import clip as clipfmt
from .. import geometry
from .batch import add_max_pairs, by_layout, masked_max, stacked
from .findings import FAIL, PASS, WARN, status_of


def check_clips(clips: list, th, checks: dict):
    """The chain checks of each clip (decoded small fields that passed the schema checks), vectorised over the
    clips of each layout."""
    for group in by_layout(clips):
        _check_group(group, th, checks)


def _check_group(clips: list, th, checks: dict):
    meta = [c["meta"] for c in clips]
    keys = [m["key"] for m in meta]
    n_obs, n_fut = meta[0]["n_obs"], meta[0]["n_fut"]
    F, c = n_obs + n_fut, n_obs - 1
    Tc, Tec, rel = stacked(clips, "T_cur_ego"), stacked(clips, "T_ego_cam"), stacked(clips, "rel_pose")
    ok = np.isfinite(Tc).all(axis=(2, 3))                                  # (C, F)
    t = np.array([m["timestamps_us"] for m in meta], dtype=np.float64) * 1e-6

    # rel_pose against the chain of calibrations and ego poses
    pair = ok[:, 1:] & ok[:, :-1] & np.isfinite(rel[:, 1:]).all(axis=(2, 3))   # (C, F-1): transitions into 1..F-1
    if pair.any():
        with np.errstate(invalid="ignore"):
            want = geometry.invert_se3(Tec[:, 1:]) @ geometry.invert_se3(Tc[:, 1:]) @ Tc[:, :-1] @ Tec[:, :-1]
            dt = masked_max(np.abs(want[..., :3, 3] - rel[:, 1:, :3, 3]).max(-1), pair)
            dr = masked_max(geometry.rotation_angle(np.swapaxes(want[..., :3, :3], -1, -2) @ rel[:, 1:, :3, :3]),
                            pair)
        add_max_pairs(checks["geometry.chain_rel_pose"], keys, np.flatnonzero(pair.any(1)), dt,
                      th.chain_translation_m, dr, th.chain_rotation_rad, th.near_threshold,
                      lambda k: f"rel_pose off the pose chain by {dt[k]:.3g} m, {np.degrees(dr[k]):.3g} deg")

    # trajectory against the future frames' poses
    m = meta[0]["step_s"] / clipfmt.TRAJECTORY_STEP_S
    has = np.array([bool(x["available"]["trajectory"]) for x in meta])
    if has.any() and n_fut and abs(m - round(m)) < 1e-6 and round(m) >= 1:
        m = int(round(m))
        traj = stacked(clips, "trajectory", np.float64)                   # (C, P, 3)
        k = np.arange(1, n_fut + 1)
        j = k * m - 1
        k, j = k[j < traj.shape[1]], j[j < traj.shape[1]]
        T = Tc[:, c + k]                                                   # (C, K, 4, 4)
        use = ok[:, c + k] & has[:, None]
        with np.errstate(invalid="ignore"):
            dp = np.hypot(T[..., 0, 3] - traj[:, j, 0], T[..., 1, 3] - traj[:, j, 1])
            dh = np.min([np.abs(geometry.wrap_angle(geometry.yaw_of(T, conv) - traj[:, j, 2]))
                         for conv in geometry.HEADING_CONVENTIONS], axis=0)
        e, h = masked_max(dp, use), masked_max(dh, use)
        add_max_pairs(checks["geometry.chain_trajectory"], keys, np.flatnonzero(use.any(1)), e,
                      th.trajectory_position_m, h, th.trajectory_heading_rad, th.near_threshold,
                      lambda n: f"trajectory off T_cur_ego by {e[n]:.3g} m, {np.degrees(h[n]):.3g} deg")

    # ego_status velocity against central differences of the positions
    es, valid = stacked(clips, "ego_status", np.float64), stacked(clips, "ego_status_valid")
    for n in np.flatnonzero(valid[:, 0] & valid[:, 1] & ok[:, c]):
        a, b = (c - 1 if c >= 1 and ok[n, c - 1] else c), (c + 1 if c + 1 < F and ok[n, c + 1] else c)
        if b > a:
            v_pose = (Tc[n, b, :2, 3] - Tc[n, a, :2, 3]) / (t[n, b] - t[n, a])
            v_stat = es[n, :2]
            err = float(np.linalg.norm(v_pose - v_stat))
            tol = th.velocity_abs + th.velocity_rel * float(np.linalg.norm(v_stat))
            share = err / tol
            checks["geometry.chain_velocity"].add(
                keys[n], status_of(share, 1.0, "max", th.near_threshold), share,
                f"ego_status velocity ({v_stat[0]:.2f}, {v_stat[1]:.2f}) vs poses ({v_pose[0]:.2f}, "
                f"{v_pose[1]:.2f}) m/s")

    # heading against the direction of travel, over the chords between adjacent posed frames a -> a + 1
    posed = ok[:, :-1] & ok[:, 1:]
    with np.errstate(invalid="ignore", divide="ignore"):
        RaT = np.swapaxes(Tc[:, :-1, :3, :3], -1, -2)
        d = np.einsum("cnij,cnj->cni", RaT, Tc[:, 1:, :3, 3] - Tc[:, :-1, :3, 3])  # chord in frame a's ego axes
        chord = np.hypot(d[..., 0], d[..., 1])
        dpsi = geometry.yaw_of(geometry.make_se3(RaT @ Tc[:, 1:, :3, :3], np.zeros(3)))
        err = geometry.wrap_angle(np.arctan2(d[..., 1], d[..., 0]) - dpsi / 2)
        used = posed & (chord >= th.heading_min_chord_m)
        climbs = used & (np.abs(d[..., 2]) / chord > th.slope_max)
        backwards = used & (np.abs(err) > np.pi / 2)
        fit = used & ~backwards
        kappa = np.where(fit, dpsi / np.where(fit, chord, 1.0), 0.0)
        e = np.where(fit, err, 0.0)
        den = np.sum(kappa * kappa, axis=1)
        lever = np.where(den > 1e-8, np.sum(np.tan(e) * kappa, axis=1) / np.where(den > 1e-8, den, 1.0), 0.0)
    for n, key in enumerate(keys):
        status, reasons = PASS, []
        for a in np.flatnonzero(climbs[n] | backwards[n]):  # each flagged chord in frame order
            L = float(chord[n, a])
            if climbs[n, a]:
                status = FAIL
                reasons.append(f"frames {a}->{a + 1}: chord climbs {abs(float(d[n, a, 2])) / L:.0%} in the ego "
                               "frame (z not up?)")
            if backwards[n, a]:
                if status == PASS:
                    status = WARN
                reasons.append(f"frames {a}->{a + 1}: travel is backwards ({np.degrees(err[n, a]):.0f} deg): "
                               "reversing, or a flipped heading")
        if fit[n].any():
            lv = float(lever[n])
            if abs(lv) > th.lever_arm_max_m:
                status = FAIL
                reasons.append(f"heading-vs-travel fits an implausible lever arm of {lv:.1f} m")
                lv = float(np.clip(lv, -th.lever_arm_max_m, th.lever_arm_max_m))
            resid = float(np.abs(geometry.wrap_angle(err[n, fit[n]] - np.arctan(lv * kappa[n, fit[n]]))).max())
            st = status_of(resid, th.heading_residual_rad, "max", th.near_threshold)
            if status == FAIL or st == FAIL:
                status = FAIL
            elif st == WARN:
                status = WARN
            reasons.insert(0, f"heading off the direction of travel by {np.degrees(resid):.2f} deg "
                              f"(lever arm {lv:.2f} m)")
            checks["geometry.chain_heading"].add(key, status, resid, "; ".join(reasons))
        elif reasons:
            checks["geometry.chain_heading"].add(key, status, None, "; ".join(reasons))

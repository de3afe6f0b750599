"""Level 2, schema: keys, dtypes and shapes of the clip format; availability flags against the data; no NaN or
inf where data is marked available; rotation blocks orthonormal with det +1.

Per clip: the layout first, one clip at a time (:func:`check_layout`: a broken one stops every later check), then
the rest over many clips at once (:func:`check_clips`); per stored frame (:func:`check_frame`, once per frame
however many clips share it).
"""

from __future__ import annotations

import numpy as np

from .. import clip as clipfmt
from .batch import by_layout, stacked
from .findings import FAIL, PASS, WARN
from .thresholds import DEPTH_KINDS

SCHEMA_VERSIONS = (clipfmt.SCHEMA_VERSION,)
META_KEYS = ("schema_version", "source", "split", "scene", "camera", "key", "current_token", "frame_tokens",
             "timestamps_us", "n_obs", "n_fut", "step_s", "image_hw", "ego_origin", "depth_kind", "converter",
             "options_hash", "available")
AVAILABLE_KEYS = ("image", "depth", "pose", "trajectory", "ego_status", "agents")


def _layout(F: int, n_agents: int) -> dict:
    """{field: (dtype kind, shape)} of the small arrays of a clip with F frames and n_agents agents."""
    P = clipfmt.TRAJECTORY_POSES
    return {"intrinsics": (np.float32, (F, 3, 3)), "T_ego_cam": (np.float64, (F, 4, 4)),
            "rel_pose": (np.float64, (F, 4, 4)), "pose_enc": (np.float32, (F, 9)),
            "T_cur_ego": (np.float64, (F, 4, 4)), "trajectory": (np.float32, (P, 3)),
            "ego_status": (np.float32, (10,)), "ego_status_valid": (np.bool_, (10,)),
            "agents.boxes": (np.float32, (P + 1, n_agents, 7)), "agents.valid": (np.bool_, (P + 1, n_agents))}


def meta_problems(meta) -> list:
    """One-line problems of a clip meta (missing keys, wrong types, list lengths against F)."""
    if not isinstance(meta, dict):
        return ["meta is not a JSON object"]
    out = [f"meta lacks {k!r}" for k in META_KEYS if k not in meta]
    if out:
        return out
    if meta["schema_version"] not in SCHEMA_VERSIONS:
        out.append(f"unknown schema_version {meta['schema_version']!r}")
    n_obs, n_fut = meta["n_obs"], meta["n_fut"]
    if not (isinstance(n_obs, int) and isinstance(n_fut, int) and n_obs >= 1 and n_fut >= 0):
        return out + [f"n_obs/n_fut not valid counts ({n_obs!r}, {n_fut!r})"]
    F = n_obs + n_fut
    hw = meta["image_hw"]
    if not (isinstance(hw, list) and len(hw) == 2 and all(isinstance(x, int) and x > 0 for x in hw)):
        out.append(f"image_hw {hw!r} is not [H, W]")
    if meta["depth_kind"] not in DEPTH_KINDS:
        out.append(f"depth_kind {meta['depth_kind']!r} not in {DEPTH_KINDS}")
    for k in ("frame_tokens", "timestamps_us"):
        if not isinstance(meta[k], list) or len(meta[k]) != F:
            out.append(f"meta.{k} does not hold {F} entries")
    av = meta["available"]
    if not isinstance(av, dict) or any(k not in av for k in AVAILABLE_KEYS):
        return out + ["meta.available lacks some of " + ", ".join(AVAILABLE_KEYS)]
    for k in ("image", "depth", "pose"):
        if not isinstance(av[k], list) or len(av[k]) != F:
            out.append(f"meta.available.{k} does not hold {F} flags")
    if not (isinstance(meta["step_s"], (int, float)) and meta["step_s"] > 0):
        out.append(f"step_s {meta['step_s']!r} is not a positive number")
    return out


def _rot_devs(T) -> np.ndarray:
    """Deviation from rigid of each transform (..., 4, 4): the largest of |R R^T - I|, |det R - 1|, |last row - e4|."""
    R = T[..., :3, :3]
    orth = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(axis=(-2, -1))
    a, b, c = R[..., 0, :], R[..., 1, :], R[..., 2, :]  # det by the triple product: np.linalg.det is a LAPACK call
    det = (a[..., 0] * (b[..., 1] * c[..., 2] - b[..., 2] * c[..., 1]) - a[..., 1] * (b[..., 0] * c[..., 2] -
           b[..., 2] * c[..., 0]) + a[..., 2] * (b[..., 0] * c[..., 1] - b[..., 1] * c[..., 0]))
    row = np.abs(T[..., 3, :] - np.array([0, 0, 0, 1.0])).max(axis=-1)
    return np.maximum(np.maximum(orth, np.abs(det - 1)), row)


def check_layout(clip: dict, checks: dict) -> bool:
    """Keys, types, dtypes and shapes of one clip's meta and small arrays; returns False when the layout is too
    broken for any further check to run on it."""
    meta = clip["meta"]
    key = str(meta.get("key", "?")) if isinstance(meta, dict) else "?"
    problems = meta_problems(meta)
    if problems:
        checks["schema.layout"].add(key, FAIL, reason="; ".join(problems[:3]))
        return False
    F = meta["n_obs"] + meta["n_fut"]
    agents = clip.get("agents") or {}
    n = int(np.asarray(agents.get("track_ids", np.zeros(0))).shape[0])
    arrays = dict(clip)
    arrays["agents.boxes"] = agents.get("boxes")
    arrays["agents.valid"] = agents.get("valid")
    for name, (dtype, shape) in _layout(F, n).items():
        a = arrays.get(name)
        if a is None or not isinstance(a, np.ndarray) or a.dtype != dtype or a.shape != shape:
            got = "missing" if a is None else f"{getattr(a, 'dtype', type(a).__name__)} {getattr(a, 'shape', '')}"
            problems.append(f"{name}: {got}, expected {np.dtype(dtype).name} {shape}")
    cats = np.asarray(agents.get("categories", np.zeros(0, str)))
    if cats.shape != (n,) or not set(cats.tolist()) <= set(clipfmt.AGENT_CATEGORIES):
        problems.append("agents.categories: wrong length or unknown categories")
    if problems:
        checks["schema.layout"].add(key, FAIL, reason="; ".join(problems[:3]))
        return False
    checks["schema.layout"].add(key, PASS)
    return True


def check_clips(clips: list, checks: dict, th):
    """No NaN or inf where data is marked available, availability flags against the data, and rigid rotation
    blocks, for clips that passed :func:`check_layout`, vectorised over the clips of each layout."""
    for group in by_layout(clips):
        _check_group(group, checks, th)


def _check_group(clips: list, checks: dict, th):
    meta = [c["meta"] for c in clips]
    c = meta[0]["n_obs"] - 1
    av = [m["available"] for m in meta]
    pose = np.array([a["pose"] for a in av], bool)                      # (C, F)
    rel_ok = np.ones_like(pose)
    rel_ok[:, 1:] = pose[:, 1:] & pose[:, :-1]
    cur_ok = pose & pose[:, c:c + 1]
    rel, enc, Tc = stacked(clips, "rel_pose"), stacked(clips, "pose_enc"), stacked(clips, "T_cur_ego")
    Tec = stacked(clips, "T_ego_cam")
    finite_rel = np.isfinite(rel).all(axis=(2, 3))
    finite_enc = np.isfinite(enc).all(axis=2)
    finite_cur = np.isfinite(Tc).all(axis=(2, 3))
    finite_K = np.isfinite(stacked(clips, "intrinsics")).all(axis=(1, 2, 3))
    finite_Tec = np.isfinite(Tec).all(axis=(1, 2, 3))
    traj = stacked(clips, "trajectory")
    finite_traj, nan_traj = np.isfinite(traj).all(axis=(1, 2)), np.isnan(traj).all(axis=(1, 2))
    es, valid = stacked(clips, "ego_status"), stacked(clips, "ego_status_valid")
    finite_es = np.isfinite(es)
    bad_rel = rel_ok & ~finite_rel
    bad_pose = (bad_rel | (rel_ok & ~finite_enc)).any(1)
    bad_cur = cur_ok & ~finite_cur
    with np.errstate(invalid="ignore"):
        dev = np.maximum(_rot_devs(Tec).max(1), np.maximum(np.where(rel_ok & finite_rel, _rot_devs(rel), 0).max(1),
                                                           np.where(cur_ok & finite_cur, _rot_devs(Tc), 0).max(1)))
    q = enc[..., 3:7].astype(np.float64)
    qdev = np.where(finite_enc, np.abs(np.linalg.norm(np.where(finite_enc[..., None], q, 1), axis=2) - 1), 0).max(1)
    neg_w = (finite_enc & (q[..., 3] < 0)).any(1)
    for n, clip in enumerate(clips):
        key, a = meta[n]["key"], av[n]
        agents = clip["agents"]
        n_agents = int(np.asarray(agents["track_ids"]).shape[0])
        bad = []
        if bad_pose[n]:
            bad.append(f"rel_pose/pose_enc not finite at available frames {np.flatnonzero(bad_rel[n]).tolist()}")
        if bad_cur[n].any():
            bad.append(f"T_cur_ego not finite at available frames {np.flatnonzero(bad_cur[n]).tolist()}")
        for name, fin in (("intrinsics", finite_K), ("T_ego_cam", finite_Tec)):
            if not fin[n]:
                bad.append(f"{name} not finite")
        if a["trajectory"] and not finite_traj[n]:
            bad.append("trajectory marked available but not finite")
        if not finite_es[n][valid[n]].all():
            bad.append("ego_status not finite where ego_status_valid")
        if n_agents and not np.isfinite(agents["boxes"][agents["valid"]]).all():
            bad.append("agent boxes not finite where valid")
        checks["schema.finite"].add(key, FAIL if bad else PASS, reason="; ".join(bad))

        flags = []
        if np.any(~rel_ok[n, 1:] & finite_rel[n, 1:]):
            flags.append("rel_pose finite where a pose is flagged unavailable")
        if bool(a["trajectory"]) == bool(nan_traj[n]):
            flags.append("available.trajectory disagrees with the trajectory's NaNs")
        if not np.array_equal(valid[n], finite_es[n]):
            flags.append("ego_status_valid disagrees with the NaNs of ego_status")
        if bool(a["ego_status"]) != bool(finite_es[n, 0]):
            flags.append("available.ego_status disagrees with ego_status[0]")
        if not a["agents"] and n_agents:
            flags.append("agents flagged unavailable but boxes are stored")
        missing = [f"{k}{np.flatnonzero(~np.asarray(a[k], bool)).tolist()}" for k in ("image", "depth", "pose")
                   if not all(a[k])]
        if flags:
            checks["schema.availability"].add(key, FAIL, reason="; ".join(flags))
        elif missing:
            checks["schema.availability"].add(key, WARN, reason="flagged unavailable: " + ", ".join(missing))
        else:
            checks["schema.availability"].add(key, PASS)

        st = FAIL if dev[n] > th.rotation_orthonormal or qdev[n] > th.pose_enc_quat_norm or neg_w[n] else PASS
        reason = f"max deviation {dev[n]:.2e}, quaternion norm off by {qdev[n]:.1e}" + (", w < 0" if neg_w[n] else "")
        checks["schema.rotations"].add(key, st, float(dev[n]), reason if st == FAIL else "")


def check_frame(item: str, image, depth, image_available: bool, depth_available: bool, hw, checks: dict):
    """Schema of one stored frame: dtypes and shapes, zeros where unavailable, finite non-negative depth.

    ``image``: the decoded (H, W, 3) uint8 image, or its grey decode (H, W) (the checks need no colour; a JPEG
    decodes to the same size in either, and the loader's colour decode gives 3 channels whatever was stored)."""
    H, W = hw
    bad = []
    if image is not None:
        want = (H, W) if image.ndim == 2 else (H, W, 3)
        if image.dtype != np.uint8 or image.shape != want:
            bad.append(f"image {image.dtype} {image.shape}, expected uint8 {want}")
        elif not image_available and image.any():
            bad.append("image flagged unavailable but not zero")
    if depth is not None:
        if depth.dtype != np.float32 or depth.shape != (H, W):
            bad.append(f"depth {depth.dtype} {depth.shape}, expected float32 {(H, W)}")
        elif not depth_available and depth.any():
            bad.append("depth flagged unavailable but not zero")
        elif not np.isfinite(depth).all() or (depth < 0).any():
            bad.append("depth holds NaN, inf or negative values")
    checks["schema.layout"].add(item, FAIL if bad else PASS, reason="; ".join(bad))
    return not bad

"""Write clips (and, given a predictor, a model's predictions for them) into a Rerun recording.

The entity layout and the pixel convention are in :mod:`gwdata.view.entities`. Everything stays in float64 until
it is handed to Rerun; images are the stored JPEG bytes and depth the stored 16-bit values (``meter`` = 256 units
per metre), so the recording costs about what the shards do and nothing is re-encoded.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .. import clip as clipfmt
from ..geometry import invert_se3
from . import entities as ent
from . import require_rerun
from .clips import read_view_clip

APPLICATION_ID = "gwdata_view"
TOP_PROPOSALS = 5
_CATEGORY_ID = {c: k for k, c in enumerate(clipfmt.AGENT_CATEGORIES)}
_TRUTH, _MODEL = [40, 200, 80], [230, 90, 40]  # colours: ground truth green, prediction orange


def _set_frame_time(rec, meta: dict, t: int) -> None:
    rec.set_time("frame", sequence=int(t))
    rec.set_time("time", timestamp=np.datetime64(int(meta["timestamps_us"][t]), "us"))


def _known(T) -> bool:
    return bool(np.isfinite(T).all())


def _log_camera(rr, rec, path: str, T_cur_cam, K, hw) -> None:
    H, W = (int(v) for v in hw)
    rec.log(path, rr.Transform3D(translation=T_cur_cam[:3, 3], mat3x3=T_cur_cam[:3, :3]))
    rec.log(path, rr.Pinhole(image_from_camera=ent.rerun_intrinsics(K), resolution=[W, H],
                             camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=1.0))


def _warn(rr, rec, root: str, text: str) -> None:
    rec.log(f"{root}/availability", rr.TextLog(text, level="WARN"))


def log_clip(rr, rec, vc) -> None:
    """One clip's ground truth under ``/clips/<key>`` (see :mod:`gwdata.view.entities`)."""
    c = vc.clip
    meta = c["meta"]
    key, av = meta["key"], meta["available"]
    root = ent.clip_root(key)
    F, n_obs = len(meta["frame_tokens"]), int(meta["n_obs"])
    rec.log(root, rr.ViewCoordinates.FLU, static=True)
    rec.log(f"{root}/info", rr.TextDocument(
        f"source {meta['source']} · scene {meta['scene']} · camera {meta['camera']} · {meta['image_hw'][1]}x"
        f"{meta['image_hw'][0]} · {meta['n_obs']} observed + {meta['n_fut']} future frames every {meta['step_s']} s "
        f"· current frame {n_obs - 1} · ego origin {meta['ego_origin']} · depth {meta['depth_kind']}"), static=True)
    T_cur_cam = c["T_cur_ego"] @ c["T_ego_cam"]
    for t in range(F):
        _set_frame_time(rec, meta, t)
        pose_ok = bool(av["pose"][t]) and _known(T_cur_cam[t])
        missing = [n for n in ("image", "depth") if not av[n][t]] + ([] if pose_ok else ["pose"])
        if missing:
            _warn(rr, rec, root, f"frame {t}: {', '.join(missing)} unavailable"
                  + ("" if pose_ok else " (frame not placed)"))
        if not pose_ok:
            continue
        path = ent.frame_path(key, t)
        _log_camera(rr, rec, path, T_cur_cam[t], c["intrinsics"][t], meta["image_hw"])
        if av["image"][t] and t in vc.jpegs:
            rec.log(f"{path}/image", rr.EncodedImage(contents=vc.jpegs[t], media_type="image/jpeg"))
        if av["depth"][t] and t in vc.depth_raw:
            rec.log(f"{path}/depth", rr.DepthImage(vc.depth_raw[t], meter=clipfmt.DEPTH_SCALE))
    _set_frame_time(rec, meta, n_obs - 1)
    pos = c["T_cur_ego"][:, :3, 3]
    pos = pos[np.isfinite(pos).all(axis=1)]
    if len(pos) >= 2:
        rec.log(f"{root}/truth/ego_path", rr.LineStrips3D([pos], colors=[[120, 120, 255]], labels=["ego path"]))
    centre, size = ent.ego_footprint(meta["ego_origin"])
    rec.log(f"{root}/truth/ego", rr.Boxes3D(centers=[centre], sizes=[size], labels=["ego"],
                                            colors=[[120, 120, 255]]))
    _log_trajectory(rr, rec, root, "truth", c["trajectory"], av["trajectory"])
    _log_agents(rr, rec, root, c["agents"], av["agents"])
    names = clipfmt.EGO_STATUS_NAMES
    unknown = [n for n, ok in zip(names, c["ego_status_valid"]) if not ok]
    for n, v, ok in zip(names, c["ego_status"], c["ego_status_valid"]):
        if ok:
            rec.log(f"{root}/truth/ego_status/{n}", rr.Scalars(float(v)))
    if not av["ego_status"]:
        _warn(rr, rec, root, "ego status unavailable")
    elif unknown:
        _warn(rr, rec, root, f"ego status: {', '.join(unknown)} unknown")


def _trajectory_points(traj) -> np.ndarray:
    """(T, 3) (x, y, heading) -> (T + 1, 3) points on the ground plane z = 0 of the current ego frame, from the
    ego origin."""
    traj = np.asarray(traj, np.float64)
    return np.concatenate([np.zeros((1, 3)), np.c_[traj[:, :2], np.zeros(len(traj))]], axis=0)


def _log_trajectory(rr, rec, root: str, kind: str, traj, available: bool) -> None:
    if not available or not np.isfinite(traj).all():
        _warn(rr, rec, root, "future trajectory unavailable")
        return
    colour = _TRUTH if kind == "truth" else _MODEL
    pts = _trajectory_points(traj)
    rec.log(f"{root}/{kind}/trajectory", rr.LineStrips3D([pts], colors=[colour], labels=[f"{kind} trajectory"]))
    heading = np.asarray(traj, np.float64)[:, 2]
    rec.log(f"{root}/{kind}/trajectory/poses", rr.Arrows3D(
        origins=pts[1:], vectors=np.c_[np.cos(heading), np.sin(heading), np.zeros(len(heading))], colors=[colour]))


def _log_agents(rr, rec, root: str, agents: dict, available: bool) -> None:
    if not available:
        _warn(rr, rec, root, "agent boxes unavailable")
        return
    boxes, valid = np.asarray(agents["boxes"], np.float64), np.asarray(agents["valid"], bool)
    cats = [str(s) for s in agents["categories"]]
    ids = [str(s) for s in agents["track_ids"]]
    now = np.flatnonzero(valid[0]) if boxes.shape[1] else np.zeros(0, int)
    b = boxes[0, now]
    rec.log(f"{root}/truth/agents", rr.Boxes3D(
        centers=b[:, :3], sizes=b[:, 3:6], quaternions=ent.yaw_quaternion_xyzw(b[:, 6]),
        labels=[f"{cats[j]} {ids[j]}" for j in now], class_ids=[_CATEGORY_ID.get(cats[j], 3) for j in now]))
    strips = [boxes[valid[:, j], j, :3] for j in range(boxes.shape[1]) if valid[:, j].sum() >= 2]
    if strips:
        rec.log(f"{root}/truth/agent_tracks", rr.LineStrips3D(strips, colors=[[200, 200, 60]]))


def chain_poses(T_cur_cam0, rel_pose) -> np.ndarray:
    """Predicted relative motions (S, 4, 4) T_cam_t <- cam_{t-1}, anchored at frame 0's true pose T_cur_cam0 ->
    (S, 4, 4) predicted T_cur_cam_t = T_cur_cam_{t-1} inv(rel_t)."""
    out = np.empty((len(rel_pose), 4, 4))
    out[0] = T_cur_cam0
    for t in range(1, len(rel_pose)):
        out[t] = out[t - 1] @ invert_se3(np.asarray(rel_pose[t], np.float64))
    return out


def log_prediction(rr, rec, vc, pred: dict) -> None:
    """A predictor's output for one clip under ``/clips/<key>/model`` (see :mod:`gwdata.view.predictor`)."""
    c = vc.clip
    meta = c["meta"]
    key, root = meta["key"], ent.clip_root(meta["key"])
    n_obs = int(meta["n_obs"])
    T_cur_cam = c["T_cur_ego"] @ c["T_ego_cam"]
    S = int(pred["frames"])
    if _known(T_cur_cam[0]) and "rel_pose" in pred:
        T_pred = chain_poses(T_cur_cam[0], pred["rel_pose"])
        for t in range(S):
            if not _known(T_pred[t]):
                continue
            _set_frame_time(rec, meta, t)
            path = ent.frame_path(key, t, "model")
            _log_camera(rr, rec, path, T_pred[t], c["intrinsics"][t], meta["image_hw"])
            rec.log(f"{path}/depth", rr.DepthImage(np.asarray(pred["depth"][t], np.float32), meter=1.0))
            if "points" in pred:
                pts = f"{root}/model/points/{t}"
                rec.log(pts, rr.Transform3D(translation=T_pred[t][:3, 3], mat3x3=T_pred[t][:3, :3]))
                rec.log(pts, rr.Points3D(np.asarray(pred["points"][t], np.float32).reshape(-1, 3),
                                         colors=[_MODEL], radii=[-1.5]))
    else:
        _set_frame_time(rec, meta, 0)
        _warn(rr, rec, root, "model camera poses not placed: frame 0's true pose is unknown")
    for k, depth in enumerate(pred.get("future_depth", ())):
        t = n_obs + k
        if t >= len(T_cur_cam) or not _known(T_cur_cam[t]):
            continue
        _set_frame_time(rec, meta, t)
        path = ent.future_path(key, k)
        _log_camera(rr, rec, path, T_cur_cam[t], c["intrinsics"][t], meta["image_hw"])
        rec.log(f"{path}/depth", rr.DepthImage(np.asarray(depth, np.float32), meter=1.0))
    if "trajectories" in pred:
        _set_frame_time(rec, meta, n_obs - 1)
        props, scores = np.asarray(pred["trajectories"], np.float64), np.asarray(pred["scores"], np.float64)
        order = np.argsort(-scores, kind="stable")
        _log_trajectory(rr, rec, root, "model", props[order[0]], True)
        top = order[:TOP_PROPOSALS]
        rec.log(f"{root}/model/proposals", rr.LineStrips3D(
            [_trajectory_points(props[r]) for r in top], labels=[f"p={scores[r]:.2f}" for r in top],
            colors=[[255, 190, 120]]))
        rec.log(f"{root}/model/plan_score", rr.Scalars(float(scores[order[0]])))


def blueprint(keys: list):
    """One 3-D view per clip (each clip's subtree in its own space), as tabs; the eye starts behind and above
    the ego, looking ahead along its x axis (FLU)."""
    import rerun.blueprint as rrb

    eye = rrb.EyeControls3D(position=[-14.0, -9.0, 11.0], look_target=[18.0, 0.0, 0.0], eye_up=[0.0, 0.0, 1.0])
    views = [rrb.Spatial3DView(origin=ent.clip_root(k), name=k, eye_controls=eye) for k in keys]
    return rrb.Blueprint(rrb.Tabs(*views) if len(views) > 1 else views[0], collapse_panels=True)


def write_recording(sources: list, out, predictor=None, batch_size: int = 4, progress=None) -> dict:
    """Log the chosen clips of ``sources`` (and ``predictor``'s outputs) into the ``.rrd`` file ``out``.

    Written to a temporary file beside ``out`` and renamed when complete. Returns {"clips": n, "bytes": size}.
    ``progress``: optional callable(n) called after each clip.
    """
    rr = require_rerun()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.{os.getpid()}.tmp")
    keys = [s.dataset.keys[i] for s in sources for i in s.indices]
    # a fresh recording id per file: the viewer merges recordings that share one
    rec = rr.RecordingStream(APPLICATION_ID)
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    n = 0
    try:
        rec.save(str(tmp), default_blueprint=blueprint(keys) if keys else None)
        for s in sources:
            for b0 in range(0, len(s.indices), batch_size):
                chunk = [read_view_clip(s, i) for i in s.indices[b0:b0 + batch_size]]
                preds = predictor.predict([s.dataset[vc.index] for vc in chunk]) if predictor else [None] * len(chunk)
                for vc, pred in zip(chunk, preds):
                    log_clip(rr, rec, vc)
                    if pred is not None:
                        log_prediction(rr, rec, vc, pred)
                    n += 1
                    if progress:
                        progress(1)
        rec.flush()
        rec.disconnect()
        os.replace(tmp, out)
    finally:
        if tmp.exists():
            tmp.unlink()
    return {"clips": n, "bytes": out.stat().st_size}

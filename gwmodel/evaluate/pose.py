"""Camera pose metrics: ATE and RPE after Sim(3) Umeyama alignment of chained relative poses.

Clips store, and the model predicts, adjacent-frame motion ``T_cam_t<-cam_{t-1}`` (VGGT 9-D encoding, decoded
with :func:`gwdata.geometry.pose_encoding_to_extrinsic`). Chaining gives every frame's pose in the first camera's
frame, ``T_cam0_camt = inv(rel_1) ... inv(rel_t)`` (OpenCV axes, camera-to-"world" with world = camera 0).

Per clip (the protocol of CUT3R/StreamVGGT's pose evaluation through evo): the predicted camera centres are
aligned to the ground truth by the Sim(3) Umeyama fit (scale corrected), the alignment is applied to the whole
predicted poses, and

- ATE = RMSE of the aligned camera centres (metres);
- RPE translation = RMSE over consecutive frame pairs of the translation of ``inv(Q_i^-1 Q_i+1) P_i^-1 P_i+1``
  (metres), RPE rotation = RMSE of its rotation angle (degrees), P the aligned prediction and Q the truth.

Clip values are averaged over clips (each sequence counts once, as CUT3R averages sequences).
"""

from __future__ import annotations

import numpy as np

from gwdata import geometry


def umeyama(src, dst, with_scale: bool = True) -> tuple:
    """Similarity (s, R, t) minimising sum ||dst_i - (s R src_i + t)||^2 (Umeyama 1991).

    Args: src, dst (N, 3) float64 corresponding points. Returns s (float), R (3, 3) with det +1, t (3,).
    When the source points coincide the best scale is 0 (everything maps to the target centroid).
    """
    src, dst = np.asarray(src, np.float64), np.asarray(dst, np.float64)
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    var_s = (xs ** 2).sum() / len(src)
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_s) if (with_scale and var_s > 1e-18) else (0.0 if with_scale else 1.0)
    t = mu_d - s * R @ mu_s
    return s, R, t


def chain_relative(rel) -> np.ndarray:
    """Relative motions (F, 4, 4) ``T_cam_t<-cam_{t-1}`` -> poses (F, 4, 4) ``T_cam0<-cam_t`` (frame 0 = I;
    rel[0] is ignored)."""
    rel = np.asarray(rel, np.float64)
    out = np.empty_like(rel)
    out[0] = np.eye(4)
    for t in range(1, len(rel)):
        out[t] = out[t - 1] @ geometry.invert_se3(rel[t])
    return out


def decode_relative(pose_enc, image_hw) -> np.ndarray:
    """VGGT 9-D encodings (F, 9) of relative motions -> (F, 4, 4) ``T_cam_t<-cam_{t-1}``."""
    with np.errstate(divide="ignore", invalid="ignore"):  # a predicted FoV of 0 only breaks K, unused here
        T, _ = geometry.pose_encoding_to_extrinsic(np.asarray(pose_enc, np.float64), image_hw)
    return T


def rotation_angle_deg(R) -> np.ndarray:
    """Rotation angle(s) of (..., 3, 3) matrices in degrees, as atan2(sin, cos): arccos of the trace alone loses
    half the digits near 0."""
    R = np.asarray(R, np.float64)
    c = (np.trace(R, axis1=-2, axis2=-1) - 1.0) / 2.0
    axis = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    return np.degrees(np.arctan2(np.linalg.norm(axis, axis=-1) / 2.0, c))


def trajectory_errors(pred_c2w, gt_c2w) -> dict:
    """ATE and RPE (translation m, rotation deg) of one sequence of camera-to-world poses (F, 4, 4) each,
    after the Sim(3) alignment of the predicted centres to the true ones (see the module docstring)."""
    P, Q = np.asarray(pred_c2w, np.float64), np.asarray(gt_c2w, np.float64)
    s, R, t = umeyama(P[:, :3, 3], Q[:, :3, 3])
    A = P.copy()
    A[:, :3, :3] = R @ P[:, :3, :3]
    A[:, :3, 3] = s * P[:, :3, 3] @ R.T + t
    ate = float(np.sqrt(np.mean(np.sum((A[:, :3, 3] - Q[:, :3, 3]) ** 2, axis=-1))))
    rel_p = geometry.invert_se3(A[:-1]) @ A[1:]
    rel_q = geometry.invert_se3(Q[:-1]) @ Q[1:]
    E = geometry.invert_se3(rel_q) @ rel_p
    return {"ate": ate, "rpe_trans": float(np.sqrt(np.mean(np.sum(E[:, :3, 3] ** 2, axis=-1)))),
            "rpe_rot_deg": float(np.sqrt(np.mean(rotation_angle_deg(E[:, :3, :3]) ** 2))), "scale": s}


class PosePool:
    """Mean over sequences of :func:`trajectory_errors` under named keys."""

    FIELDS = ("ate", "rpe_trans", "rpe_rot_deg")

    def __init__(self):
        self.sums = {}
        self.counts = {}

    def add(self, key: str, pred_rel, gt_rel) -> bool:
        """One clip's predicted and true relative motions (F, 4, 4); skipped (False) when the truth has an
        unknown (non-finite) pose or fewer than 3 frames."""
        gt_rel = np.asarray(gt_rel, np.float64)
        pred_rel = np.asarray(pred_rel, np.float64)
        if len(gt_rel) < 3 or not np.isfinite(gt_rel[1:]).all() or not np.isfinite(pred_rel[1:]).all():
            return False
        e = trajectory_errors(chain_relative(pred_rel), chain_relative(gt_rel))
        acc = self.sums.setdefault(key, dict.fromkeys(self.FIELDS, 0.0))
        for k in self.FIELDS:
            acc[k] += e[k]
        self.counts[key] = self.counts.get(key, 0) + 1
        return True

    def result(self) -> dict:
        return {key: {**{k: v / self.counts[key] for k, v in acc.items()}, "sequences": self.counts[key]}
                for key, acc in self.sums.items()}

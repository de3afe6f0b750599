"""GeoWorldAD losses: L = L_traj + L_score + L_recon + L_wm, with L_recon = L_camera + L_depth + L_pmap.

Every term takes the model's output dict and a collated batch (gwdata.mix.collate) and returns a scalar that is
part of the graph even when nothing is valid (an exact 0 built from the predictions). Masks:
- a clip with ``meta.mix_padding`` contributes nothing;
- a frame counts for camera / depth / points only where ``meta.available`` marks it (pose resp. depth);
- a depth pixel is valid where the target is finite and > 0 (0 = unknown); a frame with fewer than
  ``loss.min_valid_pixels`` valid pixels is dropped whole;
- non-finite targets are masked, never propagated.

Depth and point maps are metric (metres, each frame's own camera coordinates, OpenCV). Losses compare them, and
camera translations, in the heads' units (metres x ``heads.geometry_scale``), so Huber's delta and the
confidence balance alpha mean the same as in the official training; trajectories compare in metres and radians
(the paper's L1); the plain ``errors`` are in metres.
StreamVGGT's per-clip normalisation by the mean point norm is ``backbone.scale_normalize`` (off by default).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Dict, List, Optional

import torch
from torch import Tensor

from .config import GeoWorldADConfig

STAGE_TERMS = {
    "1": ("camera", "depth", "points"),
    "2-world": ("camera", "depth", "points", "wm"),
    "2-plan": ("camera", "depth", "points", "traj", "score"),
    "3": ("camera", "depth", "points", "wm", "traj", "score"),
}


@dataclass
class LossResult:
    """total: weighted sum (scalar tensor); terms: unweighted active terms; errors: plain unweighted errors as
    floats (NaN where nothing was valid): depth_l1 / future_depth_l1 (masked depth L1, metres), traj_l1 (mean
    |x|,|y| error of the best final proposal, metres)."""

    total: Tensor
    terms: Dict[str, Tensor] = field(default_factory=dict)
    errors: Dict[str, float] = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------------------------
# masks


def clip_weights(batch: dict, device) -> Tensor:
    """(B,) bool: False for the mixer's padding clips."""
    meta = batch.get("meta") or []
    return torch.tensor([not bool(m.get("mix_padding", False)) for m in meta], dtype=torch.bool, device=device)


def _available(batch: dict, key: str, frames: range, device) -> Tensor:
    """(B, len(frames)) bool from meta.available[key] (a list per frame); absent -> True."""
    rows = []
    for m in batch["meta"]:
        av = (m.get("available") or {}).get(key)
        rows.append([True if av is None else bool(av[f]) if f < len(av) else False for f in frames])
    return torch.tensor(rows, dtype=torch.bool, device=device).reshape(len(batch["meta"]), len(frames))


def _zero(*tensors) -> Tensor:
    """An exact 0 that keeps every given prediction in the graph."""
    return sum((t * 0).sum() for t in tensors if t is not None)


# ----------------------------------------------------------------------------------------------------------------
# camera


def huber(x: Tensor, delta: float) -> Tensor:
    """Elementwise Huber: 0.5 x^2 / delta for |x| <= delta, else |x| - 0.5 delta (StreamVGGT's scaling)."""
    a = x.abs()
    return torch.where(a <= delta, 0.5 * x * x / delta, a - 0.5 * delta)


def _pose_units(enc: Tensor, cfg: GeoWorldADConfig) -> Tensor:
    """(9,) factors taking a metric pose encoding to the heads' units (translation x geometry_scale)."""
    u = torch.ones(9, dtype=enc.dtype, device=enc.device)
    u[:3] = cfg.heads.geometry_scale
    return u


def camera_loss(pose_enc_list: List[Tensor], gt: Tensor, valid: Tensor, cfg: GeoWorldADConfig) -> Tensor:
    """pose_enc_list: per refinement iteration (B, S, 9); gt (B, S, 9) (frame 0: identity encoding); valid
    (B, S) bool. Per iteration i of n: mean Huber over valid frames of t (3), quaternion (4), FoV (2), weighted
    (w_t, w_q, w_f), times gamma^(n-1-i); averaged over iterations (VGGT)."""
    lc = cfg.loss
    valid = valid & torch.isfinite(gt).all(-1)
    if not bool(valid.any()):
        return _zero(*pose_enc_list)
    unit = _pose_units(gt, cfg)
    g = (gt * unit)[valid]
    n = len(pose_enc_list)
    total = 0.0
    wt, wq, wf = lc.camera_component_weights
    for i, pred in enumerate(pose_enc_list):
        h = huber((pred * unit)[valid] - g, lc.huber_delta)
        stage = wt * h[:, :3].mean() + wq * h[:, 3:7].mean() + wf * h[:, 7:].mean()
        total = total + lc.camera_gamma ** (n - 1 - i) * stage
    return total / n


# ----------------------------------------------------------------------------------------------------------------
# depth / point maps


def pixel_mask(target: Tensor, frame_ok: Tensor, min_valid: int) -> Tensor:
    """target (B, S, H, W) depth or (B, S, H, W, 3) points; frame_ok (B, S). Valid pixels: finite and, for depth,
    > 0 (for points: z > 0); frames with fewer than ``min_valid`` valid pixels are dropped whole."""
    if target.ndim == 5:
        m = torch.isfinite(target).all(-1) & (target[..., 2] > 0)
    else:
        m = torch.isfinite(target) & (target > 0)
    m = m & frame_ok[:, :, None, None]
    enough = m.flatten(2).sum(-1) >= min_valid
    return m & enough[:, :, None, None]


def _scale_normalize(pred: Tensor, gt: Tensor, mask: Tensor, eps: float = 1e-6):
    """Divide prediction and target of each clip by their own mean valid point norm (StreamVGGT-style)."""
    def factor(x):
        norm = x.norm(dim=-1) if x.ndim == 5 else x.abs()
        norm = torch.where(mask, norm, torch.zeros_like(norm))
        cnt = mask.flatten(1).sum(-1).clamp(min=1)
        return (norm.flatten(1).sum(-1) / cnt).clamp(min=eps)

    shape = (-1,) + (1,) * (pred.ndim - 1)
    gt_safe = torch.where(mask[..., None] if gt.ndim == 5 else mask, gt, torch.zeros_like(gt))
    return pred / factor(pred).reshape(shape), gt_safe / factor(gt_safe).reshape(shape)


def _abs_err(pred: Tensor, gt: Tensor, mask: Tensor) -> Tensor:
    """Per-pixel L1 error (summed over xyz for points), 0 where masked, no NaN leaking through the mask."""
    m = mask[..., None] if pred.ndim == 5 else mask
    d = torch.where(m, pred - torch.where(m, gt, torch.zeros_like(gt)), torch.zeros_like(pred))
    return d.abs().sum(-1) if pred.ndim == 5 else d.abs()


def _gradient_term(pred: Tensor, gt: Tensor, conf: Tensor, mask: Tensor, scales: int):
    """Confidence-weighted |grad pred - grad gt| over horizontally and vertically adjacent pixel pairs whose two
    pixels are both valid (sparse LiDAR: a pair with a hole contributes nothing). Returns (sum, n_pairs) summed
    over ``scales`` scales (subsampling by 2^s); conf is that of the pair's second pixel (VGGT)."""
    m5 = mask[..., None] if pred.ndim == 5 else mask
    diff = torch.where(m5, pred - torch.where(m5, gt, torch.zeros_like(gt)), torch.zeros_like(pred))
    if diff.ndim == 4:
        diff = diff[..., None]
    total = diff.new_zeros(())
    count = diff.new_zeros(())
    for s in range(scales):
        st = 2 ** s
        d, m, c = diff[:, :, ::st, ::st], mask[:, :, ::st, ::st], conf[:, :, ::st, ::st]
        for dim in (2, 3):
            n = d.shape[dim]
            if n < 2:
                continue
            a, b = d.narrow(dim, 1, n - 1), d.narrow(dim, 0, n - 1)
            pair = m.narrow(dim, 1, n - 1) & m.narrow(dim, 0, n - 1)
            g = (a - b).abs().sum(-1)
            total = total + (c.narrow(dim, 1, n - 1) * torch.where(pair, g, torch.zeros_like(g))).sum()
            count = count + pair.sum()
    return total, count


def regression_loss(pred: Tensor, conf: Tensor, gt: Tensor, mask: Tensor, cfg: GeoWorldADConfig) -> Tensor:
    """Confidence-weighted dense regression (GeoWorldAD eqs. for L_depth / L_pmap / L_wm).

    pred, gt: (B, S, H, W) depth or (B, S, H, W, 3) points in metres (compared x heads.geometry_scale);
    conf (B, S, H, W) >= 1; mask (B, S, H, W) bool.
    mean_valid(conf * |pred - gt|_1) + grad_weight * mean_pairs(conf * |grad pred - grad gt|_1)
    - alpha * mean_valid(log conf). No valid pixel -> an exact 0 in the graph.
    """
    lc = cfg.loss
    n = mask.sum()
    if int(n) == 0:
        return _zero(pred, conf)
    if cfg.backbone.scale_normalize:
        pred, gt = _scale_normalize(pred, gt, mask)
    else:
        s = cfg.heads.geometry_scale
        pred, gt = pred * s, gt * s
    err = _abs_err(pred, gt, mask)
    conf_safe = torch.where(mask, conf, torch.ones_like(conf))
    main = (conf_safe * err).sum() / n
    reg = torch.where(mask, conf_safe.log(), torch.zeros_like(conf)).sum() / n
    loss = main - lc.alpha * reg
    if lc.grad_weight > 0:
        g, cnt = _gradient_term(pred, gt, conf_safe, mask, lc.grad_scales)
        if int(cnt) > 0:
            loss = loss + lc.grad_weight * g / cnt
    return loss


def masked_l1(pred: Tensor, gt: Tensor, mask: Tensor) -> float:
    """Plain masked mean |pred - gt| (metres); NaN when nothing is valid."""
    n = int(mask.sum())
    if n == 0:
        return float("nan")
    with torch.no_grad():
        return float(_abs_err(pred.detach(), gt, mask).sum() / n)


# ----------------------------------------------------------------------------------------------------------------
# trajectory and score


def wrap_angle(a: Tensor) -> Tensor:
    """Wrap radians to (-pi, pi]."""
    return torch.atan2(torch.sin(a), torch.cos(a))


def proposal_l1(proposals: Tensor, gt: Tensor, xy_scale: float = 1.0) -> Tensor:
    """(B, R, T, 3), (B, T, 3) -> (B, R) mean L1 over waypoints and (x, y, heading); x, y differences are
    multiplied by ``xy_scale`` (1: metres), heading differences (radians) wrap to (-pi, pi]."""
    d = proposals - gt[:, None]
    d = torch.cat([d[..., :2] * xy_scale, wrap_angle(d[..., 2:])], dim=-1)
    return d.abs().mean(dim=(-1, -2))


def trajectory_loss(trajectories: List[Tensor], gt: Tensor, valid: Tensor, cfg: GeoWorldADConfig) -> Tensor:
    """Per planner stage j of N: mean over valid clips of min_r L1(P_r^(j), gt), weighted
    traj_decay^(N-1-j) and summed (earlier stages exponentially down-weighted). x, y differences in metres x
    ``loss.traj_xy_scale`` (1.0: the paper's L1 over metres and radians), heading in radians."""
    if not bool(valid.any()):
        return _zero(*trajectories)
    g = gt[valid]
    N = len(trajectories)
    total = 0.0
    for j, t in enumerate(trajectories):
        l1 = proposal_l1(t[valid], g, cfg.loss.traj_xy_scale)
        total = total + cfg.loss.traj_decay ** (N - 1 - j) * l1.min(dim=1).values.mean()
    return total


def score_loss(scores: Tensor, targets: Tensor, valid: Tensor) -> Tensor:
    """BCE with logits of (B, R) scores against (B, R) targets in [0, 1]; non-finite targets and invalid clips
    are masked."""
    targets = targets.to(scores)
    m = valid[:, None] & torch.isfinite(targets)
    if not bool(m.any()):
        return _zero(scores)
    t = torch.where(m, targets, torch.zeros_like(targets)).clamp(0, 1)
    bce = torch.nn.functional.binary_cross_entropy_with_logits(scores, t, reduction="none")
    return torch.where(m, bce, torch.zeros_like(bce)).sum() / m.sum()


# ----------------------------------------------------------------------------------------------------------------


def compute_losses(out: dict, batch: dict, cfg: GeoWorldADConfig, stage: str,
                   score_targets: Optional[Tensor] = None) -> LossResult:
    """All active terms of ``stage`` (see STAGE_TERMS; "score" only with ``score_targets`` (B, R)).

    Targets from the batch: pose_enc (B, F, 9), depth (B, F, H, W), points (B, F, H, W, 3), trajectory (B, 8, 3);
    frames [0, S) for reconstruction (S = the model's frame count) and [n_obs, n_obs + K) for future depth.
    """
    if stage not in STAGE_TERMS:
        raise ValueError(f"unknown stage {stage!r}; expected one of {list(STAGE_TERMS)}")
    lc = cfg.loss
    device = out["pose_enc"].device
    B, S = out["pose_enc"].shape[:2]
    keep = clip_weights(batch, device)
    frames = range(S)
    terms: Dict[str, Tensor] = {}
    errors: Dict[str, float] = {}
    active = STAGE_TERMS[stage]

    if "camera" in active:
        gt = batch["pose_enc"][:, :S].to(device=device, dtype=torch.float32)
        ok = keep[:, None] & _available(batch, "pose", frames, device)
        terms["camera"] = camera_loss(out["pose_enc_list"], gt, ok, cfg)

    depth_ok = keep[:, None] & _available(batch, "depth", frames, device)
    if "depth" in active:
        gt = batch["depth"][:, :S].to(device=device, dtype=torch.float32)
        m = pixel_mask(gt, depth_ok, lc.min_valid_pixels)
        terms["depth"] = regression_loss(out["depth"], out["depth_conf"], gt, m, cfg)
        errors["depth_l1"] = masked_l1(out["depth"], gt, m)
    if "points" in active:
        gt = batch["points"][:, :S].to(device=device, dtype=torch.float32)
        m = pixel_mask(gt, depth_ok, lc.min_valid_pixels)
        terms["points"] = regression_loss(out["points"], out["points_conf"], gt, m, cfg)

    if "wm" in active and "future_depth" in out:
        n_obs = int(batch["meta"][0]["n_obs"])
        K = out["future_depth"].shape[1]
        gt = batch["depth"][:, n_obs:n_obs + K].to(device=device, dtype=torch.float32)
        k = gt.shape[1]
        pred, conf = out["future_depth"][:, :k], out["future_depth_conf"][:, :k]
        ok = keep[:, None] & _available(batch, "depth", range(n_obs, n_obs + k), device)
        m = pixel_mask(gt, ok, lc.min_valid_pixels)
        terms["wm"] = regression_loss(pred, conf, gt, m, cfg) if k else _zero(out["future_depth"])
        errors["future_depth_l1"] = masked_l1(pred, gt, m) if k else float("nan")

    if ("traj" in active or "score" in active) and "trajectories" in out:
        gt = batch["trajectory"].to(device=device, dtype=torch.float32)
        avail = torch.tensor([bool((m.get("available") or {}).get("trajectory", True)) for m in batch["meta"]],
                             dtype=torch.bool, device=device)
        traj_ok = keep & avail & torch.isfinite(gt).flatten(1).all(-1)
        gt_safe = torch.where(torch.isfinite(gt), gt, torch.zeros_like(gt))
        if "traj" in active:
            terms["traj"] = trajectory_loss(out["trajectories"], gt_safe, traj_ok, cfg)
            if bool(traj_ok.any()):
                with torch.no_grad():
                    final = out["trajectory"][traj_ok]
                    best = proposal_l1(final, gt_safe[traj_ok], cfg.loss.traj_xy_scale).argmin(dim=1)
                    chosen = final[torch.arange(final.shape[0], device=device), best]
                    errors["traj_l1"] = float((chosen[..., :2] - gt_safe[traj_ok][..., :2]).abs().mean())
            else:
                errors["traj_l1"] = float("nan")
        if "score" in active and score_targets is not None:
            terms["score"] = score_loss(out["scores"], torch.as_tensor(score_targets, device=device), keep)
            # share of the scored clips whose DAC target came from their drivable-area map (else DAC := 1)
            from .score_targets import map_flags

            flags = torch.as_tensor(map_flags(batch), dtype=torch.bool, device=device)
            errors["score_map_share"] = float(flags[keep].float().mean()) if bool(keep.any()) else float("nan")

    weights = {"camera": lc.camera_weight, "depth": lc.depth_weight, "points": lc.points_weight,
               "wm": lc.wm_weight, "traj": lc.traj_weight, "score": lc.score_weight}
    total = out["pose_enc"].sum() * 0
    for name, value in terms.items():
        total = total + weights[name] * value
    return LossResult(total=total, terms=terms, errors=errors)

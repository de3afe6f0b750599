"""Depth metrics: Abs Rel and delta < 1.25 with per-sequence alignment (StreamVGGT/CUT3R video-depth protocol).

One *sequence* is one clip's evaluated frames. Pixels with ground truth (finite, > 0, and below ``max_depth``
when set) and a finite prediction count. Per sequence the prediction is aligned to the ground truth, then

    Abs Rel = mean |d' - d| / d,    delta < 1.25 = mean [max(d'/d, d/d') < 1.25]

over its pixels; sequences are pooled *pixel-weighted* (StreamVGGT averages per-sequence metrics with the
valid-pixel counts as weights, which equals pooling the pixels). Alignments:

- ``scale``: StreamVGGT's ``align_with_scale``: s starts at mean(d) / mean(p) and takes 10 iteratively
  reweighted least-squares (Weiszfeld) steps with weights 1 / (|s p - d| + 1e-8) towards the least-absolute-
  deviation scale; s >= 1e-3.
- ``scale_shift``: StreamVGGT's ``align_with_lad2`` objective, min sum |s p + t - d| from s = median(d) /
  median(p), t = 0; solved here by 20 reweighted least-squares steps instead of its 1000 Adam steps at lr 1e-4.
- ``metric``: no alignment (the model predicts metric depth).

StreamVGGT's KITTI setting (the driving benchmark) uses no depth cap and no clipping; so do the defaults here.
"""

from __future__ import annotations

import numpy as np

ALIGNMENTS = ("scale", "scale_shift", "metric")
DELTA = 1.25
MIN_PIXELS = 16  # fewer valid pixels than this: the sequence is skipped (an alignment would be meaningless)


def valid_mask(pred, gt, max_depth=None) -> np.ndarray:
    """Pixels that count: ground truth finite and > 0 (and < ``max_depth``), prediction finite."""
    gt = np.asarray(gt)
    with np.errstate(invalid="ignore"):
        m = np.isfinite(gt) & (gt > 0) & np.isfinite(pred)
        if max_depth is not None:
            m &= gt < max_depth
    return m


def scale_irls(p, d, iters: int = 10) -> float:
    """Robust scale s minimising sum |s p - d| (StreamVGGT ``align_with_scale``), p, d 1-D float64."""
    s = np.mean(d) / max(np.mean(p), 1e-12)
    for _ in range(iters):
        w = 1.0 / (np.abs(s * p - d) + 1e-8)
        s = np.sum(w * p * d) / max(np.sum(w * p * p), 1e-30)
    return max(float(s), 1e-3)


def scale_shift_lad(p, d, iters: int = 20) -> tuple:
    """(s, t) minimising sum |s p + t - d| by reweighted least squares from s = median(d) / median(p), t = 0."""
    s = float(np.median(d) / max(np.median(p), 1e-12))
    t = 0.0
    A = np.stack([p, np.ones_like(p)], axis=1)
    for _ in range(iters):
        w = 1.0 / (np.abs(s * p + t - d) + 1e-8)
        Aw = A * w[:, None]
        try:
            s, t = np.linalg.solve(A.T @ Aw + 1e-12 * np.eye(2), Aw.T @ d)
        except np.linalg.LinAlgError:
            break
    return float(s), float(t)


def align(pred, gt, mode: str, max_depth=None):
    """Aligned prediction values and ground truth at the valid pixels (1-D float64 each), or None when the
    sequence has fewer than :data:`MIN_PIXELS` valid pixels."""
    m = valid_mask(pred, gt, max_depth)
    if int(m.sum()) < MIN_PIXELS:
        return None
    p = np.asarray(pred, np.float64)[m]
    d = np.asarray(gt, np.float64)[m]
    if mode == "scale":
        p = scale_irls(p, d) * p
    elif mode == "scale_shift":
        s, t = scale_shift_lad(p, d)
        p = s * p + t
    elif mode != "metric":
        raise ValueError(f"unknown alignment {mode!r}; known: {ALIGNMENTS}")
    return p, d


def error_sums(p, d) -> dict:
    """Per-pixel sums for pooling: ``abs_rel`` (sum |p - d| / d), ``delta`` (count under 1.25), ``pixels``."""
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.maximum(p / d, d / p)
    ok = ratio < DELTA  # NaN/inf (p <= 0 after a shift) count as misses
    return {"abs_rel": float(np.sum(np.abs(p - d) / d)), "delta": float(np.sum(ok)), "pixels": int(p.size)}


class DepthPool:
    """Pixel-weighted pooling of per-sequence depth errors under named keys (alignment, horizon, ...)."""

    def __init__(self):
        self.sums = {}
        self.sequences = {}

    def add(self, key: str, pred, gt, mode: str, max_depth=None) -> bool:
        """Align one sequence (any shape, pred and gt alike) and add its pixels under ``key``; False if skipped."""
        got = align(pred, gt, mode, max_depth)
        if got is None:
            return False
        e = error_sums(*got)
        acc = self.sums.setdefault(key, {"abs_rel": 0.0, "delta": 0.0, "pixels": 0})
        for k, v in e.items():
            acc[k] += v
        self.sequences[key] = self.sequences.get(key, 0) + 1
        return True

    def result(self) -> dict:
        """key -> {"abs_rel", "delta_1.25", "pixels", "sequences"} (metrics None without pixels)."""
        out = {}
        for key, acc in self.sums.items():
            n = acc["pixels"]
            out[key] = {"abs_rel": acc["abs_rel"] / n if n else None, "delta_1.25": acc["delta"] / n if n else None,
                        "pixels": n, "sequences": self.sequences.get(key, 0)}
        return out

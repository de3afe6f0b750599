"""Trivial answers evaluated beside the model, so every table shows how far the model is from them.

- :class:`RowMedianDepth` -- the *scene-blind depth map*: per pixel row, the median ground-truth depth over all
  evaluated clips of a source (all frames, observed and future). It never looks at the clip it answers for; it
  is a reference that knows the source's camera height and road layout on average, not a method.
- :func:`gwmodel.evaluate.planning.constant_velocity_plan` -- NAVSIM's constant-velocity agent.
- :func:`static_camera` -- a camera that never moves (for the pose table).
"""

from __future__ import annotations

import numpy as np

BIN_M = 1.0 / 64  # histogram bin: the median is exact to half a bin (8 mm)
MAX_DEPTH_M = 256.0  # stored depth PNGs hold at most 255.996 m (docs/clip-format.md)
N_BINS = int(MAX_DEPTH_M / BIN_M)


class RowMedianDepth:
    """Per-row depth histograms per key (a source), then one (H, W) map per key: each row its median.

    A row without any ground truth takes the median of the whole key's pixels.
    """

    def __init__(self):
        self.hist = {}
        self.widths = {}

    def add(self, key: str, depth) -> None:
        """Ground-truth depth (F, H, W) metres, 0 = unknown."""
        d = np.asarray(depth, np.float64)
        F, H, W = d.shape
        with np.errstate(invalid="ignore"):
            ok = np.isfinite(d) & (d > 0) & (d < MAX_DEPTH_M)
        rows = np.broadcast_to(np.arange(H)[None, :, None], d.shape)[ok]
        bins = np.minimum((d[ok] / BIN_M).astype(np.int64), N_BINS - 1)
        h = self.hist.get(key)
        if h is None:
            h = self.hist[key] = np.zeros((H, N_BINS), np.int64)
        elif h.shape[0] != H:
            raise ValueError(f"{key}: clips of one source differ in image height ({h.shape[0]} vs {H})")
        h += np.bincount(rows * N_BINS + bins, minlength=H * N_BINS).reshape(H, N_BINS)
        self.widths[key] = W

    def maps(self) -> dict:
        """key -> (H, W) float32 map (NaN everywhere when the key saw no ground truth)."""
        out = {}
        for key, h in self.hist.items():
            med = np.array([_median_bin(r) for r in h])
            whole = _median_bin(h.sum(0))
            med = np.where(np.isnan(med), whole, med)
            out[key] = np.repeat(med[:, None], self.widths[key], axis=1).astype(np.float32)
        return out


def _median_bin(counts) -> float:
    n = int(counts.sum())
    if n == 0:
        return float("nan")
    i = int(np.searchsorted(np.cumsum(counts), (n + 1) // 2))  # the lower median's bin
    return (i + 0.5) * BIN_M


def static_camera(frames: int) -> np.ndarray:
    """(F, 4, 4) identity relative motions: the camera never moves."""
    return np.repeat(np.eye(4)[None], frames, axis=0)

"""Depth that is present in the source but (nearly) empty after the range cut is a unit or option error, not data.

Dense depth written in millimetres (or LiDAR in millimetres, or a --max-depth far below the scene) leaves every
sample beyond the cap: the stored map is all zeros and, unchecked, would be flagged available. The clip assembly
asks :class:`DepthTally` about every frame whose source has depth; a flagged frame's depth becomes unavailable
(a ``warning`` frame record, in failures.jsonl and the summary), and a stream whose every checked frame is
flagged fails its scene with the likely cause ("depth looks like millimetres: median 8400 m").

Rule: a frame is flagged when its stored depth has no valid pixel, or when fewer than ``MIN_KEPT_SHARE`` of the
source's depth samples that fall in the image survive the range cut. Samples: the dense map's finite positive
pixels (a strided subset); LiDAR points in front of the camera that project inside the output image (all of them,
counted by the projection itself, ``geometry.project_to_depth_counted``). The share is computed only
when the stored map is sparse (below ``SUSPICIOUS_SHARE`` of its pixels valid: always for LiDAR): a denser map
keeps more than that share of its samples, so the shortcut cannot change the outcome. Knows no dataset.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import numpy as np

MIN_KEPT_SHARE = 0.02    # fewer kept samples than this share of those in view: the depth is (nearly) empty
SUSPICIOUS_SHARE = 0.05  # stored maps with more valid pixels than this share are never flagged
MAX_SAMPLES = 4096       # dense-map samples used for the share and the median (a strided subset)


@dataclass
class SampleStats:
    in_view: int         # source samples in view (dense maps: of the strided subset; LiDAR: every point)
    kept: int            # of those, inside the range cut
    median_of: Callable[[], float]  # -> median depth of the samples in view (NaN when none); only for a flagged frame


def dense_stats(raw, min_depth: float, max_depth: float) -> SampleStats:
    """Stats of a native dense depth map (H, W) float32 before the cut; the dense cut keeps (0, max_depth]."""
    d = np.asarray(raw, np.float32)
    step = max(1, int(np.ceil(np.sqrt(d.size / MAX_SAMPLES))))
    v = d[::step, ::step].reshape(-1)
    v = v[np.isfinite(v) & (v > 0)]
    kept = int(np.count_nonzero(v <= max_depth))
    return SampleStats(int(v.size), kept, lambda: float(np.median(v)) if v.size else float("nan"))


class DepthTally:
    """Per-stream depth check: :meth:`check` per frame, :meth:`scene_problem` once the stream is done."""

    def __init__(self, min_depth: float, max_depth: float):
        self.min_depth, self.max_depth = float(min_depth), float(max_depth)
        self.checked = 0
        self.flagged = 0
        self.medians = []  # in-view medians of the flagged frames
        self.first_file = None  # the depth file of the first flagged frame (named by the scene error)

    def check(self, depth, stats_fn, file=None) -> Optional[str]:
        """None when the stored ``depth`` (H, W) is usable, else the one-line reason it is not.

        ``stats_fn()`` returns the frame's :class:`SampleStats`; it is called only when needed. ``file``: the
        frame's depth source file.
        """
        self.checked += 1
        n = int(np.count_nonzero(depth > 0))  # a bool count: ~20x faster than counting a float map's non-zeros
        if n >= SUSPICIOUS_SHARE * depth.size:
            return None
        s = stats_fn()
        if n > 0 and s.in_view > 0 and s.kept >= MIN_KEPT_SHARE * s.in_view:
            return None
        self.flagged += 1
        self.first_file = self.first_file or file
        cut = f"[{self.min_depth:g}, {self.max_depth:g}] m"
        if s.in_view == 0:
            return f"depth empty: no depth sample of the source falls in the image (range cut {cut})"
        med = s.median_of()
        self.medians.append(med)
        return (f"depth empty after the range cut {cut}: {s.kept} of {s.in_view} samples in view kept, "
                f"median {med:.4g} m")

    def scene_problem(self) -> Optional[str]:
        """The scene-level error when every checked frame was flagged, else None."""
        if self.checked == 0 or self.flagged < self.checked:
            return None
        if not self.medians:
            return f"depth empty on all {self.checked} frames: no depth sample falls in the image (calibration?)"
        med = float(np.median(self.medians))
        if self.min_depth <= med / 1000 <= self.max_depth:
            return (f"depth looks like millimetres: median {med:.4g} m; every one of {self.checked} frames is "
                    f"empty after the range cut [{self.min_depth:g}, {self.max_depth:g}] m")
        side = "beyond --max-depth" if med > self.max_depth else "below --min-depth"
        return (f"depth lies {side} on all {self.checked} frames: median {med:.4g} m against the range cut "
                f"[{self.min_depth:g}, {self.max_depth:g}] m (wrong unit or option?)")

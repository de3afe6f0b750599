"""``gwdata validate``: prove a converted dataset's geometry is right from the clips alone, and draw a report.

Levels (one small module each): :mod:`~gwdata.validate.integrity` (checksums, index, decoding),
:mod:`~gwdata.validate.schema` (keys, dtypes, shapes, availability, finiteness, rotations),
:mod:`~gwdata.validate.values` (depth range and density, intrinsics, pose encoding, time, vehicle limits, camera
mounting), and geometry across frames: :mod:`~gwdata.validate.warp` (point maps through rel_pose),
:mod:`~gwdata.validate.chain` (poses against each other, the trajectory, velocity and heading) and
:mod:`~gwdata.validate.alignment` (depth edges against image edges, time offset, shift and zoom per scene and
camera). :mod:`~gwdata.validate.scan` checks a chunk of clips (decoding each stored frame once),
:mod:`~gwdata.validate.runner` finds the inputs and runs the chunks in parallel, :mod:`~gwdata.validate.report`
writes summary.json and report.html. Every threshold lives in :mod:`~gwdata.validate.thresholds`.
docs/validation.md describes every check.
"""

from .runner import Run, validate
from .thresholds import Thresholds, thresholds_for

__all__ = ["Run", "Thresholds", "thresholds_for", "validate"]

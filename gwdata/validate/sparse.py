"""The returns of a sparse (LiDAR) depth map, found once per stored frame and shared by every check on it.

A 518 x 294 LiDAR frame holds ~3000 returns in 150000 pixels, so the depth values, the depth edges, the warp's
source points and its planar-fit target all work on the returns, not the dense map.
"""

from __future__ import annotations

import numpy as np


class SparseDepth:
    """Valid pixels of a depth map (H, W) float32 metres, 0 = unknown, in row-major order (by row, then column).

    Attributes:
        v, u: (N,) int64 rows and columns. z: (N,) float32 depths, ``depth[v, u]``. shape: (H, W).
    """

    def __init__(self, depth):
        depth = np.asarray(depth)
        self.shape = H, W = depth.shape
        self._valid = (depth > 0).reshape(-1)
        flat = np.flatnonzero(self._valid)
        self.v, self.u = np.divmod(flat, W)
        self.z = depth.reshape(-1)[flat]
        self._before = None

    @property
    def size(self) -> int:
        return int(self.z.size)

    @property
    def before(self) -> np.ndarray:
        """(H W + 1,) int32: ``before[r * W + c]`` is the number of returns ahead of pixel (r, c) in row-major
        order, i.e. the index of the first return at or after it (c = W: the end of row r)."""
        if self._before is None:
            out = np.empty(self._valid.size + 1, np.int32)
            out[0] = 0
            # into int32: numpy's bool -> int64 accumulate takes a slow casting loop (2.5 ms against 0.1 ms here)
            np.cumsum(self._valid, dtype=np.int32, out=out[1:])
            self._before = out
        return self._before

    def first_at_or_after(self, rows, cols) -> np.ndarray:
        """Index (int64) of the first return at or after pixels (rows, cols) in row-major order, for rows inside
        the image and cols in 0..W; N where none follows."""
        return self.before[rows * self.shape[1] + cols].astype(np.int64)

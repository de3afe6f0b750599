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

    PAD = 16  # rows of padding the lookup table has at least (the warp target's windows reach 4 % of H)

    def __init__(self, depth):
        depth = np.asarray(depth)
        self.shape = H, W = depth.shape
        self._depth = depth
        flat = np.flatnonzero(depth > 0)
        self.v, self.u = np.divmod(flat, W)
        self.z = depth.reshape(-1)[flat]
        self._before = None

    @property
    def size(self) -> int:
        return int(self.z.size)

    def before(self, pad: int = 1) -> tuple:
        """(table, p) with p >= pad: ``table[(r + p) * W + c]`` (int32) is the number of returns ahead of pixel
        (r, c) in row-major order, i.e. the index of the first return at or after it, for rows r from -p to
        H - 1 + p (the rows off the image hold no returns, so lookups there need no mask) and c in 0..W (c = W:
        the end of row r). Built once per frame for the largest pad asked (at least :attr:`PAD`)."""
        if self._before is None or self._before[1] < pad:
            p = max(pad, self.PAD)
            H, W = self.shape
            out = np.empty((H + 2 * p) * W + 1, np.int32)
            out[:p * W + 1] = 0
            # into int32: numpy's bool -> int64 accumulate takes a slow casting loop (2.5 ms against 0.1 ms here)
            np.cumsum((self._depth > 0).reshape(-1), dtype=np.int32, out=out[p * W + 1:(p + H) * W + 1])
            out[(p + H) * W + 1:] = self.size
            self._before = out, p
        return self._before

    def release(self):
        """Drop the lookup table (it is rebuilt if asked for again): a cached frame then costs its returns only."""
        self._before = None

    def first_at_or_after(self, rows, cols) -> np.ndarray:
        """Index (int64) of the first return at or after pixels (rows, cols) in row-major order, for rows from -1
        to H and cols in 0..W; N where none follows."""
        table, p = self.before(1)
        return table[(rows + p) * self.shape[1] + cols].astype(np.int64)

"""The validator's numerical kernels against plain computations: the sparse-depth window sums and the fast 2-D
nonzero."""

import numpy as np

from gwdata import imaging
from gwdata.validate import warp


def test_sparse_window_sums_equal_a_loop_over_the_window():
    rng = np.random.default_rng(0)
    H, W = 60, 90
    depth = np.where(rng.random((H, W)) < 0.08, rng.uniform(2, 60, (H, W)), 0).astype(np.float32)
    t = warp.SparseTarget(depth, 0.02)
    pu = np.r_[rng.integers(0, W, 200), 0, W - 1, 0, W - 1]
    pv = np.r_[rng.integers(0, H, 200), 0, H - 1, H - 1, 0]  # windows cut by every border
    got = t._window_sums(pu, pv)
    for k in range(pu.size):
        want = np.zeros(10)
        for v in range(max(pv[k] - t.ry, 0), min(pv[k] + t.ry, H - 1) + 1):
            for u in range(max(pu[k] - t.rx, 0), min(pu[k] + t.rx, W - 1) + 1):
                if depth[v, u] > 0:
                    i, uc, vc = 1.0 / float(depth[v, u]), u - W / 2.0, v - H / 2.0
                    want += [1, uc, vc, uc * uc, uc * vc, vc * vc, i, i * uc, i * vc, i * i]
        np.testing.assert_allclose(got[k], want, rtol=1e-9, atol=1e-9)


def test_mask_pixels_is_nonzero():
    rng = np.random.default_rng(3)
    for m in (rng.random((29, 51)) < 0.1, np.zeros((4, 5), bool), (rng.random((60, 80)) < 0.5)[::3, ::2]):
        got, want = imaging.mask_pixels(m), np.nonzero(m)
        assert all(g.dtype == np.int64 and np.array_equal(g, w) for g, w in zip(got, want))

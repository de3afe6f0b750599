"""The validator's numerical kernels against plain computations: the sparse-depth window sums, the dense
depth-edge rule, the vectorised sub-grid peaks of the bootstrap, and the fast 2-D nonzero."""

import numpy as np
import pytest

from gwdata import imaging
from gwdata.validate import alignment, warp
from gwdata.validate.thresholds import thresholds_for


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


def test_dense_depth_edges_follow_the_rule():
    rng = np.random.default_rng(1)
    th = thresholds_for("dense")
    step = 1 + th.align_depth_step
    d = np.repeat(np.repeat(rng.uniform(3, 40, (6, 8)), 5, 0), 5, 1).astype(np.float32)  # blocks: edges
    d[rng.random(d.shape) < 0.05] = 0  # unknown pixels: a known/unknown pair is an edge too
    want = []
    for dv, du in ((0, 1), (1, 0)):  # the horizontal pairs first, each pass in row-major order
        for v in range(d.shape[0] - dv):
            for u in range(d.shape[1] - du):
                a, b = float(d[v, u]), float(d[v + dv, u + du])
                known = [x for x in (a, b) if x > 0]
                if known and (len(known) == 1 or max(a, b) >= np.float32(step) * np.float32(min(a, b))):
                    want.append((u + 0.5 * du, v + 0.5 * dv, min(known)))
    x, y, z = alignment.depth_edges(d, "dense", th)
    assert 50 < len(want) < alignment.MAX_EDGE_POINTS
    np.testing.assert_array_equal(np.stack([x, y, z], 1), np.array(want))


def _peak_one(curve, axes):
    """The sub-grid peak of one score grid, written plainly: argmax, then a parabola through each axis'
    neighbours (offset clipped to half a step), or the grid value at the border (not interior)."""
    i = np.unravel_index(int(np.argmax(curve)), curve.shape)
    out, interior = [], True
    for ax, vals in enumerate(axes):
        k = i[ax]
        if len(vals) == 1:
            out.append(vals[0])
        elif 0 < k < len(vals) - 1:
            a = curve[tuple(k - 1 if j == ax else i[j] for j in range(3))]
            b = curve[tuple(k + 1 if j == ax else i[j] for j in range(3))]
            den = a - 2 * curve[i] + b
            off = 0.5 * (a - b) / den if den < 0 else 0.0
            out.append(vals[k] + float(np.clip(off, -0.5, 0.5)) * (vals[1] - vals[0]))
        else:
            interior = False
            out.append(vals[k])
    return out, interior


@pytest.mark.parametrize("kind", ["lidar", "dense"])
def test_vectorised_peaks_equal_the_plain_peak(kind):
    axes = alignment.grid(thresholds_for(kind))
    rng = np.random.default_rng(2)
    shape = tuple(len(a) for a in axes)
    curves = rng.random((300,) + shape)
    bump = np.exp(-sum(np.meshgrid(*[np.linspace(-2, 2, n) ** 2 * (n > 1) for n in shape], indexing="ij")))
    curves[:100] += 3 * bump  # interior peaks
    curves[150] = 0  # ties: the first maximum, as np.argmax
    peaks, interior = alignment._peaks(curves, axes)
    for b in range(curves.shape[0]):
        want, inner = _peak_one(curves[b], axes)
        np.testing.assert_allclose(peaks[b], want, rtol=0, atol=1e-12)
        assert interior[b] == inner
    assert interior[:100].all() and not interior[100:].all()


def test_mask_pixels_is_nonzero():
    rng = np.random.default_rng(3)
    for m in (rng.random((29, 51)) < 0.1, np.zeros((4, 5), bool), (rng.random((60, 80)) < 0.5)[::3, ::2]):
        got, want = imaging.mask_pixels(m), np.nonzero(m)
        assert all(g.dtype == np.int64 and np.array_equal(g, w) for g, w in zip(got, want))


def test_frame_schema_reads_the_channel_count_from_the_jpeg_header():
    from gwdata.validate import schema
    from gwdata.validate.catalog import new_checks

    grey = np.full((20, 30), 7, np.uint8)
    for shape, want in (((20, 30, 3), "pass"), ((20, 30, 1), "fail"), ((20, 31, 3), "fail")):
        checks = new_checks(thresholds_for("lidar"))
        ok = schema.check_frame("f", grey, None, True, True, (20, 30), checks, image_shape=shape)
        assert checks["schema.layout"].status == want and ok == (want == "pass")
    checks = new_checks(thresholds_for("lidar"))
    schema.check_frame("f", grey, None, False, True, (20, 30), checks, image_shape=(20, 30, 3))
    assert checks["schema.layout"].status == "fail"  # flagged unavailable but not black

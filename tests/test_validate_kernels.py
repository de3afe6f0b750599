"""The validator's numerical kernels against plain computations: the sparse-depth returns, windows and
planar fits, the sparse and dense depth-edge rules, the vectorised sub-grid peaks of the bootstrap, the fast 2-D
nonzero, the frame schema of grey decodes, and the per-clip checks batched over clips."""

import numpy as np
import pytest

from gwdata import imaging
from gwdata.validate import alignment, warp
from gwdata.validate.sparse import SparseDepth
from gwdata.validate.thresholds import thresholds_for


def _sparse_depth(rng, H=60, W=90, share=0.08):
    return np.where(rng.random((H, W)) < share, rng.uniform(2, 60, (H, W)), 0).astype(np.float32)


def test_sparse_depth_lists_the_returns_and_counts_them_ahead_of_each_pixel():
    rng = np.random.default_rng(3)
    depth = _sparse_depth(rng)
    sp = SparseDepth(depth)
    v, u = np.nonzero(depth > 0)
    np.testing.assert_array_equal(sp.v, v)
    np.testing.assert_array_equal(sp.u, u)
    np.testing.assert_array_equal(sp.z, depth[v, u])
    H, W = depth.shape
    flat = (depth > 0).reshape(-1)
    for pad in (1, 20):
        table, p = sp.before(pad)
        assert p >= pad
        for r, c in ((0, 0), (5, 17), (H - 1, W - 1), (H - 1, W), (30, W)):
            assert table[(r + p) * W + c] == flat[: r * W + c].sum()
        for r in range(-p, 0):  # padding rows: nothing above the image, everything below it
            assert table[(r + p) * W] == 0 and table[(H - 1 - r + p) * W + W - 1] == sp.size
    assert sp.first_at_or_after(np.array([H - 1, -1, H]), np.array([W, 0, 0])).tolist() == [sp.size, 0, sp.size]


def test_sparse_windows_hold_exactly_the_returns_inside():
    rng = np.random.default_rng(0)
    H, W = 60, 90
    depth = _sparse_depth(rng, H, W)
    t = warp.SparseTarget(depth, 0.02)
    pu = np.r_[rng.integers(0, W, 200), 0, W - 1, 0, W - 1]
    pv = np.r_[rng.integers(0, H, 200), 0, H - 1, H - 1, 0]  # windows cut by every border
    lo, cnt = t._counts(pu, pv)
    idx, n = t._gather(lo.ravel(), cnt.ravel()), cnt.sum(1)
    assert idx.size == n.sum()
    got = np.split(idx, np.cumsum(n)[:-1])
    for k in range(pu.size):
        want = [(v, u) for v in range(max(pv[k] - t.ry, 0), min(pv[k] + t.ry, H - 1) + 1)
                for u in range(max(pu[k] - t.rx, 0), min(pu[k] + t.rx, W - 1) + 1) if depth[v, u] > 0]
        assert list(zip(t.sparse.v[got[k]], t.sparse.u[got[k]])) == want


def _plain_fit(depth, u, v, rx, ry, fit_rel):
    """The planar fit of inverse depth at one query, by lstsq over the window's returns, with the refusals."""
    H, W = depth.shape
    pu, pv = int(np.clip(np.rint(u), 0, W - 1)), int(np.clip(np.rint(v), 0, H - 1))
    pts = [(x, y, 1.0 / float(depth[y, x])) for y in range(max(pv - ry, 0), min(pv + ry, H - 1) + 1)
           for x in range(max(pu - rx, 0), min(pu + rx, W - 1) + 1) if depth[y, x] > 0]
    if len(pts) < warp.SparseTarget.MIN_SUPPORT:
        return None
    p = np.array(pts)
    centred = p[:, :2] - p[:, :2].mean(0)
    if np.linalg.eigvalsh(centred.T @ centred / len(p))[0] < 0.5:
        return None
    A = np.c_[np.ones(len(p)), p[:, 0] - u, p[:, 1] - v]
    beta = np.linalg.lstsq(A, p[:, 2], rcond=None)[0]
    rms = np.sqrt(np.mean((A @ beta - p[:, 2]) ** 2))
    if beta[0] <= 0 or rms > fit_rel * beta[0]:
        return None
    return beta[0]


def test_sparse_fits_equal_a_plain_least_squares_fit():
    rng = np.random.default_rng(4)
    H, W = 60, 90
    vv, uu = np.mgrid[0:H, 0:W]
    plane = 1.0 / (0.05 + 0.001 * uu + 0.002 * vv)  # inverse depth affine in the image: fits are exact
    depth = np.where(rng.random((H, W)) < 0.35, plane, 0).astype(np.float32)
    depth[:, 60:] = _sparse_depth(rng, H, 30, 0.35)  # noisy depth on the right: refused fits
    depth[20:23, :] = 0
    depth[40, :] = np.where(np.arange(W) % 2 == 0, 10, 0)  # one scan line: not spanning
    t = warp.SparseTarget(depth, 0.02)
    u, v = rng.uniform(0, W - 1, 300), rng.uniform(0, H - 1, 300)
    got, ok = t.interpolate(u, v)
    refused = 0
    for k in range(u.size):
        want = _plain_fit(depth, u[k], v[k], t.rx, t.ry, 0.02)
        if want is None:
            refused += 1
            assert not ok[k] and got[k] == 0, k
        else:
            assert ok[k], k
            assert got[k] == pytest.approx(want, rel=1e-9)
    assert 30 < refused < 270
    exact = ok & (u < 55)
    assert exact.sum() > 30
    np.testing.assert_allclose(got[exact], 0.05 + 0.001 * u[exact] + 0.002 * v[exact], rtol=1e-5)


def test_sparse_depth_edges_pair_each_return_with_the_next_on_its_scan_line():
    rng = np.random.default_rng(5)
    th = thresholds_for("lidar")
    depth = _sparse_depth(rng, 40, 120, 0.15)
    H, W = depth.shape
    gap = max(3, int(np.ceil(0.02 * W)))
    want = []
    for v, u in zip(*np.nonzero(depth > 0)):
        best = None
        for dy in (0, -1, 1):  # the nearest to the right within gap columns; the same row wins ties
            if 0 <= v + dy < H:
                nxt = [x for x in range(u + 1, min(u + gap + 1, W)) if depth[v + dy, x] > 0]
                if nxt and (best is None or nxt[0] - u < best[0]):
                    best = (nxt[0] - u, dy)
        if best is not None:
            za, zb = float(depth[v, u]), float(depth[v + best[1], u + best[0]])
            if max(za, zb) >= np.float32(1 + th.align_depth_step) * min(za, zb):
                want.append((u + 0.5 * best[0], v + 0.5 * best[1], min(za, zb)))
    x, y, z = alignment.depth_edges(depth, "lidar", th)
    assert 30 < len(want) < alignment.MAX_EDGE_POINTS
    np.testing.assert_array_equal(np.stack([x, y, z], 1), np.array(want))
    again = alignment.depth_edges(depth, "lidar", th, SparseDepth(depth))
    np.testing.assert_array_equal(np.stack(again, 1), np.array(want))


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


def test_frame_schema_takes_the_grey_decode_of_any_jpeg_of_the_right_size():
    import cv2

    from gwdata import clip as clipfmt
    from gwdata.validate import schema
    from gwdata.validate.catalog import new_checks

    rng = np.random.default_rng(6)
    colour = clipfmt.encode_jpeg_bgr(rng.integers(0, 255, (20, 30, 3), dtype=np.uint8))
    grey_jpeg = cv2.imencode(".jpg", rng.integers(0, 255, (20, 30), dtype=np.uint8))[1].tobytes()
    for data, hw, available, want in ((colour, (20, 30), True, "pass"), (grey_jpeg, (20, 30), True, "pass"),
                                      (colour, (20, 31), True, "fail"), (colour, (20, 30), False, "fail")):
        checks = new_checks(thresholds_for("lidar"))
        ok = schema.check_frame("f", clipfmt.decode_jpeg_grey(data), None, available, True, hw, checks)
        assert checks["schema.layout"].status == want and ok == (want == "pass")
        # the loader's colour decode of the same bytes: the same verdict
        checks = new_checks(thresholds_for("lidar"))
        schema.check_frame("f", clipfmt.decode_jpeg_bgr(data), None, available, True, hw, checks)
        assert checks["schema.layout"].status == want


def test_batched_clip_checks_give_each_clip_its_own_outcome(tiny_mix):
    """Clips with missing poses, bad intrinsics or reverse travel checked in one batch report exactly what each
    reports checked alone: the masks of one clip never reach another."""
    import copy

    from gwdata import clip as clipfmt
    from gwdata import open_dataset
    from gwdata.validate import chain, schema, values
    from gwdata.validate.catalog import new_checks
    from gwdata.validate.scan import SMALL_FIELDS

    ds = open_dataset(tiny_mix.datasets["openscene"])  # 13 clips, 9 with a trajectory
    th = thresholds_for("lidar")
    base = [clipfmt.decode_clip(ds.read_members(i), fields=SMALL_FIELDS) for i in range(len(ds))]
    clips = []
    for n in range(24):
        c = copy.deepcopy(base[n % len(base)])
        c["meta"] = dict(c["meta"], key=f"clip{n}")
        F = c["rel_pose"].shape[0]
        if n % 6 == 1:
            c["T_cur_ego"][n % F] = np.nan
            c["rel_pose"][n % F] = np.nan
            c["pose_enc"][n % F] = np.nan
        elif n % 6 == 2:
            c["T_cur_ego"][:, :3, 3] *= -1  # travel backwards
        elif n % 6 == 3:
            c["intrinsics"][n % F, 0, 0] = -5.0
        elif n % 6 == 4:
            c["T_cur_ego"][1:] = np.nan  # a single posed frame
            c["ego_status_valid"][:] = False
        elif n % 6 == 5:
            c["meta"]["available"] = dict(c["meta"]["available"], pose=[True] * (F - 1) + [False])
            c["T_ego_cam"][0, :3, :3] *= 1.01  # not a rotation
        clips.append(c)

    def outcome(checks):
        return {k: (c.counts, c.worst, c.worst_item, sorted(c.sample), sorted(c.offenders))
                for k, c in checks.items()}

    alone, batched = new_checks(th), new_checks(th)
    with np.errstate(all="ignore"):
        for c in clips:
            schema.check_clips([c], alone, th)
            values.check_clips([c], th, alone)
            chain.check_clips([c], th, alone)
        schema.check_clips(clips, batched, th)
        values.check_clips(clips, th, batched)
        chain.check_clips(clips, th, batched)
    assert outcome(batched) == outcome(alone)
    for name in ("geometry.chain_heading", "values.intrinsics", "schema.finite", "schema.availability",
                 "schema.rotations"):
        assert alone[name].counts["fail"] + alone[name].counts["warn"] > 0, name


def test_scanner_batches_one_layout_at_a_time_so_clips_record_in_stored_order(tiny_mix):
    import copy

    from gwdata import clip as clipfmt
    from gwdata import open_dataset
    from gwdata.validate.scan import SMALL_FIELDS, ChunkScanner

    folder = tiny_mix.datasets["openscene"]
    ds = open_dataset(folder)
    scanner = ChunkScanner(str(folder / "manifest.json"), "lidar")
    keys = []
    for i in range(len(ds)):
        c = clipfmt.decode_clip(ds.read_members(i), fields=SMALL_FIELDS)
        c["meta"] = copy.deepcopy(c["meta"])
        c["meta"]["step_s"] *= 1 + 1e-9 * (i % 2)  # two layouts, interleaved
        c["T_ego_cam"] = c["T_ego_cam"].copy()
        c["T_ego_cam"][:, 2, 3] = 9.0  # every clip fails the camera height
        keys.append(c["meta"]["key"])
        scanner._queue(c)
    scanner._flush()
    assert [o[1] for o in scanner.checks["values.camera_mounting"].offenders] == keys


def test_warp_without_co_visible_points_gives_no_residuals():
    th = thresholds_for("lidar")
    rng = np.random.default_rng(7)
    depth = _sparse_depth(rng, 60, 90, 0.1)
    K = np.array([[60.0, 0, 45], [0, 60, 30], [0, 0, 1]])
    empty = np.zeros_like(depth)
    behind = np.diag([1.0, 1, -1, 1])  # every point ends up behind the camera
    for prev, rel in ((empty, np.eye(4)), (depth, behind)):
        assert warp.warp_residuals(prev, K, depth, K, rel, "lidar", th).size == 0
    assert warp.warp_residuals(depth, K, empty, K, np.eye(4), "lidar", th).size == 0  # no depth to meet
    value, ok = warp.SparseTarget(depth, 0.02).interpolate(np.zeros(0), np.zeros(0))
    assert value.shape == ok.shape == (0,)


def test_sparse_fits_taken_in_query_chunks_equal_one_pass(monkeypatch):
    rng = np.random.default_rng(8)
    vv, uu = np.mgrid[0:60, 0:90]
    depth = np.where(rng.random((60, 90)) < 0.4, 1.0 / (0.05 + 0.001 * uu + 0.002 * vv), 0).astype(np.float32)
    depth[:, 60:] = _sparse_depth(rng, 60, 30, 0.4)  # refused fits too
    t = warp.SparseTarget(depth, 0.02)
    u, v = rng.uniform(0, 89, 400), rng.uniform(0, 59, 400)
    whole = t.interpolate(u, v)
    monkeypatch.setattr(warp.SparseTarget, "MAX_PAIRS", 37)  # a chunk per query or two
    chunked = t.interpolate(u, v)
    np.testing.assert_array_equal(chunked[1], whole[1])
    np.testing.assert_array_equal(chunked[0], whole[0])
    assert 50 < whole[1].sum() < 350


def test_a_vehicle_figure_that_cannot_be_computed_fails_instead_of_raising(tiny_mix):
    import copy

    from gwdata import clip as clipfmt
    from gwdata import open_dataset
    from gwdata.validate import values
    from gwdata.validate.catalog import new_checks
    from gwdata.validate.scan import SMALL_FIELDS

    ds = open_dataset(tiny_mix.datasets["nuscenes"])
    th = thresholds_for("lidar")
    clips = [clipfmt.decode_clip(ds.read_members(i), fields=SMALL_FIELDS) for i in range(2)]
    bad = copy.deepcopy(clips[0])
    bad["meta"] = copy.deepcopy(bad["meta"])
    bad["meta"]["key"] = "bad"
    bad["meta"]["timestamps_us"][2] = None  # null in the JSON: NaN speed and yaw rate
    checks = new_checks(th)
    with np.errstate(all="ignore"):
        values.check_clips([clips[0], bad, clips[1]], th, checks)
    c = checks["values.vehicle_limits"]
    assert c.counts["fail"] == 1 and [o[1] for o in c.offenders] == ["bad"]
    assert "nan" in c.offenders[0][2]


def test_frames_of_a_clip_with_a_broken_layout_are_checked_with_the_next_clip(tmp_path):
    """Frames are decoded once, but their per-frame checks wait for a clip holding them whose layout is intact."""
    import json

    from gwdata import clip as clipfmt
    from gwdata import manifest as mf
    from gwdata.validate import validate
    from tests.clipfactory import make_clip

    F, L, hw = 8, 10, (28, 42)
    base = make_clip(key="x", hw=hw)
    rng = np.random.default_rng(9)
    jpegs = [clipfmt.encode_jpeg(base["images"][i % F]) for i in range(L)]
    pngs = [clipfmt.encode_depth_png(np.round(rng.uniform(2, 80, hw), 1)) for _ in range(L)]
    w = mf.DatasetWriter(tmp_path / "ds", {"source": "toy", "split": "train"}, prefix="toy-train")
    for a in range(L - F + 1):
        meta = json.loads(json.dumps(base["meta"]))
        meta.update(key=f"s0_c{a:03d}", current_token=f"t{a + 3}", frame_tokens=[f"t{a + i}" for i in range(F)],
                    timestamps_us=[1_000_000 + 500_000 * (a + i) for i in range(F)])
        if a == 0:
            meta["depth_kind"] = "laser"  # a broken layout: no check runs on this clip
        w.add_encoded(clipfmt.assemble_members(meta, base, jpegs[a:a + F], pngs[a:a + F]))
    w.close()
    r = validate(tmp_path / "ds", workers=1, progress=False).sources[0].result
    assert r.checks["schema.layout"].counts["fail"] == 1
    assert sum(r.checks["values.depth_density"].counts.values()) == L - 1  # frames 1..9: all but clip 0's first


def test_in_boxes_follows_each_boxes_yaw_and_margin():
    box = np.array([[10.0, 0.0, 1.0, 4.0, 2.0, 2.0, np.pi / 2]])  # 4 m long along y after the yaw
    pts = np.array([[10.0, 1.9, 1.0], [11.5, 0.0, 1.0], [10.0, 0.0, 2.5], [10.0, 2.4, 1.0]])
    assert alignment.in_boxes(pts, box, 0.0).tolist() == [True, False, False, False]
    assert alignment.in_boxes(pts, box, 0.6).tolist() == [True, True, True, True]
    assert alignment.in_boxes(pts, np.zeros((0, 7)), 1.0).tolist() == [False] * 4


def _mover_clip():
    from gwdata.clip import TRAJECTORY_POSES

    boxes = np.zeros((TRAJECTORY_POSES + 1, 3, 7), np.float32)
    boxes[..., 3:6] = (4.0, 2.0, 1.6)
    boxes[:, 0, 0] = 10 + 5.0 * np.arange(TRAJECTORY_POSES + 1)  # 10 m/s
    boxes[:, 1, 0] = 25.0                                            # parked
    boxes[:, 2, 0] = 30.0                                            # seen once: its speed is unknown
    valid = np.zeros(boxes.shape[:2], bool)
    valid[:, :2] = True
    valid[2, 2] = True
    # ego k -> current ego: a yaw and a translation per frame; camera -> ego: OpenCV axes into FLU, 1.5 m up
    # (rotations, so that a reversed composition or a wrong frame index shows)
    T = np.repeat(np.eye(4)[None], 4, axis=0)
    for k, (yaw, x) in enumerate([(-0.1, -1.0), (0.0, 0.0), (0.05, 1.0), (0.1, 2.0)]):
        T[k, :2, :2] = [[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]
        T[k, 0, 3] = x
    cam = np.repeat(np.eye(4)[None], 4, axis=0)
    cam[:, :3, :3] = [[0, 0, 1], [-1, 0, 0], [0, -1, 0]]
    cam[:, 2, 3] = 1.5
    return {"meta": {"n_obs": 2, "n_fut": 2, "step_s": 0.5}, "T_cur_ego": T, "T_ego_cam": cam,
            "agents": {"boxes": boxes, "valid": valid, "track_ids": np.array(["a", "b", "c"]),
                       "categories": np.array(["vehicle"] * 3)}}


def test_movers_are_the_moving_boxes_at_the_frames_box_time():
    from gwdata.validate.scan import _movers

    th = thresholds_for("lidar")
    clip = _mover_clip()
    assert _movers(clip, 0, th) is None  # a past frame: no boxes at its time
    T, boxes = _movers(clip, 1, th)  # the current frame: box slot 0; the parked box stays
    assert np.allclose(T, clip["T_cur_ego"][1] @ clip["T_ego_cam"][1])
    assert boxes[:, 0].tolist() == [10.0]
    T, boxes = _movers(clip, 3, th)  # 1 s later: slot 2 (the moving box at 20 m), where the once-seen box counts
    assert np.allclose(T, clip["T_cur_ego"][3] @ clip["T_ego_cam"][3])  # as moving and the parked one stays out
    assert sorted(boxes[:, 0].tolist()) == [20.0, 30.0]


def test_moving_boxes_leave_both_curves_and_the_frame_keeps_its_weight():
    rng = np.random.default_rng(3)
    H, W = 120, 240
    image = (rng.random((H, W)) * 255).astype(np.uint8)
    # two depth edges on every scan line, at x = 60 and x = 180, with no returns in between to pair across
    depth = np.zeros((H, W), np.float32)
    depth[::8, 0:110:3], depth[::8, 60:110:3] = 10.0, 30.0
    depth[::8, 132::3], depth[::8, 180::3] = 10.0, 30.0
    right = depth.copy()
    right[:, :120] = 0.0
    K = np.array([[200.0, 0, W / 2], [0, 200.0, H / 2], [0, 0, 1]])
    M = np.eye(4)
    M[2, 3] = -5.0  # 10 m/s forward over 0.5 s
    th = thresholds_for("lidar")
    g0, t0, n0 = alignment.frame_scores(image, depth, K, "lidar", th, (M, 0.5))
    g_r, t_r, n_r = alignment.frame_scores(image, right, K, "lidar", th, (M, 0.5))
    # a mover around the left edge's points (x = -3 m at 10 m in this camera), its margin short of the right's
    # (x = +3 m), given in an ego frame (FLU, the camera 1.5 m up) that T_box_cam maps the camera into
    T_box_cam = np.array([[0.0, 0, 1, 0], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1]])
    left = (T_box_cam, np.array([[10.0, 3.0, 1.5, 2.0, 2.0, 100.0, 0.0]]))
    g, t, n = alignment.frame_scores(image, depth, K, "lidar", th, (M, 0.5), movers=left)
    assert n == n0 == 2 * n_r > 0  # the frame keeps the weight of all its points ...
    assert np.allclose(g, g_r * n / n_r) and np.allclose(t, t_r * n / n_r)  # ... scored on the still ones
    assert not np.allclose(g, g0)
    everything = (np.eye(4), np.array([[0.0, 0.0, 10.0, 100.0, 100.0, 100.0, 0.0]]))
    g1, t1, n1 = alignment.frame_scores(image, depth, K, "lidar", th, (M, 0.5), movers=everything)
    assert n1 == n0 and np.array_equal(g1, g0) and not np.any(t1)  # only movers: no time evidence
    elsewhere = (np.eye(4), np.array([[0.0, 0.0, 500.0, 1.0, 1.0, 1.0, 0.0]]))
    g2, t2, _ = alignment.frame_scores(image, depth, K, "lidar", th, (M, 0.5), movers=elsewhere)
    assert np.array_equal(g2, g0) and np.array_equal(t2, t0)


def test_the_lidar_edge_score_minimum_is_lower_below_400_px():
    from gwdata.validate.findings import FAIL, PASS, WARN

    th = thresholds_for("lidar")

    def verdict(contrast, width, offset=0.0, beats=0.3):
        p = alignment.PooledEstimate(camera="CAM_FRONT", scenes=1, unit="blocks", time_offset=offset,
                                     time_ci=(offset - 0.005, offset + 0.005), time_beats_zero=beats,
                                     time_interior=True, time_points=250, points=250, frames=40, contrast=contrast)
        return alignment.pooled_verdict(p, th, width)[0]

    # a clean 224-wide scene's lowest measured edge score (1.54) passes there, and would warn at 518
    assert verdict(1.54, 224) == PASS and verdict(1.54, 518) == WARN
    assert verdict(1.10, 224) == FAIL and verdict(1.25, 518) == FAIL
    # the time offset threshold: 15 ms, judged with the paired test
    assert verdict(2.0, 518, 0.016, 0.99) == FAIL and verdict(2.0, 518, 0.016, 0.90) == WARN
    assert verdict(2.0, 518, 0.011, 0.99) == PASS

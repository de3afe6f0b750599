"""The conversion hot path: reduced JPEG decoding, BGR end to end, fused projection, raw dense-depth masking,
the edge-aware depth resampler, the projection's own depth-check counts, the in-range PNG path, one BLAS thread.

Each fast path is checked against the plain computation it replaces (full decode + area resize, RGB round
trip, transform then project, mask then resample, the per-pixel resampling formula, counting the points, the
general quantisation), so a speed-up cannot silently change the output.
"""

import cv2
import numpy as np
import pytest
from threadpoolctl import threadpool_info

from gwdata import clip as clipfmt
from gwdata import geometry, imaging
from gwdata.errors import BadInput
from gwdata.sources.base import Source
from gwdata.sources.dgp import read_bgr

K_NUS = np.array([[1266.42, 0.0, 816.27], [0.0, 1266.42, 491.51], [0.0, 0.0, 1.0]])


def _scene_image(h, w, seed=0):
    """Textured BGR test image: smooth gradients, sinusoids at several scales and hard-edged boxes."""
    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    img = np.zeros((h, w, 3))
    for c in range(3):
        img[..., c] = 110 + 50 * np.sin(x / (23 + 7 * c) + y / 41) + 30 * np.cos(y / (9 + 3 * c) - x / 57)
    for _ in range(25):
        x0, y0 = rng.integers(0, w - w // 8), rng.integers(0, h - h // 8)
        img[y0:y0 + rng.integers(2, h // 8), x0:x0 + rng.integers(2, w // 8)] = rng.integers(0, 255, 3)
    return np.clip(img, 0, 255).astype(np.uint8)


def _psnr(a, b):
    return 10 * np.log10(255.0 ** 2 / np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))


BLOBS = [(400.3, 300.7), (1200.6, 600.2), (800.0, 450.0), (200.2, 150.9), (1400.8, 800.1)]


def _blob_image(h, w):
    """Gaussian blobs (sigma 14 px) centred at sub-pixel BLOBS positions, BGR uint8."""
    y, x = np.mgrid[0:h, 0:w]
    g = sum(250 * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * 14.0 ** 2)) for cx, cy in BLOBS)
    return np.repeat(g[..., None], 3, axis=2).astype(np.uint8)


def _blob_error(img, plan):
    """Mean (x, y) offset in output pixels of the blobs' centroids from where the plan maps their centres."""
    x0, y0, wc, hc = plan.crop
    H, W = plan.out_hw
    g = img[..., 0].astype(np.float64)
    err = []
    for cx, cy in BLOBS:
        px, py = (cx - x0 + 0.5) * W / wc - 0.5, (cy - y0 + 0.5) * H / hc - 0.5
        xi, yi, R = int(round(px)), int(round(py)), 6
        win = g[yi - R:yi + R + 1, xi - R:xi + R + 1]
        win = win - win.min()
        yy, xx = np.mgrid[yi - R:yi + R + 1, xi - R:xi + R + 1]
        err.append(((win * xx).sum() / win.sum() - px, (win * yy).sum() / win.sum() - py))
    return np.abs(np.mean(err, axis=0))


@pytest.fixture(scope="module")
def nus_jpeg(tmp_path_factory):
    path = tmp_path_factory.mktemp("hot") / "frame.jpg"
    ok, buf = cv2.imencode(".jpg", _scene_image(900, 1600), [cv2.IMWRITE_JPEG_QUALITY, 90])
    path.write_bytes(buf.tobytes())
    return path


@pytest.fixture(scope="module")
def blob_jpeg(tmp_path_factory):
    path = tmp_path_factory.mktemp("hot") / "blobs.jpg"
    ok, buf = cv2.imencode(".jpg", _blob_image(900, 1600), [cv2.IMWRITE_JPEG_QUALITY, 98])
    path.write_bytes(buf.tobytes())
    return path


def test_jpeg_reduction_leaves_a_downscale():
    assert imaging.jpeg_reduction((900, 1600), imaging.plan_output(K_NUS, (900, 1600), width=518)) == 2
    assert imaging.jpeg_reduction((900, 1600), imaging.plan_output(K_NUS, (900, 1600), width=224)) == 4
    assert imaging.jpeg_reduction((900, 1600), imaging.plan_output(K_NUS, (900, 1600), width=1000)) == 1
    assert imaging.jpeg_reduction((900, 1600), imaging.plan_output(K_NUS, (900, 1600), native=True)) == 1
    for width in (100, 224, 300, 518, 700):
        plan = imaging.plan_output(K_NUS, (900, 1600), width=width)
        r = imaging.jpeg_reduction((900, 1600), plan)
        x0, y0, wc, hc = plan.crop
        assert wc / r >= plan.out_hw[1] and hc / r >= plan.out_hw[0]  # never an upscale after the reduction
        assert r == 8 or wc / (2 * r) < plan.out_hw[1] or hc / (2 * r) < plan.out_hw[0]  # the largest such r
    assert imaging.reduced_hw((900, 1600), 4) == (225, 400)
    assert imaging.reduced_hw((1081, 1921), 2) == (541, 961)  # libjpeg rounds up


@pytest.mark.parametrize("width", [518, 300, 224])
def test_reduced_decode_matches_full_decode(nus_jpeg, blob_jpeg, width):
    plan = imaging.plan_output(K_NUS, (900, 1600), width=width)
    full, r1 = Source.read_image_bgr(nus_jpeg)
    ref = imaging.resample_image(full, plan)
    r = imaging.jpeg_reduction((900, 1600), plan)
    small, applied = Source.read_image_bgr(nus_jpeg, r)
    assert r1 == 1 and applied == r > 1 and small.shape[:2] == imaging.reduced_hw((900, 1600), r)
    out = imaging.resample_image(small, plan, reduce=r)
    assert out.shape == ref.shape and out.flags.c_contiguous
    # closer to the full-resolution result than the stored JPEG q95 round trip is, and on the same pixel grid
    q95 = cv2.imdecode(np.frombuffer(clipfmt.encode_jpeg_bgr(ref), np.uint8), cv2.IMREAD_COLOR)
    assert _psnr(ref, out) > 38.0
    assert _psnr(ref, out) > _psnr(ref, q95) - 1.0
    # the same output grid: sub-pixel blob centres land where the plan maps them, at full and reduced scale
    full_b = imaging.resample_image(Source.read_image_bgr(blob_jpeg)[0], plan)
    red_b = imaging.resample_image(Source.read_image_bgr(blob_jpeg, r)[0], plan, reduce=r)
    assert np.all(_blob_error(full_b, plan) < 0.05) and np.all(_blob_error(red_b, plan) < 0.05)


def test_reduced_undistortion_matches_full(nus_jpeg, blob_jpeg):
    dist = np.array([-0.12, 0.05, 0.001, -0.0005, 0.0])
    plan = imaging.plan_output(K_NUS, (900, 1600), width=518)
    full, _ = Source.read_image_bgr(nus_jpeg)
    small, r = Source.read_image_bgr(nus_jpeg, 2)
    und = imaging.Undistorter()
    ref, out = und(full, K_NUS, dist, plan), und(small, K_NUS, dist, plan, reduce=r)
    inner = (slice(20, -20), slice(20, -20))  # the border falls outside the distorted image either way
    assert _psnr(ref[inner], out[inner]) > 38.0
    full_b, red_b = Source.read_image_bgr(blob_jpeg)[0], Source.read_image_bgr(blob_jpeg, r)[0]
    und = imaging.Undistorter()
    # the blobs move under undistortion, but to the same place from either scale (whole-image centroid)
    a, b = und(full_b, K_NUS, dist, plan), und(red_b, K_NUS, dist, plan, reduce=r)
    ga, gb = a[..., 0].astype(np.float64), b[..., 0].astype(np.float64)
    yy, xx = np.mgrid[0:a.shape[0], 0:a.shape[1]]
    ca = np.array([(ga * xx).sum(), (ga * yy).sum()]) / ga.sum()
    cb = np.array([(gb * xx).sum(), (gb * yy).sum()]) / gb.sum()
    assert np.all(np.abs(ca - cb) < 0.05)


def test_read_image_is_the_rgb_side_of_read_image_bgr(nus_jpeg, tmp_path):
    bgr, r = Source.read_image_bgr(nus_jpeg)
    rgb = Source.read_image(nus_jpeg)
    assert r == 1 and rgb.flags.c_contiguous and np.array_equal(rgb, bgr[..., ::-1])
    png = tmp_path / "a.png"
    png.write_bytes(cv2.imencode(".png", bgr[:64, :80])[1].tobytes())
    img, r = Source.read_image_bgr(png, 4)  # only JPEGs reduce
    assert r == 1 and img.shape == (64, 80, 3)
    assert clipfmt.encode_jpeg_bgr(bgr[:64, :80]) == clipfmt.encode_jpeg(rgb[:64, :80])


def test_dgp_png_reader_drops_alpha_in_the_decoder(tmp_path):
    bgra = np.dstack([_scene_image(48, 64, 1), np.full((48, 64), 77, np.uint8)])
    p = tmp_path / "rgba.png"
    p.write_bytes(cv2.imencode(".png", bgra)[1].tobytes())
    assert np.array_equal(read_bgr(p), bgra[..., :3])
    g = tmp_path / "gray.png"
    g.write_bytes(cv2.imencode(".png", bgra[..., 0])[1].tobytes())
    assert np.array_equal(read_bgr(g), np.repeat(bgra[..., :1], 3, axis=2))
    d = tmp_path / "deep.png"
    d.write_bytes(cv2.imencode(".png", np.zeros((8, 8, 3), np.uint16))[1].tobytes())
    with pytest.raises(BadInput, match="16-bit"):
        read_bgr(d)


def test_fused_projection_equals_transform_then_project():
    rng = np.random.default_rng(3)
    pts = rng.uniform([-40, -40, -3], [80, 40, 5], (20000, 3))
    pts[:5] = [[np.nan, 0, 1], [0, np.inf, 0], [1e3, 0, 0], [-np.inf, 1, 1], [5, 0, np.nan]]
    T = geometry.make_se3(geometry.quat_wxyz_to_matrix([0.5, -0.5, 0.5, -0.5]), [0.2, 1.5, -0.4])  # FLU -> cam
    plan = imaging.plan_output(K_NUS, (900, 1600), width=518)
    finite = np.isfinite(pts).all(axis=1)
    ref = geometry.project_to_depth(geometry.transform_points(T, pts[finite]), plan.K_out, plan.out_hw, 1.0, 80.0)
    with np.errstate(all="raise"):  # dropping non-finite points raises no floating-point warning
        fused = geometry.project_to_depth(pts, plan.K_out, plan.out_hw, 1.0, 80.0, T_cam_points=T)
    assert np.count_nonzero(ref) > 1000 and np.array_equal(ref, fused)


def test_raw_depth_masking_equals_masking_first():
    rng = np.random.default_rng(5)
    raw = rng.uniform(0.5, 300, (120, 160)).astype(np.float32)
    raw[rng.random(raw.shape) < 0.05] = np.nan
    raw[rng.random(raw.shape) < 0.05] = np.inf
    raw[rng.random(raw.shape) < 0.05] = -2
    raw[40:60, 50:90] = 7.0  # a flat patch: bilinear inside
    K = np.array([[120.0, 0, 79.3], [0, 120.0, 60.2], [0, 0, 1]])
    masked = np.where(np.isfinite(raw) & (raw > 0) & (raw <= 150), raw, 0).astype(np.float32)
    before = raw.copy()
    for plan in (imaging.plan_output(K, raw.shape, width=112), imaging.plan_output(K, raw.shape, native=True),
                 imaging.plan_output(K, raw.shape, size=(224, 126))):
        a = imaging.resample_depth(masked, plan)
        b = imaging.resample_depth(raw, plan, max_depth=150)
        assert a.dtype == b.dtype == np.float32 and np.array_equal(a, b)
    np.testing.assert_array_equal(raw, before)  # the input is never modified


def test_depth_png_bytes_do_not_depend_on_the_input_dtype():
    rng = np.random.default_rng(7)
    d = rng.uniform(0, 200, (30, 40)).astype(np.float32)
    d[0, :4] = [np.nan, np.inf, -1, 0]
    assert clipfmt.encode_depth_png(d) == clipfmt.encode_depth_png(d.astype(np.float64))
    back = clipfmt.decode_depth_png(clipfmt.encode_depth_png(d))
    ok = np.isfinite(d) & (d > 0)
    assert np.all(back[~ok] == 0)
    assert np.max(np.abs(back[ok] - d[ok])) <= clipfmt.DEPTH_TOLERANCE_M + 1e-6
    with pytest.raises(ValueError, match="cannot be stored"):
        clipfmt.encode_depth_png(np.full((2, 2), 300.0, np.float32))


def test_reduced_undistortion_blends_no_border_where_the_valid_mask_says_valid(tmp_path):
    from gwdata import undistorted_region

    pincushion = np.array([0.15, 0.02, 0.0, 0.0, 0.0])
    plan = imaging.plan_output(K_NUS, (900, 1600), width=224)
    path = tmp_path / "white.jpg"
    path.write_bytes(cv2.imencode(".jpg", np.full((900, 1600, 3), 255, np.uint8))[1].tobytes())
    r = imaging.jpeg_reduction((900, 1600), plan)
    img, applied = Source.read_image_bgr(path, r)
    out = imaging.Undistorter()(img, K_NUS, pincushion, plan, reduce=applied)
    mask = undistorted_region.valid_mask(K_NUS, pincushion, plan, (900, 1600),
                                         imaging.Undistorter.oversample_for(applied), reduce=applied)
    assert applied > 1 and 0.5 < mask.mean() < 1.0
    assert out[mask].min() >= 250 and (out[~mask].min(axis=-1) < 250).mean() > 0.99


def _resample_reference(d, plan, edge_ratio=1.05, max_depth=150.0):
    """The resampling rule pixel by pixel: bilinear where the 2x2 neighbours are valid and within edge_ratio,
    else the nearest neighbour; invalid (non-finite, <= 0, > max_depth) samples are 0."""
    d = np.where(np.isfinite(d) & (d > 0) & (d <= max_depth), d, 0).astype(np.float64)
    x0, y0, wc, hc = plan.crop
    H, W = plan.out_hw
    out = np.zeros((H, W))
    smooth = np.zeros((H, W), bool)
    for y in range(H):
        v = min(max((y + 0.5) * hc / H - 0.5 + y0, 0), d.shape[0] - 1)
        iv = int(np.floor(v))
        jv = min(iv + 1, d.shape[0] - 1)
        for x in range(W):
            u = min(max((x + 0.5) * wc / W - 0.5 + x0, 0), d.shape[1] - 1)
            iu = int(np.floor(u))
            ju = min(iu + 1, d.shape[1] - 1)
            q = d[[iv, iv, jv, jv], [iu, ju, iu, ju]]
            if q.min() > 0 and q.max() <= q.min() * edge_ratio:
                fu, fv = u - iu, v - iv
                out[y, x] = (1 - fv) * ((1 - fu) * q[0] + fu * q[1]) + fv * ((1 - fu) * q[2] + fu * q[3])
                smooth[y, x] = True
            else:
                out[y, x] = d[jv if round(v) != iv else iv, ju if round(u) != iu else iu]
    return out, smooth


@pytest.mark.parametrize("native_hw,size,path", [((90, 160), (112, 56), "window"),    # mild downscale
                                                 ((300, 480), (112, 56), "corners"),  # strong reduction
                                                 ((40, 64), (112, 56), "corners")])   # upscale
def test_depth_resampler_paths_follow_the_per_pixel_rule(native_hw, size, path):
    rng = np.random.default_rng(11)
    h, w = native_hw
    y, x = np.mgrid[0:h, 0:w]
    raw = (8 + 0.05 * x + 0.03 * y).astype(np.float32)  # smooth ground: bilinear
    raw[(x // 9 + y // 7) % 5 == 0] = 40.0               # hard edges: nearest
    raw[rng.random(raw.shape) < 0.03] = np.nan
    raw[rng.random(raw.shape) < 0.02] = 400.0            # beyond max_depth
    raw[rng.random(raw.shape) < 0.02] = -1.0
    K = np.array([[0.8 * w, 0, 0.52 * w], [0, 0.8 * w, 0.47 * h], [0, 0, 1]])
    plan = imaging.plan_output(K, raw.shape, size=size)
    g = imaging._depth_grid(raw.shape, tuple(plan.crop), tuple(plan.out_hw))
    assert (g["window"] is not None) == (path == "window")
    want, smooth = _resample_reference(raw, plan)
    got = imaging.resample_depth(raw, plan, max_depth=150.0)
    assert got.dtype == np.float32 and 0.2 < smooth.mean() < 0.9
    np.testing.assert_array_equal(got[~smooth], want[~smooth].astype(np.float32))  # nearest: exact
    np.testing.assert_allclose(got[smooth], want[smooth], rtol=3e-7, atol=0)      # bilinear: to an ulp


def test_projection_counts_what_the_depth_check_needs():
    rng = np.random.default_rng(4)
    pts = rng.uniform([-30, -10, -20], [30, 10, 200], (30000, 3))
    pts[:3] = [[np.nan, 0, 5], [0, 0, np.inf], [0, 0, 0]]
    K, hw = np.array([[200.0, 0, 111.5], [0, 200.0, 62.5], [0, 0, 1]]), (126, 224)
    depth, seen = geometry.project_to_depth_counted(pts, K, hw, 2.0, 120.0)
    np.testing.assert_array_equal(depth, geometry.project_to_depth(pts, K, hw, 2.0, 120.0))
    with np.errstate(invalid="ignore", divide="ignore"):
        z = pts[:, 2]
        u, v = np.rint(pts[:, 0] * 200 / z + 111.5), np.rint(pts[:, 1] * 200 / z + 62.5)
        in_view = np.isfinite(pts).all(axis=1) & (z > 0) & (u >= 0) & (u < 224) & (v >= 0) & (v < 126)
    kept = in_view & (z >= 2.0) & (z <= 120.0)
    assert seen.in_view == np.count_nonzero(in_view) > 1000
    assert seen.kept == np.count_nonzero(kept) < seen.in_view
    assert seen.median_in_view() == pytest.approx(float(np.median(z[in_view])))
    empty = geometry.project_to_depth_counted(pts[pts[:, 2] < 0], K, hw)[1]
    assert (empty.in_view, empty.kept) == (0, 0) and np.isnan(empty.median_in_view())


def test_in_range_depth_png_takes_the_plain_quantisation():
    rng = np.random.default_rng(8)
    d = rng.uniform(1, 150, (60, 80)).astype(np.float32)
    d[rng.random(d.shape) < 0.5] = 0
    d[0, 0] = clipfmt.MAX_STORED_DEPTH  # the top of the range is in range
    q = np.rint(d.astype(np.float64) * clipfmt.DEPTH_SCALE).astype(np.uint16)
    assert np.array_equal(clipfmt.decode_depth_png(clipfmt.encode_depth_png(d)) * clipfmt.DEPTH_SCALE, q)
    assert clipfmt.encode_depth_png(d) == clipfmt.encode_depth_png(d.astype(np.float64))


def test_conversion_runs_blas_single_threaded(monkeypatch, tmp_path):
    from gwdata import convert as runner
    from gwdata.threads import one_blas_thread

    seen = []
    monkeypatch.setattr(runner, "convert_scene", lambda job: seen.append(
        [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]) or {"status": "skipped",
                                                                                       "scene": "x", "clips": 0})
    runner._run_jobs([{"scene": "x"}], 1, False, runner.Summary(), {})
    assert seen and all(n == [1] * len(n) for n in seen)
    with one_blas_thread():
        assert all(i["num_threads"] == 1 for i in threadpool_info() if i["user_api"] == "blas")


def test_jpeg_decoders_pair_with_the_encoders_in_each_channel_order():
    rgb = cv2.cvtColor(_scene_image(126, 224, seed=2), cv2.COLOR_BGR2RGB)
    data = clipfmt.encode_jpeg(rgb)
    assert data == clipfmt.encode_jpeg_bgr(np.ascontiguousarray(rgb[..., ::-1]))
    back = clipfmt.decode_jpeg(data)
    assert back.flags.c_contiguous and np.array_equal(back, clipfmt.decode_jpeg_bgr(data)[..., ::-1])
    assert np.mean(np.abs(back.astype(int) - rgb)) < 3


def test_grey_jpeg_decode_and_header_shape_serve_the_validator():
    bgr = _scene_image(126, 224, seed=3)
    data = clipfmt.encode_jpeg_bgr(bgr)
    grey = clipfmt.decode_jpeg_grey(data)
    want = cv2.cvtColor(clipfmt.decode_jpeg_bgr(data), cv2.COLOR_BGR2GRAY).astype(int)
    assert grey.shape == (126, 224) and np.abs(grey.astype(int) - want).max() <= 1
    assert imaging.jpeg_shape(data) == (126, 224, 3)
    ok, progressive = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
    assert imaging.jpeg_shape(progressive.tobytes()) == (126, 224, 3)
    ok, one = cv2.imencode(".jpg", bgr[..., 0])
    assert imaging.jpeg_shape(one.tobytes()) == (126, 224, 1)
    assert imaging.jpeg_shape(b"\x89PNG\r\n\x1a\n") is None
    assert imaging.jpeg_shape(data[:20]) is None  # truncated before the frame header
    with pytest.raises(ValueError):
        clipfmt.decode_jpeg_grey(b"not a jpeg")


def test_own_npz_reader_equals_np_load_and_falls_back_for_other_npz():
    import io
    import zipfile
    arrays = {"rel_pose": np.random.default_rng(1).random((8, 4, 4)), "valid": np.array([True, False, True]),
              "track_ids": np.array(["a", "bcd"]), "boxes": np.zeros((0, 7), np.float32),
              "count": np.arange(12, dtype=np.int64).reshape(3, 4), "scalar": np.float32(2.5).reshape(()),
              "strided": np.arange(20.0).reshape(4, 5)[:, ::2]}
    data = clipfmt.encode_npz(arrays)
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        want = {k: z[k] for k in z.files}
    got = clipfmt._decode_own_npz(data)  # the fast path itself, not its fallback
    assert list(got) == list(want)
    for k in want:
        assert got[k].dtype == want[k].dtype and got[k].shape == want[k].shape and np.array_equal(got[k], want[k])
        assert got[k].shape == np.shape(arrays[k]) and np.array_equal(got[k], arrays[k])  # the round trip itself
        assert got[k].flags.writeable and got[k].flags.owndata
    buf = io.BytesIO()
    np.savez(buf, **arrays)  # zipfile's layout (zip64 extras): read by np.load
    with pytest.raises(clipfmt._NotOwnLayout):
        clipfmt._decode_own_npz(buf.getvalue())
    assert all(np.array_equal(clipfmt.decode_npz(buf.getvalue())[k], arrays[k]) for k in arrays)
    bad = bytearray(data)
    bad[120] ^= 1  # inside the first member: its CRC no longer matches
    with pytest.raises(zipfile.BadZipFile):
        clipfmt.decode_npz(bytes(bad))


def test_finite_pose_check_keeps_allclose_tolerances():
    rng = np.random.default_rng(9)
    for k in range(600):
        q = rng.normal(size=4)
        T = geometry.make_se3(geometry.quat_wxyz_to_matrix(q / np.linalg.norm(q)), rng.normal(size=3) * 100)
        i, j = rng.integers(0, 4, 2)
        T[i, j] += rng.choice([0, 5e-7, 9e-7, 1.2e-6, 5e-6, 1.05e-5, 1.2e-5, 1e-3]) * rng.choice([-1, 1])
        if k % 7 == 0:
            T[:3, :3] *= -1  # a reflection
        R = T[:3, :3]
        want = bool(np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.allclose(T[3], [0, 0, 0, 1])
                    and np.linalg.det(R) > 0)
        assert geometry.is_finite_pose(T) == want

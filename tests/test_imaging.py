"""Output planning (centring crop, sizes), undistortion onto the output grid, edge-aware depth resampling."""

import cv2
import numpy as np
import pytest

from gwdata import imaging


def K_of(fx, cx, cy):
    return np.array([[fx, 0, cx], [0, fx, cy], [0, 0, 1.0]])


@pytest.mark.parametrize("hw,cx,cy", [((900, 1600), 816.267, 491.507), ((1080, 1920), 960.0, 560.0),
                                      ((480, 640), 319.5, 239.5), ((1024, 2048), 1096.98, 513.137)])
def test_default_plan_centres_the_principal_point(hw, cx, cy):
    p = imaging.plan_output(K_of(1000.0, cx, cy), hw)
    H, W = p.out_hw
    assert W == 518 and H % 14 == 0
    # centred to within half a native pixel (integer crop), expressed in output pixels
    sx = W / p.crop[2]
    assert abs(p.K_out[0, 2] - (W - 1) / 2) <= 0.5 * sx + 1e-9
    assert abs(p.K_out[1, 2] - (H - 1) / 2) <= 0.5 * (H / p.crop[3]) + 1e-9
    x0, y0, wc, hc = p.crop
    assert 0 <= x0 and x0 + wc <= hw[1] and 0 <= y0 and y0 + hc <= hw[0]
    assert abs(wc / hc - W / H) < 0.01  # aspect kept to within a pixel of rounding


def test_fixed_size_and_native():
    K = K_of(1266.4, 816.267, 491.507)
    p = imaging.plan_output(K, (900, 1600), size=(112, 56))
    assert p.out_hw == (56, 112) and abs(p.crop[2] / p.crop[3] - 2.0) < 0.01
    n = imaging.plan_output(K, (900, 1600), native=True)
    assert n.out_hw == (n.crop[3], n.crop[2]) and np.allclose(n.K_out[0, 0], 1266.4)
    with pytest.raises(ValueError, match="outside"):
        imaging.plan_output(K_of(1000, 1700.0, 400.0), (900, 1600))


def test_plan_intrinsics_project_like_the_resampled_image():
    """A 3-D point lands where the plan's K_out says after the crop + resize actually applied."""
    K = K_of(800.0, 401.3, 299.7)
    p = imaging.plan_output(K, (600, 800), width=140)
    img = np.zeros((600, 800, 3), np.uint8)
    X = np.array([0.7, -0.4, 5.0])
    u, v = (K @ X)[:2] / X[2]
    cv2.circle(img, (int(round(u)), int(round(v))), 12, (255, 255, 255), -1)
    out = imaging.resample_image(img, p).astype(float)[..., 0]
    vv, uu = np.mgrid[0:out.shape[0], 0:out.shape[1]]
    cu, cv_ = (out * uu).sum() / out.sum(), (out * vv).sum() / out.sum()
    u2, v2 = (p.K_out @ X)[:2] / X[2]
    assert abs(cu - u2) < 0.3 and abs(cv_ - v2) < 0.3


def test_undistorter_without_distortion_matches_plain_resample():
    rng = np.random.default_rng(0)
    img = cv2.GaussianBlur(rng.integers(0, 255, (300, 400, 3), dtype=np.uint8), (0, 0), 3)
    K = K_of(350.0, 200.2, 149.6)
    p = imaging.plan_output(K, (300, 400), width=98)
    a = imaging.Undistorter()(img, K, np.zeros(5), p).astype(float)
    b = imaging.resample_image(img, p).astype(float)
    assert np.abs(a - b).mean() < 2.0


def test_undistorter_straightens_lines():
    """Points of a straight 3-D line, distorted into the source, come back on a straight line."""
    K = K_of(500.0, 319.5, 239.5)
    dist = np.array([-0.3, 0.1, 0.0, 0.0, 0.0])
    X = np.stack([np.linspace(-1.5, 1.5, 40), np.full(40, 0.9), np.full(40, 3.0)], 1)
    img_pts, _ = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, dist)
    img = np.zeros((480, 640, 3), np.uint8)
    for q in img_pts.reshape(-1, 2):
        cv2.circle(img, (int(round(q[0])), int(round(q[1]))), 3, (255, 255, 255), -1)
    p = imaging.plan_output(K, (480, 640), native=True)
    und = imaging.Undistorter()(img, K, dist, p)[..., 0].astype(float)
    want = (p.K_out @ X.T).T
    want = want[:, :2] / want[:, 2:]
    assert np.ptp(want[:, 1]) < 1e-9  # the undistorted line is horizontal
    rows = np.nonzero(und.sum(axis=1) > 0)[0]
    assert abs(np.average(np.arange(und.shape[0]), weights=und.sum(axis=1)) - want[0, 1]) < 1.0
    assert rows.max() - rows.min() < 10  # no barrel curve left


def test_resample_depth_does_not_blend_across_edges():
    d = np.full((40, 40), 10.0, np.float32)
    d[:, 20:] = 50.0
    d[:5, :5] = 0  # invalid
    p = imaging.OutputPlan(crop=(0, 0, 40, 40), out_hw=(28, 28), K_out=np.eye(3))
    out = imaging.resample_depth(d, p)
    assert set(np.unique(out)) <= {0.0, 10.0, 50.0}
    ramp = np.tile(np.linspace(5, 6, 40, dtype=np.float32), (40, 1))
    smooth = imaging.resample_depth(ramp, p)
    u = (np.arange(28) + 0.5) * 40 / 28 - 0.5
    np.testing.assert_allclose(smooth[10], np.interp(u, np.arange(40), ramp[0]), atol=1e-4)

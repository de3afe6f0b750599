"""Tests for gwdata.geometry against independent oracles (SciPy, pyquaternion, OpenCV, NumPy, hand maths).

No test checks a function against itself: every expected value comes from a third-party library, a brute-force
loop written here, or a hand-computed number.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from pyquaternion import Quaternion
from scipy.spatial.transform import Rotation

from gwdata import geometry as g

RNG_SEED = 12345


@pytest.fixture
def rng():
    return np.random.default_rng(RNG_SEED)


def _random_quats_xyzw(rng, n):
    return Rotation.random(n, random_state=rng).as_quat()  # SciPy: scalar-last, unit


def _same_up_to_sign(a, b, atol=1e-12):
    a, b = np.asarray(a), np.asarray(b)
    return np.allclose(a, b, atol=atol) or np.allclose(a, -b, atol=atol)


def _rigid(rng, n=None):
    """Random rigid transforms built with SciPy (R) and a plain 4x4 fill-in."""
    shape = () if n is None else (n,)
    R = Rotation.random(int(np.prod(shape)) if shape else 1, random_state=rng).as_matrix().reshape(shape + (3, 3))
    t = rng.normal(scale=10.0, size=shape + (3,))
    T = np.zeros(shape + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


# --------------------------------------------------------------------------------------------------------------
# Quaternions


class TestQuaternionToMatrix:
    def test_xyzw_matches_scipy(self, rng):
        q = _random_quats_xyzw(rng, 200)
        np.testing.assert_allclose(g.quat_xyzw_to_matrix(q), Rotation.from_quat(q).as_matrix(), atol=1e-12)

    def test_wxyz_matches_scipy_and_pyquaternion(self, rng):
        q_xyzw = _random_quats_xyzw(rng, 100)
        q_wxyz = q_xyzw[:, [3, 0, 1, 2]]
        R = g.quat_wxyz_to_matrix(q_wxyz)
        np.testing.assert_allclose(R, Rotation.from_quat(q_xyzw).as_matrix(), atol=1e-12)
        for Ri, qi in zip(R, q_wxyz):
            np.testing.assert_allclose(Ri, Quaternion(*qi).rotation_matrix, atol=1e-12)

    def test_q_and_minus_q_same_matrix(self, rng):
        q = _random_quats_xyzw(rng, 50)
        np.testing.assert_allclose(g.quat_xyzw_to_matrix(q), g.quat_xyzw_to_matrix(-q), atol=1e-12)
        qw = q[:, [3, 0, 1, 2]]
        np.testing.assert_allclose(g.quat_wxyz_to_matrix(qw), g.quat_wxyz_to_matrix(-qw), atol=1e-12)

    def test_non_normalised_input(self, rng):
        q = _random_quats_xyzw(rng, 50)
        scale = rng.uniform(0.01, 100.0, size=(50, 1))
        expected = Rotation.from_quat(q).as_matrix()
        np.testing.assert_allclose(g.quat_xyzw_to_matrix(q * scale), expected, atol=1e-12)
        np.testing.assert_allclose(g.quat_wxyz_to_matrix((q * scale)[:, [3, 0, 1, 2]]), expected, atol=1e-12)
        # single, hand-made non-unit quaternion: 90 degrees about z, w = z = 3
        np.testing.assert_allclose(g.quat_wxyz_to_matrix([3.0, 0, 0, 3.0]),
                                   [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-15)

    def test_batched_shapes(self, rng):
        q = _random_quats_xyzw(rng, 24).reshape(2, 3, 4, 4)
        R = g.quat_xyzw_to_matrix(q)
        assert R.shape == (2, 3, 4, 3, 3) and R.dtype == np.float64
        np.testing.assert_allclose(R.reshape(-1, 3, 3), Rotation.from_quat(q.reshape(-1, 4)).as_matrix(),
                                   atol=1e-12)
        assert g.quat_wxyz_to_matrix([1.0, 0, 0, 0]).shape == (3, 3)

    @pytest.mark.parametrize("bad", [[0.0, 0, 0, 0], [np.nan, 0, 0, 1], [1.0, np.inf, 0, 0], [1e-14, 0, 0, 0]])
    def test_degenerate_raises(self, bad):
        with pytest.raises(ValueError):
            g.quat_wxyz_to_matrix(bad)
        with pytest.raises(ValueError):
            g.quat_xyzw_to_matrix(bad)

    def test_degenerate_in_batch_raises(self, rng):
        q = _random_quats_xyzw(rng, 5)
        q[3] = 0.0
        with pytest.raises(ValueError):
            g.quat_xyzw_to_matrix(q)


def _near_pi_rotations(rng):
    """Rotations at and near 180 degrees about coordinate and random axes (exercise every Shepperd branch)."""
    axes = [np.eye(3)[k] for k in range(3)] + list(rng.normal(size=(20, 3)))
    axes = [a / np.linalg.norm(a) for a in axes]
    angles = [np.pi, np.pi - 1e-9, np.pi - 1e-6, np.pi - 1e-3, np.pi - 0.3]
    rv = np.array([a * ang for a in axes for ang in angles])
    return Rotation.from_rotvec(rv)


class TestMatrixToQuat:
    def _check(self, R, rot, atol=1e-9):
        q_wxyz = g.matrix_to_quat_wxyz(R)
        q_xyzw = g.matrix_to_quat_xyzw(R)
        ref = rot.as_quat()  # xyzw
        assert np.all(q_wxyz[..., 0] >= 0) and np.all(q_xyzw[..., 3] >= 0)
        np.testing.assert_allclose(np.linalg.norm(q_wxyz, axis=-1), 1.0, atol=1e-12)
        np.testing.assert_allclose(q_xyzw, q_wxyz[..., [1, 2, 3, 0]], atol=0)
        for a, b in zip(q_xyzw.reshape(-1, 4), ref.reshape(-1, 4)):
            assert _same_up_to_sign(a, b, atol=atol), (a, b)
        # pyquaternion (w first) as the second oracle: q -> matrix reproduces R
        for qi, Ri in zip(q_wxyz.reshape(-1, 4), R.reshape(-1, 3, 3)):
            np.testing.assert_allclose(Quaternion(*qi).rotation_matrix, Ri, atol=1e-12)

    def test_random(self, rng):
        rot = Rotation.random(300, random_state=rng)
        self._check(rot.as_matrix(), rot, atol=1e-12)

    def test_near_180_degrees(self, rng):
        rot = _near_pi_rotations(rng)
        self._check(rot.as_matrix(), rot, atol=1e-9)

    def test_each_branch_exact_180(self):
        # 180 degrees about x, y, z: diag has one +1 and two -1, trace -1: branches 1, 2, 3
        for k, expected in enumerate(([0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1])):
            R = -np.eye(3)
            R[k, k] = 1.0
            q = g.matrix_to_quat_wxyz(R)
            assert _same_up_to_sign(q, expected, atol=1e-15)
        np.testing.assert_allclose(g.matrix_to_quat_wxyz(np.eye(3)), [1, 0, 0, 0], atol=0)
        np.testing.assert_allclose(g.matrix_to_quat_xyzw(np.eye(3)), [0, 0, 0, 1], atol=0)

    def test_w_nonnegative_for_negative_scalar_input(self, rng):
        # SciPy quats with w < 0 must come back with the sign flipped
        q = _random_quats_xyzw(rng, 100)
        q[q[:, 3] > 0] *= -1
        out = g.matrix_to_quat_xyzw(Rotation.from_quat(q).as_matrix())
        np.testing.assert_allclose(out, -q, atol=1e-12)

    def test_batched_shape(self, rng):
        rot = Rotation.random(12, random_state=rng)
        R = rot.as_matrix().reshape(3, 4, 3, 3)
        q = g.matrix_to_quat_wxyz(R)
        assert q.shape == (3, 4, 4)
        self._check(R, rot, atol=1e-12)
        assert g.matrix_to_quat_xyzw(np.eye(3)).shape == (4,)


def test_rotation_z_matches_scipy(rng):
    yaw = rng.uniform(-4, 4, size=(3, 5))
    ref = Rotation.from_euler("z", yaw.reshape(-1, 1)).as_matrix().reshape(3, 5, 3, 3)
    np.testing.assert_allclose(g.rotation_z(yaw), ref, atol=1e-12)
    # counter-clockwise seen from above: +x goes to +y at 90 degrees
    np.testing.assert_allclose(g.rotation_z(np.pi / 2) @ [1.0, 0, 0], [0, 1, 0], atol=1e-15)


# --------------------------------------------------------------------------------------------------------------
# Rigid transforms


class TestSE3:
    def test_make_se3_hand_built(self):
        R = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])
        t = np.array([1.0, 2.0, 3.0])
        expected = np.array([[0.0, -1, 0, 1], [1, 0, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]])
        T = g.make_se3(R, t)
        assert T.dtype == np.float64
        np.testing.assert_array_equal(T, expected)

    def test_make_se3_broadcast(self, rng):
        R = Rotation.random(5, random_state=rng).as_matrix()
        t = np.array([1.0, -2.0, 0.5])
        T = g.make_se3(R, t)
        assert T.shape == (5, 4, 4)
        for k in range(5):
            np.testing.assert_array_equal(T[k, :3, :3], R[k])
            np.testing.assert_array_equal(T[k, :3, 3], t)
            np.testing.assert_array_equal(T[k, 3], [0, 0, 0, 1])
        T2 = g.make_se3(np.eye(3), rng.normal(size=(2, 3, 3)))
        assert T2.shape == (2, 3, 4, 4)

    def test_invert_matches_linalg_inv(self, rng):
        T = _rigid(rng, 50)
        inv = g.invert_se3(T)
        np.testing.assert_allclose(inv, np.linalg.inv(T), atol=1e-10)
        np.testing.assert_allclose(inv @ T, np.broadcast_to(np.eye(4), T.shape), atol=1e-12)
        np.testing.assert_allclose(g.invert_se3(T[0]), np.linalg.inv(T[0]), atol=1e-10)
        assert g.invert_se3(T.reshape(5, 10, 4, 4)).shape == (5, 10, 4, 4)

    def test_transform_points_hand(self):
        # 90 degrees about z, then shift by (10, 0, 0)
        T = np.array([[0.0, -1, 0, 10], [1, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        pts = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1], [1, 2, 3]])
        expected = np.array([[10.0, 1, 0], [9, 0, 0], [10, 0, 1], [8, 1, 3]])
        np.testing.assert_allclose(g.transform_points(T, pts), expected, atol=1e-15)

    def test_transform_points_matches_homogeneous(self, rng):
        T = _rigid(rng)
        pts = rng.normal(size=(2, 7, 3))
        homog = np.concatenate([pts, np.ones(pts.shape[:-1] + (1,))], axis=-1)
        expected = np.einsum("ij,...j->...i", T, homog)[..., :3]
        out = g.transform_points(T, pts)
        assert out.shape == (2, 7, 3)
        np.testing.assert_allclose(out, expected, atol=1e-12)
        np.testing.assert_allclose(g.transform_points(T, pts[0, 0]), expected[0, 0], atol=1e-12)

    def test_composition_on_points(self, rng):
        T_a_b, T_b_c = _rigid(rng), _rigid(rng)
        p_c = rng.normal(size=(20, 3))
        via_b = g.transform_points(T_a_b, g.transform_points(T_b_c, p_c))
        np.testing.assert_allclose(g.transform_points(T_a_b @ T_b_c, p_c), via_b, atol=1e-10)
        # and inverse undoes: T_c_a = inv(T_a_c)
        T_c_a = g.invert_se3(T_a_b @ T_b_c)
        np.testing.assert_allclose(g.transform_points(T_c_a, via_b), p_c, atol=1e-10)

    def test_is_finite_pose(self, rng):
        T = _rigid(rng)
        assert g.is_finite_pose(T) and g.is_finite_pose(np.eye(4))
        bad = T.copy()
        bad[0, 3] = np.nan
        assert not g.is_finite_pose(bad)
        assert not g.is_finite_pose(np.eye(3))
        refl = np.diag([1.0, 1.0, -1.0, 1.0])
        assert not g.is_finite_pose(refl)  # det < 0
        skewed = np.eye(4)
        skewed[0, 1] = 0.1
        assert not g.is_finite_pose(skewed)
        last = np.eye(4)
        last[3, 0] = 1.0
        assert not g.is_finite_pose(last)


class TestRelativePoses:
    def test_maps_previous_camera_into_current(self, rng):
        T_world_cam = _rigid(rng, 6)
        rel = g.relative_poses(T_world_cam)
        assert rel.shape == (6, 4, 4)
        np.testing.assert_array_equal(rel[0], np.eye(4))
        p_world = rng.normal(scale=20.0, size=(10, 3))
        hom = np.concatenate([p_world, np.ones((10, 1))], axis=1)
        for t in range(1, 6):
            p_prev = (np.linalg.inv(T_world_cam[t - 1]) @ hom.T).T  # world point seen from camera t-1
            p_curr = (np.linalg.inv(T_world_cam[t]) @ hom.T).T  # same point seen from camera t
            np.testing.assert_allclose((rel[t] @ p_prev.T).T, p_curr, atol=1e-9)

    def test_single_frame_and_nan(self, rng):
        np.testing.assert_array_equal(g.relative_poses(_rigid(rng, 1)), np.eye(4)[None])
        T = _rigid(rng, 4)
        T[2, 0, 0] = np.nan
        rel = g.relative_poses(T)
        assert np.all(np.isfinite(rel[[0, 1]]))
        assert np.isnan(rel[2]).any() and np.isnan(rel[3]).any()


# --------------------------------------------------------------------------------------------------------------
# Projection and point maps


def _brute_force_depth(points, K, hw, min_depth, max_depth):
    """Per-point z-buffer: nearest pixel centre by floor(u + 0.5), smallest z wins, inclusive depth range."""
    H, W = hw
    depth = np.zeros((H, W), dtype=np.float64)
    for X, Y, Z in points:
        if not (np.isfinite(X) and np.isfinite(Y) and np.isfinite(Z)):
            continue
        if Z < min_depth or Z > max_depth:
            continue
        u = (K[0, 0] * X + K[0, 1] * Y + K[0, 2] * Z) / Z
        v = (K[1, 1] * Y + K[1, 2] * Z) / Z
        ui, vi = math.floor(u + 0.5), math.floor(v + 0.5)
        if 0 <= ui < W and 0 <= vi < H and (depth[vi, ui] == 0 or Z < depth[vi, ui]):
            depth[vi, ui] = Z
    return depth.astype(np.float32)


K_TEST = np.array([[50.0, 0.0, 31.5], [0.0, 40.0, 23.5], [0.0, 0.0, 1.0]])
HW_TEST = (48, 64)


class TestProjectToDepth:
    def test_matches_brute_force(self, rng):
        n = 4000
        z = rng.uniform(-5, 200, size=n)
        x = rng.uniform(-0.8, 0.8, size=n) * np.abs(z)
        y = rng.uniform(-0.8, 0.8, size=n) * np.abs(z)
        pts = np.stack([x, y, z], axis=1)
        # many collisions: duplicate some points farther along the same ray
        dup = pts[:500] * rng.uniform(1.01, 1.5, size=(500, 1))
        pts = np.concatenate([pts, dup, [[np.nan, 0, 5], [0, np.inf, 5]]])
        rng.shuffle(pts)
        out = g.project_to_depth(pts, K_TEST, HW_TEST, min_depth=1.0, max_depth=150.0)
        assert out.shape == HW_TEST and out.dtype == np.float32
        np.testing.assert_array_equal(out, _brute_force_depth(pts, K_TEST, HW_TEST, 1.0, 150.0))
        assert np.count_nonzero(out) > 200  # the test exercised something

    def test_matches_brute_force_with_skew(self, rng):
        K = K_TEST.copy()
        K[0, 1] = 3.0
        pts = np.stack([rng.uniform(-20, 20, 3000), rng.uniform(-20, 20, 3000), rng.uniform(0.5, 40, 3000)], 1)
        np.testing.assert_array_equal(g.project_to_depth(pts, K, HW_TEST, 2.0, 30.0),
                                      _brute_force_depth(pts, K, HW_TEST, 2.0, 30.0))

    def test_hand_computed(self):
        # fx = fy = 10, principal point (2, 1), 4 x 5 image
        K = np.array([[10.0, 0, 2], [0, 10.0, 1], [0, 0, 1]])
        pts = np.array([
            [0.24, 0.18, 2.0],   # u = 3.2 -> 3, v = 1.9 -> 2
            [0.48, 0.36, 4.0],   # same ray, farther: hidden
            [0.0, 0.0, 3.0],     # principal point (2, 1)
            [0.0, 0.0, 0.5],     # too near
            [0.0, 0.0, 200.0],   # too far
            [-1.0, 0.0, 3.0],    # u = -1.33: outside
        ])
        out = g.project_to_depth(pts, K, (4, 5))
        expected = np.zeros((4, 5), np.float32)
        expected[2, 3] = 2.0
        expected[1, 2] = 3.0
        np.testing.assert_array_equal(out, expected)

    def test_exact_pixel_centre(self):
        K = np.array([[100.0, 0, 10], [0, 100.0, 8], [0, 0, 1]])
        # u = 100 * 0.35 / 7 + 10 = 15 exactly, v = 100 * (-0.21) / 7 + 8 = 5 exactly
        out = g.project_to_depth(np.array([[0.35, -0.21, 7.0]]), K, (16, 20))
        assert out[5, 15] == np.float32(7.0) and np.count_nonzero(out) == 1

    def test_depth_range_inclusive(self):
        K = np.array([[10.0, 0, 1], [0, 10.0, 1], [0, 0, 1]])
        pts = np.array([[0.0, 0, 1.0], [0.1, 0, 150.0 * 0.01], [0, 0, 0.999999]])
        # first lands on (1, 1) at z=1 (inclusive min); second on (2, 1) at z=1.5
        out = g.project_to_depth(pts, K, (3, 3), min_depth=1.0, max_depth=150.0)
        assert out[1, 1] == 1.0 and out[1, 2] == np.float32(1.5) and np.count_nonzero(out) == 2
        out = g.project_to_depth(np.array([[0.0, 0, 150.0], [0.0, 0, 150.000001]]), K, (3, 3))
        assert out[1, 1] == 150.0 and np.count_nonzero(out) == 1
        out = g.project_to_depth(np.array([[0.0, 0, 150.000001]]), K, (3, 3))
        assert np.count_nonzero(out) == 0

    def test_image_border(self):
        # identity-like K (f=1, c=0): u = x/z. Pixel 0 covers [-0.5, 0.5), pixel W-1 ends at W-0.5.
        K = np.eye(3)
        W, H = 4, 3
        pts = np.array([[-0.49, 0, 1], [-0.51, 1, 1], [3.49, 2, 1], [3.51, 1, 1], [1, -0.51, 1], [1, 2.51, 1]])
        out = g.project_to_depth(pts, K, (H, W))
        expected = np.zeros((H, W), np.float32)
        expected[0, 0] = 1.0
        expected[2, 3] = 1.0
        np.testing.assert_array_equal(out, expected)

    def test_empty_and_all_invalid(self):
        assert np.count_nonzero(g.project_to_depth(np.zeros((0, 3)), K_TEST, HW_TEST)) == 0
        assert np.count_nonzero(g.project_to_depth(np.array([[0.0, 0, -5]]), K_TEST, HW_TEST)) == 0
        assert np.count_nonzero(g.project_to_depth(np.array([[1e3, 0, 5]]), K_TEST, HW_TEST)) == 0


class TestUnprojectDepth:
    def test_hand_computed(self):
        K = np.array([[100.0, 0, 2], [0, 200.0, 1], [0, 0, 1]])
        depth = np.zeros((4, 5), np.float32)
        depth[3, 4] = 5.0  # u=4, v=3 -> x = 2*5/100 = 0.1, y = 2*5/200 = 0.05
        depth[1, 2] = 7.0  # principal point -> (0, 0, 7)
        depth[0, 0] = 2.0  # u=0, v=0 -> x = -2*2/100 = -0.04, y = -1*2/200 = -0.01
        pts = g.unproject_depth(depth, K)
        assert pts.shape == (4, 5, 3) and pts.dtype == np.float32
        np.testing.assert_allclose(pts[3, 4], [0.1, 0.05, 5.0], rtol=1e-6)
        np.testing.assert_allclose(pts[1, 2], [0.0, 0.0, 7.0], atol=1e-7)
        np.testing.assert_allclose(pts[0, 0], [-0.04, -0.01, 2.0], rtol=1e-6)
        mask = depth == 0
        assert np.all(pts[mask] == 0)

    def test_skew_reprojects(self, rng):
        K = np.array([[80.0, 4.0, 15.3], [0, 90.0, 11.7], [0, 0, 1]])
        depth = rng.uniform(1, 50, size=(24, 32)).astype(np.float32)
        pts = g.unproject_depth(depth, K).astype(np.float64)
        uvw = pts.reshape(-1, 3) @ K.T
        v, u = np.mgrid[0:24, 0:32]
        np.testing.assert_allclose(uvw[:, 0] / uvw[:, 2], u.ravel(), atol=1e-3)
        np.testing.assert_allclose(uvw[:, 1] / uvw[:, 2], v.ravel(), atol=1e-3)

    def test_round_trip_with_project(self, rng):
        depth = rng.uniform(1.5, 100.0, size=HW_TEST).astype(np.float32)
        depth[rng.random(HW_TEST) < 0.3] = 0
        pts = g.unproject_depth(depth, K_TEST)
        assert np.all(pts[depth == 0] == 0)
        back = g.project_to_depth(pts.reshape(-1, 3), K_TEST, HW_TEST)
        np.testing.assert_array_equal(back, depth)


# --------------------------------------------------------------------------------------------------------------
# Intrinsics under resize and crop


def _project(K, X):
    uvw = K @ X
    return uvw[:2] / uvw[2]


class TestIntrinsicsEdits:
    def test_scale_matches_pixel_centre_mapping(self, rng):
        K = np.array([[120.0, 2.0, 63.2], [0, 110.0, 47.9], [0, 0, 1]])
        for sx, sy in [(0.5, 0.5), (1.5, 0.75), (2.0, 3.0), (1 / 3, 0.25)]:
            Ks = g.scale_intrinsics(K, sx, sy)
            np.testing.assert_array_equal(K[2], Ks[2])
            np.testing.assert_allclose([Ks[0, 0], Ks[0, 1], Ks[1, 1]], [sx * 120, sx * 2, sy * 110])
            for X in rng.normal(size=(10, 3)) + [0, 0, 5]:
                u, v = _project(K, X)
                us, vs = _project(Ks, X)
                np.testing.assert_allclose([us, vs], [sx * (u + 0.5) - 0.5, sy * (v + 0.5) - 0.5], atol=1e-9)
        # the input is not modified
        assert K[0, 2] == 63.2

    def test_scale_consistent_with_cv2_resize(self):
        """cv2.resize (INTER_LINEAR) samples source coordinate (u' + 0.5) / s - 0.5: a ramp image shows it."""
        H, W = 40, 64
        v, u = np.mgrid[0:H, 0:W].astype(np.float32)
        for new_w, new_h in [(96, 60), (32, 20), (80, 50)]:
            sx, sy = new_w / W, new_h / H
            ru = cv2.resize(u, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
            rv = cv2.resize(v, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
            K = np.array([[70.0, 0, 30.25], [0, 65.0, 18.75], [0, 0, 1]])
            Ks = g.scale_intrinsics(K, sx, sy)
            # choose points projecting onto interior integer pixels of the resized image
            for up, vp in [(10, 7), (new_w // 2, new_h // 2), (new_w - 10, new_h - 6)]:
                z = 6.0
                X = np.linalg.solve(Ks, [up * z, vp * z, z])  # lands exactly on (up, vp) under Ks
                u_src, v_src = _project(K, X)
                # the resized ramp at (up, vp) holds the source coordinate cv2 sampled there
                assert abs(ru[vp, up] - u_src) < 1e-3, (new_w, up, ru[vp, up], u_src)
                assert abs(rv[vp, up] - v_src) < 1e-3, (new_h, vp, rv[vp, up], v_src)

    def test_crop_matches_array_slice(self, rng):
        H, W = 40, 64
        v, u = np.mgrid[0:H, 0:W].astype(np.float64)
        K = np.array([[70.0, 1.5, 30.0], [0, 65.0, 20.0], [0, 0, 1]])
        x0, y0 = 12, 7
        Kc = g.crop_intrinsics(K, x0, y0)
        cu, cv = u[y0:, x0:], v[y0:, x0:]
        for X in rng.normal(size=(10, 3)) * [1, 1, 0] + [0, 0, 8]:
            u0, v0 = _project(K, X)
            uc, vc = _project(Kc, X)
            np.testing.assert_allclose([uc, vc], [u0 - x0, v0 - y0], atol=1e-9)
            # at the pixel the point lands on in the crop, the crop holds the source pixel it came from
            iu, iv = int(round(uc)), int(round(vc))
            if 0 <= iu < cu.shape[1] and 0 <= iv < cu.shape[0]:
                assert (cu[iv, iu], cv[iv, iu]) == (round(u0), round(v0))
        assert K[0, 2] == 30.0  # input untouched
        np.testing.assert_allclose(g.crop_intrinsics(K, 2.5, -1.0)[:2, 2], [27.5, 21.0])


# --------------------------------------------------------------------------------------------------------------
# VGGT pose encoding


class TestPoseEncoding:
    def test_fov_hand_computed(self):
        H, W = 4, 6
        K = np.array([[math.sqrt(3.0), 0, 2.5], [0, 2.0, 1.5], [0, 0, 1]])
        enc = g.extrinsic_to_pose_encoding(np.eye(4), K, (H, W))
        assert enc.shape == (9,)
        np.testing.assert_allclose(enc[:7], [0, 0, 0, 0, 0, 0, 1], atol=1e-15)
        np.testing.assert_allclose(enc[7], math.pi / 2, atol=1e-12)  # 2 atan((4/2)/2)
        np.testing.assert_allclose(enc[8], 2 * math.pi / 3, atol=1e-12)  # 2 atan((6/2)/sqrt(3))

    def test_decoded_K_hand_computed(self):
        H, W = 480, 640
        T, K = g.pose_encoding_to_extrinsic([1, 2, 3, 0, 0, 0, 1, math.pi / 2, 2 * math.pi / 3], (H, W))
        np.testing.assert_allclose(T, [[1, 0, 0, 1], [0, 1, 0, 2], [0, 0, 1, 3], [0, 0, 0, 1]], atol=1e-15)
        np.testing.assert_allclose(K, [[320 / math.sqrt(3), 0, 319.5], [0, 240, 239.5], [0, 0, 1]], atol=1e-9)

    def test_quaternion_matches_scipy(self, rng):
        T = _rigid(rng, 30)
        K = np.broadcast_to(np.array([[500.0, 0, 319.5], [0, 480.0, 239.5], [0, 0, 1]]), (30, 3, 3))
        enc = g.extrinsic_to_pose_encoding(T, K, (480, 640))
        ref = Rotation.from_matrix(T[:, :3, :3]).as_quat()
        ref[ref[:, 3] < 0] *= -1
        np.testing.assert_allclose(enc[:, 3:7], ref, atol=1e-12)
        assert np.all(enc[:, 6] >= 0)
        np.testing.assert_allclose(enc[:, :3], T[:, :3, 3], atol=0)
        np.testing.assert_allclose(enc[:, 7], 2 * np.arctan(240 / 480.0), atol=1e-15)
        np.testing.assert_allclose(enc[:, 8], 2 * np.arctan(320 / 500.0), atol=1e-15)

    def test_round_trips_batched(self, rng):
        H, W = 294, 518
        T = _rigid(rng, 12).reshape(3, 4, 4, 4)
        f = rng.uniform(200, 800, size=(3, 4, 2))
        K = np.zeros((3, 4, 3, 3))
        K[..., 0, 0], K[..., 1, 1] = f[..., 0], f[..., 1]
        K[..., 0, 2], K[..., 1, 2], K[..., 2, 2] = (W - 1) / 2, (H - 1) / 2, 1
        enc = g.extrinsic_to_pose_encoding(T, K, (H, W))
        assert enc.shape == (3, 4, 9)
        T2, K2 = g.pose_encoding_to_extrinsic(enc, (H, W))
        assert T2.shape == (3, 4, 4, 4) and K2.shape == (3, 4, 3, 3)
        np.testing.assert_allclose(T2, T, atol=1e-9)
        np.testing.assert_allclose(K2, K, atol=1e-9)
        enc2 = g.extrinsic_to_pose_encoding(T2, K2, (H, W))
        np.testing.assert_allclose(enc2, enc, atol=1e-9)

    def test_decode_normalises_quaternion(self, rng):
        q = _random_quats_xyzw(rng, 1)[0]
        enc = np.concatenate([[0.5, -1, 2], 3.0 * q, [1.0, 1.2]])
        T, _ = g.pose_encoding_to_extrinsic(enc, (100, 200))
        np.testing.assert_allclose(T[:3, :3], Rotation.from_quat(q).as_matrix(), atol=1e-12)


# --------------------------------------------------------------------------------------------------------------
# SE(2) and trajectories


def _wrap_oracle(a):
    """(-pi, pi] by explicit ceiling: a - 2 pi ceil((a - pi) / (2 pi))."""
    a = np.asarray(a, dtype=np.float64)
    return a - 2 * np.pi * np.ceil((a - np.pi) / (2 * np.pi))


def _navsim_se2_relative(poses, origin):
    x0, y0, th0 = origin
    out = []
    for x, y, th in poses:
        dx, dy = x - x0, y - y0
        out.append([math.cos(th0) * dx + math.sin(th0) * dy,
                    -math.sin(th0) * dx + math.cos(th0) * dy,
                    math.atan2(math.sin(th - th0), math.cos(th - th0))])
    return np.array(out)


def _planar_pose(x, y, yaw, z=0.0):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    T[:3, 3] = [x, y, z]
    return T


class TestWrapAngle:
    def test_exact_pi(self):
        assert g.wrap_angle(np.pi) == np.pi
        assert g.wrap_angle(-np.pi) == np.pi
        # float(3 pi) is not exactly 3 pi: either side of the cut is within rounding, but never outside the range
        for a in (3 * np.pi, -3 * np.pi, 5 * np.pi, -5 * np.pi):
            w = float(g.wrap_angle(a))
            assert -np.pi < w <= np.pi and abs(abs(w) - np.pi) < 1e-12
        assert g.wrap_angle(0.0) == 0.0
        assert g.wrap_angle(2 * np.pi) == pytest.approx(0.0, abs=1e-12)
        assert g.wrap_angle(np.pi / 2 + 4 * np.pi) == pytest.approx(np.pi / 2, abs=1e-12)

    def test_random_against_oracle(self, rng):
        a = rng.uniform(-50, 50, size=(10, 100))
        w = g.wrap_angle(a)
        assert w.shape == a.shape
        assert np.all(w > -np.pi) and np.all(w <= np.pi)
        ref = _wrap_oracle(a)
        far = np.abs(np.abs(ref) - np.pi) > 1e-9  # away from the cut both must agree exactly-ish
        np.testing.assert_allclose(w[far], ref[far], atol=1e-9)
        np.testing.assert_allclose(np.cos(w), np.cos(a), atol=1e-9)
        np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-9)

    def test_just_below_minus_pi(self):
        w = g.wrap_angle(np.array([-np.pi - 1e-9, -np.pi + 1e-9, np.pi - 1e-9, np.pi + 1e-9]))
        np.testing.assert_allclose(w, [np.pi - 1e-9, -np.pi + 1e-9, np.pi - 1e-9, -np.pi + 1e-9], atol=1e-12)


def _pyquaternion_yaw(T):
    return [Quaternion(matrix=Ti[:3, :3], atol=1e-9, rtol=1e-9).yaw_pitch_roll[0] for Ti in T.reshape(-1, 4, 4)]


def _random_poses_with_roll_pitch(rng, n, max_tilt):
    euler = np.column_stack([rng.uniform(-np.pi, np.pi, n), rng.uniform(-max_tilt, max_tilt, (n, 2))])
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, :3, :3] = Rotation.from_euler("ZYX", euler).as_matrix()  # intrinsic z-y'-x''
    T[:, :3, 3] = rng.normal(scale=30, size=(n, 3))
    return T, euler[:, 0]


def test_yaw_of_is_zyx_yaw(rng):
    """Oracle: SciPy intrinsic ZYX Euler angles (yaw, pitch, roll), roll and pitch up to +-80 degrees."""
    T, yaw = _random_poses_with_roll_pitch(rng, 300, np.radians(80))
    np.testing.assert_allclose(g.yaw_of(T), yaw, atol=1e-10)
    np.testing.assert_allclose(g.yaw_of(T), Rotation.from_matrix(T[:, :3, :3]).as_euler("ZYX")[:, 0], atol=1e-10)
    assert g.yaw_of(T[:200].reshape(20, 10, 4, 4)).shape == (20, 10)
    # heading = direction of the forward axis projected on the ground plane
    fwd = T[:, :3, :3] @ [1.0, 0, 0]
    np.testing.assert_allclose(g.yaw_of(T), np.arctan2(fwd[:, 1], fwd[:, 0]), atol=1e-12)


def test_yaw_of_matches_pyquaternion_yaw_only(rng):
    yaw = rng.uniform(-np.pi, np.pi, 100)
    T = np.repeat(np.eye(4)[None], 100, axis=0)
    T[:, :3, :3] = np.stack([Quaternion(axis=[0, 0, 1], angle=a).rotation_matrix for a in yaw])
    np.testing.assert_allclose(g.yaw_of(T), _pyquaternion_yaw(T), atol=1e-10)


def test_yaw_of_pyquaternion_convention_with_roll_pitch(rng):
    """NAVSIM reads headings through pyquaternion's yaw_pitch_roll[0]; that convention must match it exactly."""
    T, _ = _random_poses_with_roll_pitch(rng, 200, np.radians(5))
    np.testing.assert_allclose(g.yaw_of(T, "pyquaternion"), _pyquaternion_yaw(T), atol=1e-10)
    with pytest.raises(ValueError):
        g.yaw_of(T, "xyz")


def test_yaw_of_vs_pyquaternion_small_tilt_gap(rng):
    """Documents the size of the convention gap at realistic vehicle tilt (<= 3 degrees): under 3e-3 rad."""
    T, _ = _random_poses_with_roll_pitch(rng, 300, np.radians(3))
    d = g.wrap_angle(g.yaw_of(T) - np.array(_pyquaternion_yaw(T)))
    assert np.max(np.abs(d)) < 3e-3


def test_se2_from_poses(rng):
    T, yaw = _random_poses_with_roll_pitch(rng, 10, np.radians(20))
    out = g.se2_from_poses(T)
    assert out.shape == (10, 3)
    np.testing.assert_array_equal(out[:, :2], T[:, :2, 3])
    np.testing.assert_allclose(out[:, 2], yaw, atol=1e-10)
    assert g.se2_from_poses(T.reshape(2, 5, 4, 4)).shape == (2, 5, 3)


class TestSE2Relative:
    def test_against_navsim_formula(self, rng):
        poses = np.column_stack([rng.normal(scale=50, size=100), rng.normal(scale=50, size=100),
                                 rng.uniform(-np.pi, np.pi, size=100)])
        for origin in [(0.0, 0.0, 0.0), (10.0, -3.0, 2.5), (-7.0, 4.0, -3.1), (1.0, 1.0, np.pi)]:
            out = g.se2_relative(poses, origin)
            ref = _navsim_se2_relative(poses, origin)
            np.testing.assert_allclose(out[:, :2], ref[:, :2], atol=1e-9)
            d = np.abs(out[:, 2] - ref[:, 2])
            assert np.all((d < 1e-9) | (np.abs(d - 2 * np.pi) < 1e-9))  # same angle, possibly other side of pi
            assert np.all(out[:, 2] > -np.pi) and np.all(out[:, 2] <= np.pi)

    def test_straight_drive_sanity(self):
        # 10 m/s along +x, 2 Hz, 8 future poses
        t = 0.5 * np.arange(1, 9)
        poses = np.column_stack([10 * t, np.zeros(8), np.zeros(8)])
        out = g.se2_relative(poses, (0.0, 0.0, 0.0))
        np.testing.assert_allclose(out, np.column_stack([np.arange(5, 45, 5.0), np.zeros(8), np.zeros(8)]),
                                   atol=1e-12)

    def test_trajectory_from_poses_rotated_origin(self):
        # ego at (100, -50), heading 1.0 rad, driving straight ahead at 10 m/s: future is (5,0,0) ... (40,0,0)
        x0, y0, th = 100.0, -50.0, 1.0
        current = _planar_pose(x0, y0, th, z=3.0)
        d = 10 * 0.5 * np.arange(1, 9)
        future = np.stack([_planar_pose(x0 + s * math.cos(th), y0 + s * math.sin(th), th, z=3.0) for s in d])
        out = g.trajectory_from_poses(future, current)
        np.testing.assert_allclose(out, np.column_stack([d, np.zeros(8), np.zeros(8)]), atol=1e-9)
        # a pose 5 m to the left of the ego and turned +90 degrees
        left = _planar_pose(x0 - 5 * math.sin(th), y0 + 5 * math.cos(th), th + math.pi / 2)[None]
        np.testing.assert_allclose(g.trajectory_from_poses(left, current), [[0, 5, math.pi / 2]], atol=1e-9)
        # heading wraps: a pose turned by +pi + 0.5 reads as -pi + 0.5
        back = _planar_pose(x0, y0, th + math.pi + 0.5)[None]
        np.testing.assert_allclose(g.trajectory_from_poses(back, current)[0, 2], -math.pi + 0.5, atol=1e-9)


# --------------------------------------------------------------------------------------------------------------
# Driving command


def _command(traj):
    return g.COMMAND_NAMES[int(np.argmax(g.driving_command_from_trajectory(traj)))]


def _arc(ys, step=5.0, n=8):
    """Trajectory: x in steps of ``step``, lateral offset y(x) from a function."""
    x = step * np.arange(1, n + 1)
    return np.column_stack([x, ys(x), np.zeros(n)])


class TestDrivingCommand:
    def test_names_and_one_hot(self):
        assert g.COMMAND_NAMES == ("left", "straight", "right", "unknown")
        out = g.driving_command_from_trajectory(_arc(lambda x: 0 * x))
        assert out.shape == (4,) and out.dtype == np.float32 and out.sum() == 1

    def test_cases(self):
        assert _command(_arc(lambda x: 0 * x)) == "straight"
        assert _command(_arc(lambda x: 0.02 * x ** 2)) == "left"  # y = 8 m at 20 m
        assert _command(_arc(lambda x: -0.02 * x ** 2)) == "right"
        assert _command(_arc(lambda x: 0.002 * x ** 2)) == "straight"  # small drift
        assert _command(None) == "unknown"
        assert _command(np.zeros((0, 3))) == "unknown"
        nan_traj = _arc(lambda x: 0 * x)
        nan_traj[3, 1] = np.nan
        assert _command(nan_traj) == "unknown"
        inf_traj = _arc(lambda x: 0 * x)
        inf_traj[0, 2] = np.inf
        assert _command(inf_traj) == "unknown"

    def test_threshold_boundaries(self):
        # straight along x to exactly 20 m of path then a step; the deciding point is the 4th (arc = 20 m)
        def traj(y):
            t = np.column_stack([[5.0, 10, 15, 20, 25], [0, 0, 0, 0, 0], np.zeros(5)])
            # put the lateral offset at the 20 m point without changing x; path then > 20 m at that point
            t[3, 1] = y
            return t
        # y=2 makes the path to the 4th point 15 + sqrt(25 + 4) = 20.385 >= 20: still the 4th point decides
        assert _command(traj(2.0)) == "left"  # inclusive
        assert _command(traj(-2.0)) == "right"  # inclusive
        assert _command(traj(1.999)) == "straight"
        assert _command(traj(-1.999)) == "straight"
        assert _command(traj(1e6)) == "left"
        # custom threshold
        out = g.driving_command_from_trajectory(traj(1.0), lateral_threshold=1.0)
        assert out[0] == 1

    def test_lookahead_selects_point(self):
        # lateral motion only after 20 m of path: ignored by the 20 m rule, seen with a longer lookahead
        t = np.column_stack([[10.0, 20, 25, 30], [0, 0, 5, 10], np.zeros(4)])
        assert _command(t) == "straight"  # arc [0, 10, 20, ...] -> the point at exactly 20 m
        out = g.driving_command_from_trajectory(t, lookahead=21.0)
        assert out[0] == 1
        # lateral offset reached before 20 m of path counts
        t2 = np.column_stack([[5.0, 10, 15, 30], [3, 3, 3, 3], np.zeros(4)])
        assert _command(t2) == "left"
        # shorter than the lookahead: the end decides
        assert _command(np.array([[3.0, -2.5, 0]])) == "right"
        assert _command(np.array([[3.0, 1.0, 0]])) == "straight"

    def test_against_brute_force_rule(self, rng):
        for _ in range(200):
            n = int(rng.integers(1, 10))
            t = np.column_stack([np.cumsum(rng.uniform(0, 8, n)), np.cumsum(rng.normal(0, 1.5, n)), np.zeros(n)])
            # oracle: walk the path, stop at the first point whose travelled length reaches 20 m
            travelled, px, py, y = 0.0, 0.0, 0.0, None
            for x_k, y_k, _ in t:
                travelled += math.hypot(x_k - px, y_k - py)
                px, py = x_k, y_k
                if travelled >= 20.0:
                    y = y_k
                    break
            if y is None:
                y = t[-1, 1]
            expected = "left" if y >= 2 else "right" if y <= -2 else "straight"
            assert _command(t) == expected


# --------------------------------------------------------------------------------------------------------------
# Ego motion


class TestEgoMotion:
    def test_constant_velocity_straight_rotated(self):
        heading = 0.7
        times = np.arange(6) * 0.1
        poses = np.stack([_planar_pose(3 + 10 * t * math.cos(heading), -2 + 10 * t * math.sin(heading), heading)
                          for t in times])
        for i in range(6):
            m = g.ego_motion_from_poses(times, poses, i)
            assert set(m) == {"vx", "vy", "ax", "ay", "yaw_rate"}
            assert m["vx"] == pytest.approx(10.0, abs=1e-9)
            assert m["vy"] == pytest.approx(0.0, abs=1e-9)
            assert m["ax"] == pytest.approx(0.0, abs=1e-7)
            assert m["ay"] == pytest.approx(0.0, abs=1e-7)
            assert m["yaw_rate"] == pytest.approx(0.0, abs=1e-12)

    def test_constant_acceleration_uneven_times(self):
        # x = 2 t + 0.5 * 3 t^2 along +x; three-point stencil is exact for quadratics, also with uneven steps
        times = np.array([0.0, 0.1, 0.25, 0.3, 0.5, 0.55])
        poses = np.stack([_planar_pose(2 * t + 1.5 * t * t, 0.0, 0.0) for t in times])
        for i in range(1, 5):
            m = g.ego_motion_from_poses(times, poses, i, max_gap_s=0.2)  # uneven on purpose: no gap here
            assert m["ax"] == pytest.approx(3.0, abs=1e-9)
            assert m["ay"] == pytest.approx(0.0, abs=1e-12)
            # central difference of a quadratic over [t_{i-1}, t_{i+1}] = velocity at the midpoint
            mid = 0.5 * (times[i - 1] + times[i + 1])
            assert m["vx"] == pytest.approx(2 + 3 * mid, abs=1e-9)

    @pytest.mark.parametrize("start_heading", [0.3, math.pi - 0.2])  # the second crosses the +-pi cut
    def test_constant_yaw_rate_circle(self, start_heading):
        v, r, dt = 10.0, 25.0, 0.1
        omega = v / r
        times = np.arange(11) * dt
        cx, cy = 40.0, -7.0  # centre of the circle, the car drives counter-clockwise (left turn)
        poses = []
        for t in times:
            h = start_heading + omega * t
            poses.append(_planar_pose(cx + r * math.sin(h), cy - r * math.cos(h), h))
        poses = np.stack(poses)
        # exact central-difference values on a circle: chord / (2 dt) and second difference toward the centre
        vx_stencil = r * math.sin(omega * dt) / dt
        ay_stencil = 2 * r * (1 - math.cos(omega * dt)) / dt ** 2
        for i in range(1, 10):
            m = g.ego_motion_from_poses(times, poses, i)
            assert m["vx"] == pytest.approx(vx_stencil, abs=1e-9)
            assert m["vy"] == pytest.approx(0.0, abs=1e-9)
            assert m["yaw_rate"] == pytest.approx(omega, abs=1e-9)
            assert m["ax"] == pytest.approx(0.0, abs=1e-7)
            assert m["ay"] == pytest.approx(ay_stencil, abs=1e-7)
            # and against the continuous values within the stencil's error
            assert m["vx"] == pytest.approx(v, rel=1e-3)
            assert m["ay"] == pytest.approx(v * v / r, rel=1e-3)
        # ends: one-sided, still close to the continuous values
        for i in (0, 10):
            m = g.ego_motion_from_poses(times, poses, i)
            assert math.hypot(m["vx"], m["vy"]) == pytest.approx(v, rel=1e-3)
            assert m["yaw_rate"] == pytest.approx(omega, abs=1e-9)
            assert m["ay"] == pytest.approx(v * v / r, rel=0.01)

    def test_right_turn_sign(self):
        # clockwise circle: yaw rate and lateral acceleration negative
        v, r, dt = 8.0, 16.0, 0.05
        omega = -v / r
        times = np.arange(5) * dt
        # centre (0, -r); start at the origin heading +x and turn clockwise
        poses = np.stack([_planar_pose(r * math.sin(-omega * t), -r * (1 - math.cos(omega * t)), omega * t)
                          for t in times])
        m = g.ego_motion_from_poses(times, poses, 2)
        assert m["yaw_rate"] == pytest.approx(omega, abs=1e-9)
        assert m["ay"] == pytest.approx(-v * v / r, rel=1e-3)
        assert m["vx"] == pytest.approx(v, rel=1e-3)

    def test_no_difference_spans_a_gap(self):
        # 10 Hz with frames 4-6 dropped: the interval 3 -> 7 (0.4 s) is a gap above 1.5 x the 0.1 s step
        times = np.array([0.0, 0.1, 0.2, 0.3, 0.7, 0.8, 0.9, 1.0])
        # x = 2 t + 1.5 t^2: exact velocity 2 + 3 t, acceleration 3 (the stencils are exact for quadratics)
        poses = np.stack([_planar_pose(2 * t + 1.5 * t * t, 0.0, 0.0) for t in times])
        for i in (3, 4):  # the frames beside the gap: one-sided velocity, acceleration from the own side
            m = g.ego_motion_from_poses(times, poses, i)
            a, b = (2, 3) if i == 3 else (4, 5)
            assert m["vx"] == pytest.approx(2 + 3 * (times[a] + times[b]) / 2, abs=1e-9)  # not the 0.4 s chord
            assert m["ax"] == pytest.approx(3.0, abs=1e-6)
        # with a pose-free jump the one-sided value would be absurd; check the 0.4 s chord is not used
        jump = poses.copy()
        jump[4:, 0, 3] += 50.0
        for i in (3, 4):
            m = g.ego_motion_from_poses(times, jump, i)
            assert abs(m["vx"]) < 10 and abs(m["ax"]) < 10
        # an isolated frame between two gaps: nothing can be differenced, every entry unknown
        lone = np.array([0.0, 0.1, 0.2, 0.6, 1.0, 1.1, 1.2])
        m = g.ego_motion_from_poses(lone, np.stack([_planar_pose(t, 0, 0) for t in lone]), 3)
        assert all(math.isnan(m[k]) for k in ("vx", "vy", "ax", "ay", "yaw_rate"))
        # the last frame, after a gap with one frame before it: velocity yes, acceleration unknown
        edge = np.array([0.0, 0.1, 0.2, 0.6, 0.7])
        m = g.ego_motion_from_poses(edge, np.stack([_planar_pose(t, 0, 0) for t in edge]), 4)
        assert m["vx"] == pytest.approx(1.0) and math.isnan(m["ax"]) and math.isnan(m["ay"])

    def test_fill_motion_leaves_gaps_unknown(self):
        from gwdata.sources.base import FrameRecord, fill_motion_from_poses

        # 2 Hz stream whose frame 3 has no pose and whose frames 6-7 were dropped
        t_us = [0, 500_000, 1_000_000, 1_500_000, 2_000_000, 2_500_000, 4_000_000, 4_500_000, 5_000_000]
        frames = [FrameRecord(str(k), t, None, np.eye(3), np.eye(4), _planar_pose(8 * t * 1e-6, 0, 0))
                  for k, t in enumerate(t_us)]
        frames[3].T_world_ego = None
        fill_motion_from_poses(frames)
        s = [f.signals for f in frames]
        assert s[0]["vx"] == pytest.approx(8.0) and s[1]["vx"] == pytest.approx(8.0)
        assert all(math.isnan(s[3][k]) for k in ("vx", "ax", "yaw_rate"))  # no pose: unknown
        # frames 2 and 4 touch the pose-free frame: one-sided velocity from their own side only
        assert s[2]["vx"] == pytest.approx(8.0) and s[4]["vx"] == pytest.approx(8.0)
        assert math.isnan(s[4]["ax"])  # 4, 5 then the 1.5 s gap: no three-point stencil without a gap
        assert s[6]["vx"] == pytest.approx(8.0) and s[6]["ax"] == pytest.approx(0.0, abs=1e-9)
        # frame 5 sits before the gap and after frame 4 only: one-sided, never the 1.5 s chord to frame 6
        jumped = [FrameRecord(f.token, f.timestamp_us, None, np.eye(3), np.eye(4), f.T_world_ego) for f in frames]
        for f in jumped[6:]:
            f.T_world_ego = f.T_world_ego.copy()
            f.T_world_ego[0, 3] += 100.0
        fill_motion_from_poses(jumped)
        assert jumped[5].signals["vx"] == pytest.approx(8.0) and jumped[6].signals["vx"] == pytest.approx(8.0)

    def test_too_few_poses(self):
        one = g.ego_motion_from_poses([0.0], np.eye(4)[None], 0)
        assert all(math.isnan(one[k]) for k in ("vx", "vy", "ax", "ay", "yaw_rate"))
        two = g.ego_motion_from_poses([0.0, 0.5], np.stack([_planar_pose(0, 0, 0), _planar_pose(5, 0, 0)]), 1)
        assert two["vx"] == pytest.approx(10.0) and two["vy"] == pytest.approx(0.0)
        assert two["yaw_rate"] == pytest.approx(0.0)
        assert math.isnan(two["ax"]) and math.isnan(two["ay"])

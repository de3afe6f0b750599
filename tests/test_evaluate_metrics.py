"""gwdata evaluate's metrics on hand-made cases with known answers."""

import math

import numpy as np
import pytest

from gwdata import geometry
from gwmodel import score_targets as st
from gwmodel.evaluate import baselines, depth, planning, pose


def random_rotation(rng):
    q = rng.normal(size=4)
    return geometry.quat_wxyz_to_matrix(q / np.linalg.norm(q))


# ------------------------------------------------------------------------------------------------ pose
def test_umeyama_recovers_a_known_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3)) * [5, 2, 1]
    R, s, t = random_rotation(rng), 2.5, np.array([3.0, -1.0, 7.0])
    dst = s * src @ R.T + t
    s2, R2, t2 = pose.umeyama(src, dst)
    assert s2 == pytest.approx(s, rel=1e-12)
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, t, atol=1e-10)
    # a reflected cloud still gets a proper rotation (det +1)
    _, R3, _ = pose.umeyama(src, src * [1, 1, -1])
    assert np.linalg.det(R3) == pytest.approx(1.0)
    # coinciding source points: the best similarity maps everything to the target centroid
    s4, _, t4 = pose.umeyama(np.zeros((5, 3)), dst[:5])
    assert s4 == 0.0
    np.testing.assert_allclose(t4, dst[:5].mean(0))


def camera_path(rng, F=8):
    """Camera-from-world poses of a camera driving forward (OpenCV z) with small turns."""
    yaw = np.cumsum(rng.normal(0, 0.05, F))
    T_world_ego = geometry.make_se3(geometry.rotation_z(yaw), np.stack([np.arange(F) * 4.0, np.cumsum(yaw), 0 * yaw], 1))
    T_ego_cam = geometry.make_se3(np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float), [1.5, 0, 1.5])
    return T_world_ego @ T_ego_cam  # T_world_cam


def test_chained_relative_poses_give_poses_in_the_first_camera():
    T_world_cam = camera_path(np.random.default_rng(1))
    rel = geometry.relative_poses(T_world_cam)
    chained = pose.chain_relative(rel)
    np.testing.assert_allclose(chained, geometry.invert_se3(T_world_cam[0]) @ T_world_cam, atol=1e-9)


def test_ate_rpe_vanish_for_a_similar_trajectory_and_count_errors_otherwise():
    rng = np.random.default_rng(2)
    gt = pose.chain_relative(geometry.relative_poses(camera_path(rng)))
    # the prediction: the truth seen through a Sim(3) (another scale and frame)
    S = geometry.make_se3(random_rotation(rng), [1.0, 2.0, 3.0])
    pred = S @ gt
    pred[:, :3, 3] = 0.3 * pred[:, :3, 3]
    e = pose.trajectory_errors(pred, gt)
    assert e["ate"] < 1e-9 and e["rpe_trans"] < 1e-9 and e["rpe_rot_deg"] < 1e-6
    assert e["scale"] == pytest.approx(1 / 0.3)
    # one frame's rotation 2 degrees off: only the two pairs touching it have rotation error of 2 degrees
    bad = gt.copy()
    bad[4, :3, :3] = bad[4, :3, :3] @ geometry.rotation_z(math.radians(2.0))
    e = pose.trajectory_errors(bad, gt)
    assert e["ate"] < 1e-9
    assert e["rpe_rot_deg"] == pytest.approx(math.sqrt(2 * 2.0 ** 2 / 7), rel=1e-6)


def test_pose_pool_decodes_9d_encodings_and_skips_unknown_poses():
    rng = np.random.default_rng(3)
    rel = geometry.relative_poses(camera_path(rng))
    K = np.array([[100.0, 0, 55.5], [0, 100.0, 27.5], [0, 0, 1]])
    enc = geometry.extrinsic_to_pose_encoding(rel, np.repeat(K[None], len(rel), 0), (56, 112))
    pool = pose.PosePool()
    assert pool.add("m", pose.decode_relative(enc, (56, 112)), rel)
    assert pool.result()["m"]["ate"] < 1e-9
    unknown = rel.copy()
    unknown[3] = np.nan
    assert not pool.add("m", rel, unknown)
    assert pool.result()["m"]["sequences"] == 1


# ------------------------------------------------------------------------------------------------ depth
def test_scaled_prediction_is_exact_after_alignment():
    rng = np.random.default_rng(4)
    gt = rng.uniform(2, 80, (4, 20, 30))
    gt[:, :3] = 0  # unknown pixels do not count
    for mode, pred in (("scale", 0.37 * gt), ("scale_shift", 0.37 * gt + 1.5)):
        pool = depth.DepthPool()
        assert pool.add("k", np.where(gt > 0, pred, 5.0), gt, mode)
        r = pool.result()["k"]
        assert r["abs_rel"] == pytest.approx(0.0, abs=1e-6), mode
        assert r["delta_1.25"] == 1.0 and r["pixels"] == 4 * 17 * 30
    pool = depth.DepthPool()
    pool.add("k", 1.1 * gt, gt, "metric")
    assert pool.result()["k"]["abs_rel"] == pytest.approx(0.1)
    assert pool.result()["k"]["delta_1.25"] == 1.0
    pool.add("j", 1.3 * gt, gt, "metric")
    assert pool.result()["j"]["delta_1.25"] == 0.0


def test_scale_alignment_is_robust_to_outliers():
    rng = np.random.default_rng(5)
    gt = rng.uniform(2, 80, 1000)
    pred = 0.5 * gt
    pred[:50] *= 10  # 5 % gross outliers
    p, d = depth.align(pred, gt, "scale")
    assert np.median(np.abs(p - d) / d) < 1e-3  # the inliers are exact
    assert depth.scale_irls(pred, gt) == pytest.approx(2.0, rel=1e-3)


def test_sequences_pool_pixel_weighted():
    gt_a, gt_b = np.full((1, 10, 10), 10.0), np.full((1, 10, 30), 10.0)
    pool = depth.DepthPool()
    pool.add("k", 1.2 * gt_a, gt_a, "metric")  # 100 pixels at 0.2
    pool.add("k", 1.0 * gt_b, gt_b, "metric")  # 300 pixels at 0
    r = pool.result()["k"]
    assert r["abs_rel"] == pytest.approx(0.2 * 100 / 400) and r["sequences"] == 2
    assert not pool.add("k", gt_a, np.zeros_like(gt_a), "scale")  # no ground truth: skipped


def test_row_median_reference():
    ref = baselines.RowMedianDepth()
    d1 = np.zeros((2, 3, 4))
    d1[:, 0] = 10.0
    d1[:, 1] = [[1, 2, 3, 0], [4, 5, 6, 7]]
    ref.add("src", d1)
    m = ref.maps()["src"]
    assert m.shape == (3, 4)
    np.testing.assert_allclose(m[0], 10.0, atol=baselines.BIN_M)
    np.testing.assert_allclose(m[1], 4.0, atol=baselines.BIN_M)  # median of 1..7
    np.testing.assert_allclose(m[2], 10.0, atol=baselines.BIN_M)  # no ground truth: the whole source's median


# ------------------------------------------------------------------------------------------------ planning
def make_inputs(expert, boxes=None, v0=(10.0, 0.0)):
    B = expert.shape[0]
    if boxes is None:
        boxes = np.zeros((B, 9, 0, 7))
    es = np.full((B, 10), np.nan)
    es[:, :2], es[:, 5] = v0, 0.0
    batch = {"trajectory": expert, "ego_status": es, "ego_status_valid": np.isfinite(es),
             "agents": {"boxes": boxes, "valid": np.ones(boxes.shape[:3], bool)},
             "meta": [{"ego_origin": "rear_axle"}] * B}
    return st.clip_inputs(batch), batch


def straight(speed, B=1):
    t = np.arange(1, 9) * 0.5
    traj = np.stack([speed * t, 0 * t, 0 * t], -1)
    return np.repeat(traj[None], B, 0)


def test_l2_of_a_shifted_trajectory():
    expert = straight(10.0)
    plan = expert + [3.0, 4.0, 0.2]
    out = planning.l2_at_horizons(plan, expert)
    for h in ("1s", "2s", "3s", "4s", "avg"):
        assert out[f"l2_{h}"][0] == pytest.approx(5.0)
    # the waypoint at the horizon, not an average up to it
    plan = expert.copy()
    plan[0, 1, 0] += 2.0  # the 1 s waypoint only
    out = planning.l2_at_horizons(plan, expert)
    assert out["l2_1s"][0] == pytest.approx(2.0) and out["l2_2s"][0] == 0.0


def test_collision_rate_of_a_trajectory_driven_through_a_box():
    expert = straight(10.0)
    # a parked car centred 25 m ahead: the ego's box (front bumper 4.05 m ahead of the rear axle) reaches it
    # at the 2 s waypoint (rear axle at 20 m), not at 1.5 s (15 m)
    boxes = np.zeros((1, 9, 1, 7))
    boxes[0, :, 0] = [25.0, 0.0, 0.8, 4.5, 2.0, 1.6, 0.0]
    inputs, _ = make_inputs(expert, boxes)
    m = planning.plan_metrics(expert, inputs)
    assert [m[f"collision_{h}s"][0] for h in (1, 2, 3, 4)] == [0.0, 1.0, 1.0, 1.0]
    assert m["nc"][0] == 0.0 and m["pdms"][0] == 0.0
    # moved 3 m to the side it is missed
    boxes[0, :, 0, 1] = 3.0
    m = planning.plan_metrics(expert, make_inputs(expert, boxes)[0])
    assert [m[f"collision_{h}s"][0] for h in (1, 2, 3, 4)] == [0.0] * 4 and m["pdms"][0] == pytest.approx(1.0)


def test_constant_velocity_baseline_on_a_straight_constant_speed_drive():
    expert = straight(10.0, B=2)
    inputs, batch = make_inputs(expert)
    batch["ego_status_valid"][1, 0] = False  # clip 1's velocity is unknown: no plan
    cv = planning.constant_velocity_plan(batch["ego_status"], batch["ego_status_valid"])
    np.testing.assert_allclose(cv[0], expert[0], atol=1e-12)
    assert np.isnan(cv[1]).all()
    m = planning.plan_metrics(cv, inputs)
    assert m["l2_4s"][0] == pytest.approx(0.0) and np.isnan(m["l2_4s"][1]) and np.isnan(m["pdms"][1])
    # NAVSIM's constant-velocity agent drives straight ahead at the speed, whatever the velocity's direction
    es = np.array([[6.0, 8.0] + [0.0] * 8])
    cv = planning.constant_velocity_plan(es, np.ones_like(es, bool))
    np.testing.assert_allclose(cv[0, :, 0], 10.0 * np.arange(1, 9) * 0.5)
    np.testing.assert_allclose(cv[0, :, 1:], 0.0)


def test_mean_pool_leaves_nan_out():
    pool = planning.MeanPool()
    pool.add("m", {"a": np.array([1.0, np.nan, 3.0])})
    pool.add("m", {"a": np.array([5.0])})
    assert pool.result()["m"] == {"a": 3.0, "clips": 3}


def test_clip_choice_is_evenly_spaced_and_deterministic():
    from gwmodel.evaluate.runner import choose

    assert choose(10, None) == list(range(10)) and choose(3, 5) == [0, 1, 2]
    assert choose(13, 3) == [0, 6, 12] and choose(13, 1) == [0]

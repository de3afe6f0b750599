"""The map-free PDM-score approximation on hand-made scenes with known answers."""

import math

import numpy as np
import pytest

from gwmodel import score_targets as st

T = 8
TIMES = np.arange(1, T + 1) * st.STEP_S


def straight(speed, accel=0.0, y=0.0):
    """(8, 3) poses along +x from rest-free start: x = v t + a t^2 / 2 (stopping at v = 0)."""
    t = TIMES
    if accel < 0:
        t = np.minimum(t, speed / -accel)
    x = speed * t + 0.5 * accel * t ** 2
    return np.stack([x, np.full(T, y), np.zeros(T)], axis=-1)


def make_batch(expert, agents=(), v0=None, origin="rear_axle"):
    """One clip: ``agents`` is a list of (9, 7) box tracks (None rows = invisible at that time)."""
    n = len(agents)
    boxes = np.zeros((1, T + 1, n, 7), np.float32)
    valid = np.zeros((1, T + 1, n), bool)
    for j, track in enumerate(agents):
        for t, box in enumerate(track):
            if box is not None:
                boxes[0, t, j], valid[0, t, j] = box, True
    es = np.full((1, 10), np.nan, np.float32)
    v = np.asarray(expert[0, :2]) / st.STEP_S if v0 is None else np.asarray(v0)
    es[0, :2], es[0, 5] = v, 0.0
    return {"trajectory": np.asarray(expert, np.float32)[None], "ego_status": es,
            "ego_status_valid": np.isfinite(es), "agents": {"boxes": boxes, "valid": valid},
            "meta": [{"ego_origin": origin}]}


def stopped_box(x, y=0.0, length=4.5, width=2.0, yaw=0.0):
    return [[x, y, 0.8, length, width, 1.6, yaw]] * (T + 1)


def score(props, batch):
    return st.score_targets(np.asarray(props, np.float64)[None], batch)


# ------------------------------------------------------------------------------------------------ geometry
def test_box_overlap_separating_axes():
    ov = st.boxes_overlap
    # axis-aligned unit squares (half-extents 0.5): touching at x = 1 counts, a gap does not
    assert ov([0, 0], 0, .5, .5, [1.0, 0], 0, .5, .5)
    assert not ov([0, 0], 0, .5, .5, [1.01, 0], 0, .5, .5)
    # a square turned 45 degrees reaches sqrt(2)/2 along x: overlaps at 1.2, not at 1.3
    assert ov([0, 0], 0, .5, .5, [1.2, 0], math.pi / 4, .5, .5)
    assert not ov([0, 0], 0, .5, .5, [1.3, 0], math.pi / 4, .5, .5)
    # corner-to-corner diagonal gap: the axis-aligned bounding boxes overlap but the boxes do not
    assert not ov([0, 0], math.pi / 4, 1.0, 0.2, [1.0, -1.0], math.pi / 4, 1.0, 0.2)
    # a segment (zero width) crossing a box
    assert ov([0, 0], math.pi / 2, 0.0, 3.0, [0.0, 0.0], 0.0, 0.5, 0.5)
    assert not ov([0, 0], 0.0, 1.0, 1.0, [np.nan, 0.0], 0.0, 1.0, 1.0)


def test_spline_reproduces_a_quadratic_with_its_start_slope():
    t = np.arange(9) * 0.5
    y = 3 + 2 * t - 0.7 * t ** 2
    val, d1, d2, d3 = st.spline_derivatives(y, 0.5, v0=2.0)
    td = np.arange(41) * 0.1
    np.testing.assert_allclose(val, 3 + 2 * td - 0.7 * td ** 2, atol=1e-9)
    np.testing.assert_allclose(d1, 2 - 1.4 * td, atol=1e-9)
    np.testing.assert_allclose(d2, -1.4, atol=1e-9)
    np.testing.assert_allclose(d3, 0.0, atol=1e-9)


def test_kinematics_of_a_circle():
    # constant speed 10 m/s on a circle of radius 50 m: yaw rate 0.2 rad/s, lateral acceleration 2 m/s^2
    w, r = 0.2, 50.0
    t = np.arange(9) * 0.5
    poses = np.stack([r * np.sin(w * t), r * (1 - np.cos(w * t)), w * t], axis=-1)
    kin = st.kinematics(poses, v0=[10.0, 0.0], yaw_rate0=w)
    np.testing.assert_allclose(kin["speed"], 10.0, rtol=2e-3)
    np.testing.assert_allclose(kin["yaw_rate"], w, rtol=1e-3)
    np.testing.assert_allclose(kin["lat_accel"], r * w ** 2, rtol=1e-2)
    np.testing.assert_allclose(kin["lon_accel"], 0.0, atol=0.05)
    assert st.comfort(kin) == 1.0


# ------------------------------------------------------------------------------------------------ sub-scores
def test_free_road_expert_scores_one():
    expert = straight(10.0)
    out = score([expert], make_batch(expert))
    for k in ("score", "nc", "dac", "ep", "ttc", "comfort"):
        assert out[k].shape == (1, 1)
        assert out[k][0, 0] == pytest.approx(1.0), k


def test_driving_through_a_stopped_box_is_an_at_fault_collision():
    expert = straight(10.0)
    out = score([expert, straight(2.0)], make_batch(expert, [stopped_box(25.0)]))
    assert out["nc"][0, 0] == 0.0 and out["score"][0, 0] == 0.0
    # the slow proposal stops short of it (front bumper at 8 + 4.05 m): no collision, only less progress
    assert out["nc"][0, 1] == 1.0
    assert out["ep"][0, 1] == pytest.approx(8.0 / 40.0)
    sub = st.pdm_subscores(np.stack([expert, straight(2.0)])[None], st.clip_inputs(
        make_batch(expert, [stopped_box(25.0)])))
    assert sub["collision"].tolist() == [[True, False]]


def test_rear_ended_by_a_faster_agent_is_not_at_fault():
    expert = straight(5.0)
    # an agent 8 m behind at 10 m/s catches up and drives into the ego's rear
    track = [[-8.0 + 10.0 * i * st.STEP_S, 0.0, 0.8, 4.5, 2.0, 1.6, 0.0] for i in range(T + 1)]
    out = st.pdm_subscores(expert[None, None], st.clip_inputs(make_batch(expert, [track])))
    assert out["collision"][0, 0]
    assert out["nc"][0, 0] == 1.0


def test_lateral_contact_with_a_moving_agent_is_not_at_fault_without_a_map():
    expert = straight(10.0)
    # an agent alongside, drifting into the ego's side at the same forward speed
    track = [[1.5 + 10.0 * i * st.STEP_S, 3.0 - 0.2 * i, 0.8, 4.5, 2.0, 1.6, 0.0] for i in range(T + 1)]
    out = st.pdm_subscores(expert[None, None], st.clip_inputs(make_batch(expert, [track])))
    assert out["collision"][0, 0] and out["nc"][0, 0] == 1.0


def test_braking_to_a_stop_just_behind_a_box_fails_ttc_only():
    # 8 m/s at -2 m/s^2: stops after 16 m at t = 4 s with the front bumper at 20.05 m; the box starts at 20.25 m
    prop = straight(8.0, accel=-2.0)
    expert = prop.copy()
    batch = make_batch(expert, [stopped_box(20.25 + 2.25)], v0=[8.0, 0.0])
    out = score([prop], batch)
    assert out["nc"][0, 0] == 1.0
    assert out["ttc"][0, 0] == 0.0
    assert out["comfort"][0, 0] == 1.0
    assert out["score"][0, 0] == pytest.approx((5 * 1.0 + 5 * 0.0 + 2 * 1.0) / 12)
    # the same stop 2 m earlier keeps a safe gap: TTC holds
    far = make_batch(expert, [stopped_box(22.25 + 2.25)], v0=[8.0, 0.0])
    assert score([prop], far)["ttc"][0, 0] == 1.0


def test_ttc_ignores_agents_that_are_not_ahead():
    expert = straight(10.0)
    # an agent passing close on the left, never overlapping the ego box itself but within 0.5 s of its sweep
    track = [[10.0 * i * st.STEP_S + 8.0, 2.4, 0.8, 4.5, 2.0, 1.6, 0.0] for i in range(T + 1)]
    out = score([expert], make_batch(expert, [track]))
    assert out["ttc"][0, 0] == 1.0 and out["nc"][0, 0] == 1.0


def test_progress_is_relative_to_the_expert():
    expert = straight(10.0)  # 40 m
    props = [straight(5.0), straight(10.0, y=1.0), straight(12.0), -straight(3.0)]
    out = score(props, make_batch(expert))
    np.testing.assert_allclose(out["ep"][0], [0.5, 1.0, 1.0, 0.0], atol=1e-9)
    # a nearly stationary expert (< 5 m): every collision-free proposal gets full progress
    slow = straight(1.0)
    np.testing.assert_allclose(score(props, make_batch(slow))["ep"][0], 1.0)


def test_comfort_bounds():
    expert = straight(10.0)
    # yaw rate 1.2 rad/s > 0.95
    t = TIMES
    spin = np.stack([np.zeros(T), np.zeros(T), 1.2 * t], axis=-1)
    # 10 m/s to a stop within 1 s: -10 m/s^2 < -4.05
    brake = straight(10.0, accel=-10.0)
    # a gentle 1 m/s^2 acceleration stays comfortable
    gentle = straight(10.0, accel=1.0)
    # a weave: +-1 m lateral every 0.5 s
    weave = expert.copy()
    weave[:, 1] = np.where(np.arange(T) % 2 == 0, 1.0, -1.0)
    out = score([spin, brake, gentle, weave], make_batch(expert, v0=[10.0, 0.0]))
    assert out["comfort"][0].tolist() == [0.0, 0.0, 1.0, 0.0]


def test_torch_in_torch_out_and_missing_expert():
    import torch

    expert = straight(10.0)
    batch = make_batch(expert, [stopped_box(25.0)])
    batch = {k: (torch.from_numpy(v) if isinstance(v, np.ndarray) else v) for k, v in batch.items()}
    batch["agents"] = {k: torch.from_numpy(v) for k, v in batch["agents"].items()}
    props = torch.tensor(np.stack([expert, straight(2.0)])[None], dtype=torch.float32, requires_grad=True)
    out = st.score_targets(props, batch)
    assert set(out) == {"score", "nc", "dac", "ep", "ttc", "comfort"}
    assert all(v.dtype == torch.float32 and v.shape == (1, 2) and not v.requires_grad for v in out.values())
    assert out["nc"].tolist() == [[0.0, 1.0]]
    batch["trajectory"] = torch.full((1, 8, 3), float("nan"))
    out = st.score_targets(props, batch)
    assert torch.isnan(out["score"]).all() and torch.isnan(out["ep"]).all()
    assert out["nc"].tolist() == [[0.0, 1.0]]


def test_footprint_follows_the_ego_origin():
    expert = straight(0.0)
    # a box whose rear edge is 3.0 m ahead of the origin: a rear-axle footprint (front at 4.05 m) touches it, a
    # box-centred one (front at 2.59 m) does not
    batch = make_batch(expert, [stopped_box(3.0 + 2.25)], v0=[0.0, 0.0])
    inp = st.clip_inputs(batch)
    assert st.pdm_subscores(expert[None, None], inp)["collision"][0, 0]
    batch["meta"] = [{"ego_origin": "box_bottom_centre"}]
    assert not st.pdm_subscores(expert[None, None], st.clip_inputs(batch))["collision"][0, 0]

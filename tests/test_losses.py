"""gwmodel.losses on hand-made cases with known values, and the guards (masks, NaN, padding, too few pixels)."""

import math

import pytest
import torch

import gwmodel
from gwmodel import losses as L
from gwmodel.config import apply_overrides
from tests.modelbatch import make_batch


@pytest.fixture(scope="module")
def cfg():
    # unit geometry scale and no frame threshold so hand-computed values stay readable
    return apply_overrides(gwmodel.preset("tiny"), ["heads.geometry_scale=1.0", "loss.min_valid_pixels=1"])


def test_huber_matches_streamvggt_form():
    x = torch.tensor([0.05, -0.3, 0.1])
    torch.testing.assert_close(L.huber(x, 0.1), torch.tensor([0.0125, 0.25, 0.05]))


def test_camera_loss_gamma_weighted_average(cfg):
    gt = torch.full((1, 2, 9), 0.05)
    gt[0, 1] = float("nan")  # an unknown pose: masked, not propagated
    preds = [torch.full((1, 2, 9), 0.2, requires_grad=True), torch.full((1, 2, 9), 0.1, requires_grad=True)]
    valid = torch.ones(1, 2, dtype=torch.bool)
    got = L.camera_loss(preds, gt, valid, cfg)
    # iteration 0: error 0.15 > delta -> Huber 0.15 - 0.05 on every component, (1 + 1 + 0.5) x that, weight 0.6;
    # iteration 1: error 0.05 -> 0.5 * 0.05^2 / 0.1 = 0.0125, weight 1; averaged over the 2 iterations
    expected = (0.6 * 2.5 * 0.1 + 1.0 * 2.5 * 0.0125) / 2
    assert abs(float(got.detach()) - expected) < 1e-6
    got.backward()
    assert float(preds[0].grad[0, 1].abs().sum()) == 0.0


def test_camera_translation_compared_in_head_units():
    c = apply_overrides(gwmodel.preset("tiny"), ["heads.geometry_scale=0.1"])
    gt = torch.zeros(1, 1, 9)
    pred = torch.zeros(1, 1, 9)
    pred[..., 0] = 3.0  # 3 m = 0.3 head units -> linear branch of Huber: 0.3 - 0.05
    got = L.camera_loss([pred], gt, torch.ones(1, 1, dtype=torch.bool), c)
    assert abs(float(got.detach()) - (0.3 - 0.05) / 3) < 1e-6


def test_depth_loss_hand_case_with_sparse_pairs(cfg):
    pred = torch.tensor([[[[2.0, 3.0], [4.0, 5.0]]]], requires_grad=True)
    gt = torch.tensor([[[[1.0, 3.0], [0.0, 7.0]]]])  # (1, 0) unknown
    conf = torch.tensor([[[[2.0, 1.0], [1.0, 3.0]]]])
    mask = L.pixel_mask(gt, torch.ones(1, 1, dtype=torch.bool), 1)
    got = L.regression_loss(pred, conf, gt, mask, cfg)
    main = (2 * 1 + 1 * 0 + 3 * 2) / 3
    reg = (math.log(2) + math.log(3)) / 3
    # pairs with both pixels valid: (0,0)-(0,1): |0 - 1| * conf 1; (0,1)-(1,1): |-2 - 0| * conf 3 -> 7 / 2 pairs
    grad = 7 / 2
    assert abs(float(got.detach()) - (main - 0.1 * reg + grad)) < 1e-5
    got.backward()
    assert float(pred.grad[0, 0, 1, 0]) == 0.0  # the unknown pixel gets no gradient from any term


def test_point_loss_sums_xyz(cfg):
    gt = torch.ones(1, 1, 1, 2, 3)
    pred = gt.clone()
    pred[0, 0, 0, 0] = torch.tensor([2.0, 0.0, 1.5])  # L1 = 1 + 1 + 0.5
    conf = torch.ones(1, 1, 1, 2)
    mask = L.pixel_mask(gt, torch.ones(1, 1, dtype=torch.bool), 1)
    got = L.regression_loss(pred, conf, gt, mask, apply_overrides(cfg, ["loss.grad_weight=0"]))
    assert abs(float(got.detach()) - 2.5 / 2) < 1e-6


def test_nan_targets_are_masked_like_unknown(cfg):
    pred = torch.rand(1, 1, 4, 4) + 1
    conf = torch.rand(1, 1, 4, 4) + 1
    gt = torch.rand(1, 1, 4, 4) * 5 + 1
    gt_nan, gt_zero = gt.clone(), gt.clone()
    gt_nan[0, 0, 1, 2], gt_zero[0, 0, 1, 2] = float("nan"), 0.0
    ok = torch.ones(1, 1, dtype=torch.bool)
    a = L.regression_loss(pred, conf, gt_nan, L.pixel_mask(gt_nan, ok, 1), cfg)
    b = L.regression_loss(pred, conf, gt_zero, L.pixel_mask(gt_zero, ok, 1), cfg)
    assert torch.isfinite(a) and float(a) == pytest.approx(float(b))


def test_too_few_pixels_give_an_exact_zero_in_the_graph(cfg):
    c = apply_overrides(cfg, ["loss.min_valid_pixels=5"])
    pred = torch.rand(1, 2, 2, 2, requires_grad=True)
    conf = (torch.rand(1, 2, 2, 2) + 1).requires_grad_()
    gt = torch.ones(1, 2, 2, 2)
    mask = L.pixel_mask(gt, torch.ones(1, 2, dtype=torch.bool), c.loss.min_valid_pixels)  # 4 < 5 per frame
    got = L.regression_loss(pred, conf, gt, mask, c)
    assert float(got.detach()) == 0.0 and got.requires_grad
    got.backward()
    assert float(pred.grad.abs().sum()) == 0.0


def test_trajectory_min_over_proposals_with_decay(cfg):
    gt = torch.tensor([[[1.0, 0.0, math.pi - 0.1]]])  # (B=1, T=1, 3)
    s0 = torch.tensor([[[[2.0, 0.0, math.pi - 0.1]], [[9.0, 9.0, 0.0]]]])  # best: L1 1/3
    s1 = torch.tensor([[[[1.5, 0.0, -math.pi + 0.1]], [[0.0, 0.0, 0.0]]]])  # best: (0.5 + 0.2 wrapped) / 3
    valid = torch.ones(1, dtype=torch.bool)
    got = L.trajectory_loss([s0, s1], gt, valid, cfg)
    assert float(got.detach()) == pytest.approx(0.5 * (1 / 3) + (0.5 + 0.2) / 3, abs=1e-5)


def test_score_bce_masks_nan_targets():
    scores = torch.tensor([[0.0, 2.0, 5.0]])
    targets = torch.tensor([[1.0, 0.0, float("nan")]])
    got = L.score_loss(scores, targets, torch.ones(1, dtype=torch.bool))
    assert float(got.detach()) == pytest.approx((math.log(2) + math.log(1 + math.e ** 2)) / 2, abs=1e-6)


def _fake_out(batch, cfg, requires_grad=True):
    g = torch.Generator().manual_seed(0)
    B, F, H, W = batch["depth"].shape
    n_obs = batch["meta"][0]["n_obs"]
    R, T, K = cfg.action.num_proposals, cfg.action.num_waypoints, cfg.world.num_chunks

    def r(*shape, lo=0.0, hi=1.0):
        return (lo + (hi - lo) * torch.rand(*shape, generator=g)).requires_grad_(requires_grad)

    poses = [r(B, n_obs, 9) for _ in range(cfg.heads.camera_iters)]
    trajs = [r(B, R, T, 3, lo=-5, hi=5) for _ in range(5)]
    return {"pose_enc_list": poses, "pose_enc": poses[-1], "depth": r(B, n_obs, H, W, lo=1, hi=20),
            "depth_conf": r(B, n_obs, H, W, lo=1, hi=3), "points": r(B, n_obs, H, W, 3, lo=-5, hi=20),
            "points_conf": r(B, n_obs, H, W, lo=1, hi=3), "future_depth": r(B, K, H, W, lo=1, hi=20),
            "future_depth_conf": r(B, K, H, W, lo=1, hi=3), "trajectories": trajs, "trajectory": trajs[-1],
            "scores": r(B, R, lo=-2, hi=2)}


def _take(d, i):
    out = {}
    for k, v in d.items():
        if k == "meta":
            out[k] = v[i:i + 1]
        elif isinstance(v, list):
            out[k] = [x[i:i + 1] for x in v]
        else:
            out[k] = v[i:i + 1]
    return out


def test_padding_clips_contribute_nothing(cfg):
    batch = make_batch(2, hw=(28, 28), n_obs=2, n_fut=4)
    out = _fake_out(batch, cfg)
    targets = torch.rand(2, cfg.action.num_proposals)
    only_first = L.compute_losses(_take(out, 0), _take(batch, 0), cfg, "3", targets[:1])
    padded = dict(batch, meta=[batch["meta"][0], dict(batch["meta"][1], mix_padding=True)])
    padded["depth"] = batch["depth"].clone()
    padded["depth"][1] = 1e4  # garbage that would dominate if it counted
    both = L.compute_losses(out, padded, cfg, "3", targets)
    assert set(both.terms) == {"camera", "depth", "points", "wm", "traj", "score"}
    for k in both.terms:
        assert float(both.terms[k]) == pytest.approx(float(only_first.terms[k]), rel=1e-5), k
    for k in ("depth_l1", "future_depth_l1", "traj_l1"):
        assert both.errors[k] == pytest.approx(only_first.errors[k], rel=1e-5)


def test_stage_terms_and_weights(cfg):
    batch = make_batch(1, hw=(28, 28), n_obs=2, n_fut=4)
    out = _fake_out(batch, cfg)
    for stage, terms in L.STAGE_TERMS.items():
        res = L.compute_losses(out, batch, cfg, stage)
        assert set(res.terms) == set(terms) - {"score"}  # no score targets given
    c = apply_overrides(cfg, ["loss.depth_weight=3.0", "loss.traj_weight=0.5"])
    res = L.compute_losses(out, batch, c, "2-plan", torch.rand(1, cfg.action.num_proposals))
    expected = sum(res.terms[k] * w for k, w in (("camera", 1.0), ("depth", 3.0), ("points", 1.0), ("traj", 0.5),
                                                 ("score", 1.0)))
    assert float(res.total) == pytest.approx(float(expected), rel=1e-6)
    res.total.backward()
    assert out["trajectories"][0].grad is not None and float(out["trajectories"][0].grad.abs().sum()) > 0


def test_nothing_valid_keeps_the_graph(cfg):
    batch = make_batch(1, hw=(28, 28), n_obs=2, n_fut=4)
    batch["meta"] = [dict(batch["meta"][0], mix_padding=True)]
    out = _fake_out(batch, cfg)
    res = L.compute_losses(out, batch, cfg, "3", torch.rand(1, cfg.action.num_proposals))
    assert float(res.total) == 0.0 and res.total.requires_grad
    assert math.isnan(res.errors["depth_l1"]) and math.isnan(res.errors["traj_l1"])
    res.total.backward()


def test_plain_errors_in_metres(cfg):
    batch = make_batch(1, hw=(28, 28), n_obs=2, n_fut=4)
    out = _fake_out(batch, cfg, requires_grad=False)
    out["depth"] = batch["depth"][:, :2] + 2.0
    out["future_depth"] = batch["depth"][:, 2:6] - 0.5
    best = batch["trajectory"][:, None].repeat(1, cfg.action.num_proposals, 1, 1) + 10
    best[:, 3] = batch["trajectory"] + torch.tensor([0.3, -0.1, 0.0])
    out["trajectories"][-1] = out["trajectory"] = best
    res = L.compute_losses(out, batch, apply_overrides(cfg, ["heads.geometry_scale=0.1"]), "3")
    assert res.errors["depth_l1"] == pytest.approx(2.0, abs=1e-4)
    assert res.errors["future_depth_l1"] == pytest.approx(0.5, abs=1e-4)
    assert res.errors["traj_l1"] == pytest.approx(0.2, abs=1e-5)


def test_scale_normalize_option_is_scale_invariant(cfg):
    c = apply_overrides(cfg, ["backbone.scale_normalize=true", "loss.grad_weight=0"])
    g = torch.Generator().manual_seed(0)
    gt = torch.rand(1, 2, 4, 4, generator=g) * 20 + 1
    pred = gt * 1.3 + torch.rand(1, 2, 4, 4, generator=g)
    conf = torch.ones(1, 2, 4, 4)
    mask = L.pixel_mask(gt, torch.ones(1, 2, dtype=torch.bool), 1)
    a = L.regression_loss(pred, conf, gt, mask, c)
    b = L.regression_loss(pred * 7.0, conf, gt * 3.0, mask, c)  # any metric scale on either side
    assert float(a) == pytest.approx(float(b), rel=1e-5)
    plain = L.regression_loss(pred * 7.0, conf, gt * 3.0, mask, apply_overrides(c, ["backbone.scale_normalize=false"]))
    assert float(plain) != pytest.approx(float(b), rel=1e-2)

"""GeoWorldAD model: output shapes, block causality, streaming == causal batch, GeoAD == GeoWorldAD at init,
future-depth loss never updates the DPT depth head. Tiny config on 112x56 clips."""

import copy

import pytest
import torch

import gwmodel
from gwmodel.config import apply_overrides
from gwmodel.losses import compute_losses
from tests.modelbatch import make_batch

HW = (56, 112)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def cfg():
    return gwmodel.preset("tiny")


@pytest.fixture(scope="module")
def model(cfg):
    torch.manual_seed(0)
    return gwmodel.build_model(cfg).eval()


@pytest.fixture(scope="module")
def batch():
    return make_batch(2, hw=HW, n_obs=2, n_fut=4, seed=1)


def test_output_shapes_every_stage(model, cfg, batch):
    B, F = batch["images"].shape[:2]
    H, W = HW
    R, T, K = cfg.action.num_proposals, cfg.action.num_waypoints, cfg.world.num_chunks
    with torch.no_grad():
        for stage, S in (("1", F), ("2-world", 2), ("2-plan", 2), ("3", 2)):
            out = model(batch, stage)
            assert len(out["pose_enc_list"]) == cfg.heads.camera_iters
            assert all(p.shape == (B, S, 9) for p in out["pose_enc_list"])
            assert out["pose_enc"] is out["pose_enc_list"][-1]
            assert out["depth"].shape == out["depth_conf"].shape == out["points_conf"].shape == (B, S, H, W)
            assert out["points"].shape == (B, S, H, W, 3)
            assert bool((out["depth"] > 0).all()) and bool((out["depth_conf"] > 1).all())
            world, plan = stage in ("2-world", "3"), stage in ("2-plan", "3")
            assert ("future_depth" in out) == world and ("trajectory" in out) == plan
            if world:
                assert out["future_depth"].shape == out["future_depth_conf"].shape == (B, K, H, W)
                assert out["q_fut"].shape == (B, K, cfg.world.num_latents, cfg.world.width)
            if plan:
                n_stages = 4 + (stage == "3")
                assert len(out["trajectories"]) == n_stages
                assert all(t.shape == (B, R, T, 3) for t in out["trajectories"])
                assert out["scores"].shape == (B, R)
                assert bool((out["trajectory"][..., 2].abs() < torch.pi).all())
            assert all(v.dtype == torch.float32 for v in out.values() if torch.is_tensor(v))


def test_stage_errors(cfg, batch):
    geoad = gwmodel.build_model(apply_overrides(cfg, ["world.enabled=false"]))
    with pytest.raises(ValueError, match="2-world"):
        geoad(batch, "2-world")
    with pytest.raises(ValueError, match="stage"):
        geoad(batch, "4")
    bad = dict(batch, images=batch["images"][:, :, :50])
    with pytest.raises(ValueError, match="multiple of the patch size"):
        geoad(bad, "1")


def _frames(out, upto):
    keys = ("depth", "depth_conf", "points", "points_conf", "pose_enc")
    return [out[k][:, :upto] for k in keys] + [p[:, :upto] for p in out["pose_enc_list"]]


def test_causal_frames_do_not_see_the_future(model, batch):
    changed = copy.copy(batch)
    imgs = batch["images"].clone()
    imgs[:, 3:] = torch.randint(0, 255, imgs[:, 3:].shape, dtype=torch.uint8)
    changed["images"] = imgs
    with torch.no_grad():
        a, b = model(batch, "1"), model(changed, "1")
    for x, y in zip(_frames(a, 3), _frames(b, 3)):
        torch.testing.assert_close(x, y, rtol=1e-5, atol=1e-5)
    assert not torch.allclose(a["depth"][:, 3:], b["depth"][:, 3:])  # the changed frames do change


@pytest.mark.parametrize("window,chunks", [(None, (1, 1, 1, 1, 1, 1)), (None, (2, 3, 1)), (2, (1, 1, 1, 1, 1, 1)),
                                           (3, (2, 1, 3))])
def test_streaming_equals_causal_batch(cfg, batch, window, chunks):
    c = apply_overrides(cfg, [f"backbone.window_frames={'null' if window is None else window}"])
    torch.manual_seed(0)
    m = gwmodel.build_model(c).eval()
    with torch.no_grad():
        ref = m(batch, "1")
        state, parts, start = m.init_stream(), [], 0
        for n in chunks:
            out, state = m.stream(batch["images"][:, start:start + n], state)
            parts.append(out)
            start += n
            if window is not None:
                assert state.cached_frames <= window - 1
            else:
                assert state.cached_frames == start
    for key in ("depth", "depth_conf", "points", "points_conf", "pose_enc"):
        torch.testing.assert_close(torch.cat([p[key] for p in parts], 1), ref[key], rtol=1e-4, atol=1e-4)
    for i in range(cfg.heads.camera_iters):
        torch.testing.assert_close(torch.cat([p["pose_enc_list"][i] for p in parts], 1), ref["pose_enc_list"][i],
                                   rtol=1e-4, atol=1e-4)


def test_streaming_world_and_plan_match_batch(model, batch):
    with torch.no_grad():
        ref = model(batch, "3")
        state = model.init_stream()
        for t in range(2):
            out, state = model.stream(batch["images"][:, t:t + 1], state, batch["ego_status"],
                                      batch["ego_status_valid"])
    for key in ("future_depth", "trajectory", "scores"):
        torch.testing.assert_close(out[key], ref[key], rtol=1e-4, atol=1e-4)


def test_window_changes_what_a_frame_sees(cfg, batch):
    torch.manual_seed(0)
    full = gwmodel.build_model(cfg).eval()
    windowed = gwmodel.build_model(apply_overrides(cfg, ["backbone.window_frames=2"])).eval()
    windowed.load_state_dict(full.state_dict())
    with torch.no_grad():
        a, b = full(batch, "1"), windowed(batch, "1")
    torch.testing.assert_close(a["depth"][:, :2], b["depth"][:, :2])  # frames 0, 1 see the same frames
    assert not torch.allclose(a["depth"][:, 2:], b["depth"][:, 2:])


def test_future_stage_starts_as_geoad(cfg, model, batch):
    geoad = gwmodel.build_model(apply_overrides(cfg, ["world.enabled=false"])).eval()
    missing, unexpected = geoad.load_state_dict(model.state_dict(), strict=False)
    assert not missing
    assert unexpected and all(k.startswith(("world_model.", "action_model.future_stage.")) for k in unexpected)
    with torch.no_grad():
        full, plain = model(batch, "3"), geoad(batch, "3")
    assert len(full["trajectories"]) == 5 and len(plain["trajectories"]) == 4
    assert torch.equal(full["trajectory"], plain["trajectory"])
    assert torch.equal(full["trajectories"][3], full["trajectories"][4])
    assert torch.equal(full["scores"], plain["scores"])


def test_future_depth_loss_leaves_the_depth_head_alone(cfg, batch):
    torch.manual_seed(0)
    m = gwmodel.build_model(cfg).train()
    out = m(batch, "2-world")
    wm = compute_losses(out, batch, cfg, "2-world").terms["wm"]
    wm.backward()
    head = [p.grad for p in m.depth_head.parameters()]
    assert all(g is None or bool((g == 0).all()) for g in head)
    world = [p.grad for p in m.world_model.parameters() if p.grad is not None]
    assert world and sum(float(g.abs().sum()) for g in world) > 0
    # ...and it reaches upstream: the backbone learns from future depth too
    assert float(m.aggregator.global_blocks[-1].mlp.fc2.weight.grad.abs().sum()) > 0


def test_ego_status_unknown_entries_are_masked(model):
    status = torch.tensor([[5.0, 0, 0, 0, float("nan"), 0.1, 0, 1, 0, 0]])
    valid = torch.tensor([[True, True, True, True, True, True, True, True, True, True]])
    a = model.ego_encoder(status, valid)
    b = model.ego_encoder(torch.nan_to_num(status, nan=123.0), valid & torch.isfinite(status))
    assert torch.isfinite(a).all()
    torch.testing.assert_close(a, b)


def test_paper_preset_size_by_config_alone():
    with torch.device("meta"):
        m = gwmodel.build_model(gwmodel.preset("paper"))
    core = [p for n, p in m.named_parameters() if n.split(".")[0] in ("aggregator", "camera_head", "depth_head",
                                                                      "point_head")]
    assert sum(p.numel() for p in core) == 1_190_596_120
    assert m.action_model.queries.shape == (64, 8, 1024)
    assert m.world_model.latents.shape == (4, 64, 1024)


def test_gradient_checkpointing_changes_nothing_but_memory(cfg, batch):
    torch.manual_seed(0)
    plain = gwmodel.build_model(cfg).train()
    ckpt = gwmodel.build_model(apply_overrides(cfg, ["backbone.grad_checkpointing=true"])).train()
    ckpt.load_state_dict(plain.state_dict())
    losses = []
    for m in (plain, ckpt):
        res = compute_losses(m(batch, "1"), batch, cfg, "1")
        res.total.backward()
        losses.append(float(res.total.detach()))
    assert losses[0] == pytest.approx(losses[1], rel=1e-6)
    for (n, a), b in zip(plain.aggregator.named_parameters(), ckpt.aggregator.parameters()):
        if a.grad is not None:
            torch.testing.assert_close(a.grad, b.grad, rtol=1e-4, atol=1e-6, msg=n)

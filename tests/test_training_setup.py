"""The training set-up (docs/training.md, "The training set-up"): every default pinned, the trajectory loss in
metres and radians, the freezing rule, fp32 heads under autocast, DINOv2 gradient checkpointing, the stage-3
assembly switch and the loss-spike bound on a tiny run at the demo's settings."""

import math

import pytest
import torch

import gwmodel
from gwmodel import losses as L
from gwmodel.config import apply_overrides
from gwmodel.train import checkpoint as ckpt
from gwmodel.train.command import resolve_config
from gwmodel.train.freeze import FROZEN_PREFIXES, resolve_freeze
from gwmodel.train.spikes import run_spikes, spikes
from gwmodel.train.trainer import TrainSpec, train
from tests.modelbatch import make_batch

pytestmark = pytest.mark.usefixtures("one_torch_thread")

# section.key -> the default, for every entry of docs/training.md's set-up table
PINNED = {
    "loss.camera_weight": 1.0, "loss.depth_weight": 1.0, "loss.points_weight": 1.0, "loss.wm_weight": 1.0,
    "loss.traj_weight": 1.0, "loss.score_weight": 1.0, "loss.huber_delta": 0.1, "loss.camera_gamma": 0.6,
    "loss.camera_component_weights": [1.0, 1.0, 0.5], "loss.alpha": 0.1, "loss.grad_weight": 1.0,
    "loss.grad_scales": 1, "loss.min_valid_pixels": 100, "loss.traj_decay": 0.5, "loss.traj_xy_scale": 1.0,
    "backbone.scale_normalize": False, "backbone.grad_checkpointing": False,
    "backbone.patch_embed_checkpointing": True, "heads.geometry_scale": 0.1, "heads.fp32": True,
    "train.freeze": None, "train.stage3_backbone": "plan", "action.score_reads_trajectory": True,
    "optim.lr_stage1": 1e-4, "optim.lr_stage2": 1e-4, "optim.lr_stage3": 1e-5, "optim.weight_decay": 0.05,
    "optim.betas": [0.9, 0.999], "optim.warmup_steps": 1000, "optim.min_lr_ratio": 0.01, "optim.grad_clip": 1.0,
    "optim.score_lr_scale": 10.0,
}
# what the tiny preset changes for CPU runs (everything else in PINNED it shares with the paper)
TINY = {"optim.lr_stage1": 1e-3, "optim.lr_stage2": 1e-3, "optim.lr_stage3": 3e-4, "optim.weight_decay": 0.0,
        "optim.warmup_steps": 10}


def _get(cfg, key):
    sec, name = key.split(".")
    return getattr(getattr(cfg, sec), name)


def _changed(v):
    if v is None:
        return "true"
    if isinstance(v, bool):
        return "false" if v else "true"
    if isinstance(v, str):
        return "world" if v == "plan" else "plan"
    if isinstance(v, list):
        return str([x * 0.5 for x in v])
    if isinstance(v, int):
        return str(v + 1)
    return str(v * 0.5)


def test_every_default_is_pinned_and_settable():
    paper, tiny = gwmodel.preset("paper"), gwmodel.preset("tiny")
    assert {k: _get(paper, k) for k in PINNED} == PINNED
    assert {k: _get(tiny, k) for k in PINNED} == {**PINNED, **TINY}
    for key, value in PINNED.items():
        cfg = apply_overrides(paper, [f"{key}={_changed(value)}"])
        assert _get(cfg, key) != value, key
    with pytest.raises(ValueError, match="stage3_backbone"):
        apply_overrides(paper, ["train.stage3_backbone=both"])
    with pytest.raises(ValueError, match="traj_xy_scale"):
        apply_overrides(paper, ["loss.traj_xy_scale=0"])


def test_trajectory_loss_is_metres_and_radians_whatever_the_geometry_scale():
    gt = torch.zeros(1, 1, 3)
    prop = torch.tensor([[[[1.0, 2.0, 0.3]]]])  # 1 m, 2 m, 0.3 rad off
    valid = torch.ones(1, dtype=torch.bool)
    for scale in (0.1, 1.0):
        cfg = apply_overrides(gwmodel.preset("tiny"), [f"heads.geometry_scale={scale}"])
        assert float(L.trajectory_loss([prop], gt, valid, cfg)) == pytest.approx((1 + 2 + 0.3) / 3, abs=1e-6)
    cfg = apply_overrides(gwmodel.preset("tiny"), ["loss.traj_xy_scale=0.1"])  # the former decametre units
    assert float(L.trajectory_loss([prop], gt, valid, cfg)) == pytest.approx((0.1 + 0.2 + 0.3) / 3, abs=1e-6)


def test_scorer_reads_each_proposals_own_waypoints():
    """The same pooled features with other waypoints score otherwise (the scorer judges geometry, not the query
    slot); with the switch off the scorer sees features only; the embedding is detached from the proposals."""
    from gwmodel.model.action_model import ActionModel

    torch.manual_seed(0)
    on = ActionModel(geo_dim=8, dim=16, num_proposals=3, num_waypoints=2, num_heads=2, num_stages=1,
                     future_stage=False, xy_unit=10.0, score_reads_trajectory=True)
    off = ActionModel(geo_dim=8, dim=16, num_proposals=3, num_waypoints=2, num_heads=2, num_stages=1,
                      future_stage=False, xy_unit=10.0, score_reads_trajectory=False)
    assert off.score_traj is None
    geo, ego = [torch.randn(1, 5, 8)], torch.randn(1, 1, 16)
    out = on(geo, ego)
    # scores = score_head(pooled + W traj): recompute with the waypoints zeroed and the bias only
    with torch.no_grad():
        on.score_traj.weight.zero_()
        same_features = on(geo, ego)["scores"]
    assert not torch.allclose(out["scores"], same_features)
    torch.manual_seed(1)
    on.score_traj.weight.data.normal_()
    out = on(geo, ego)
    out["scores"].sum().backward()
    assert on.score_traj.weight.grad is not None and on.score_traj.weight.grad.abs().sum() > 0
    # no score gradient reaches the decoder through the waypoints: only through the pooled query features
    dec_grad = on.decoder.fc2.weight.grad
    assert dec_grad is None or float(dec_grad.abs().sum()) == 0.0


def test_scorer_trains_at_its_own_rate():
    from gwmodel.train.optim import _decayed, build_optimizer

    for scale in (10.0, 1.0):
        cfg = apply_overrides(gwmodel.preset("tiny"), [f"optim.score_lr_scale={scale}", "optim.weight_decay=0.05"])
        model = gwmodel.build_model(cfg)
        opt, sched = build_optimizer(model, cfg, "2-plan")
        names = {id(p): n for n, p in model.named_parameters()}
        decayed = _decayed(model)
        for _ in range(12):
            sched.step()
        seen = 0
        for g in opt.param_groups:
            for p in g["params"]:
                n = names[id(p)]
                scorer = "score_" in n
                assert g["lr"] == pytest.approx(sched.lr * (scale if scorer else 1.0)), n
                # weight decay as everywhere else: linear weights only
                assert g["weight_decay"] == (0.05 if id(p) in decayed else 0.0), n
                seen += 1
        assert seen == sum(1 for p in model.parameters())
        assert len(opt.param_groups) == (4 if scale != 1.0 else 2)


def test_freeze_rule():
    assert resolve_freeze(None, pretrained=True) and not resolve_freeze(None, pretrained=False)
    assert resolve_freeze(None, False, [False, True]) and not resolve_freeze(None, False, [False])
    assert not resolve_freeze(False, pretrained=True) and resolve_freeze(True, pretrained=False)


def _official(tmp_path, cfg):
    torch.manual_seed(5)
    src = gwmodel.build_model(cfg).state_dict()
    official = {k: v.clone() for k, v in src.items() if k.startswith(("aggregator.", "camera_head.", "depth_head.",
                                                                       "point_head."))}
    path = tmp_path / "official.pth"
    torch.save(official, path)
    return path, official


def test_pretrained_run_freezes_patch_embed_and_tokens_bit_identically(tiny_mix, tmp_path):
    cfg = resolve_config("tiny", "1", steps=3, lr=2e-3)
    path, official = _official(tmp_path, cfg)
    ends, lines = {}, []
    spec = TrainSpec(data=str(tiny_mix.mix), stage="1", cfg=cfg, out=tmp_path / "run", pretrained=str(path),
                     workers=0, progress=False, hooks={"end": lambda m, r: ends.setdefault("m", m)})
    assert train(spec, echo=lines.append) == 0
    assert any(x.startswith("freeze: patch embed and camera/register tokens") for x in lines), lines
    model = ends["m"]
    frozen = [n for n, _ in model.named_parameters() if n.startswith(FROZEN_PREFIXES)]
    assert frozen and {"aggregator.camera_token", "aggregator.register_token"} <= set(frozen)
    after = ckpt.load_tensors(ckpt.resolve_checkpoint(tmp_path / "run"))
    for n in frozen:
        assert torch.equal(after[n], official[n]), n
    moved = [n for n, p in model.named_parameters() if n not in frozen and n in official
             and not torch.equal(after[n], official[n])]
    assert moved  # the rest trains
    state = ckpt.load_state(ckpt.resolve_checkpoint(tmp_path / "run"))
    n_train = sum(1 for n, _ in model.named_parameters() if n not in frozen)
    assert state["frozen"] is True
    # AdamW holds the trainable tensors only, so no moments for a frozen one
    groups = state["optimizer"]["param_groups"]
    assert sum(len(g["params"]) for g in groups) == n_train
    assert state["optimizer"]["state"] and set(state["optimizer"]["state"]) <= {i for g in groups for i in g["params"]}
    # a stage-2 run from it inherits the rule; train.freeze=false overrides it
    lines2 = []
    spec2 = TrainSpec(data=str(tiny_mix.datasets["openscene"]), stage="2-world", out=tmp_path / "w",
                      cfg=resolve_config("tiny", "2-world", steps=1), init=(str(tmp_path / "run"),), workers=0,
                      progress=False)
    assert train(spec2, echo=lines2.append) == 0
    assert any(x.startswith("freeze: patch embed") for x in lines2)
    lines3 = []
    spec3 = TrainSpec(data=str(tiny_mix.mix), stage="1", cfg=resolve_config("tiny", "1", steps=1,
                                                                            sets=["train.freeze=false"]),
                      out=tmp_path / "unfrozen", pretrained=str(path), workers=0, progress=False)
    assert train(spec3, echo=lines3.append) == 0
    assert any(x.startswith("freeze: nothing") for x in lines3), lines3


def _head_dtypes(model, batch, stage):
    seen = {}

    def hook(name):
        def fn(mod, inp, out):
            if isinstance(out, torch.Tensor):
                seen.setdefault(name.split(".")[0], set()).add(out.dtype)
        return fn

    hs = [m.register_forward_hook(hook(n)) for n, m in model.named_modules()
          if isinstance(m, (torch.nn.Linear, torch.nn.Conv2d))]
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(batch, stage)
    for h in hs:
        h.remove()
    return seen, out


def test_heads_run_in_fp32_under_bf16_autocast():
    batch = make_batch(1, n_obs=2, n_fut=4)
    for fp32 in (True, False):
        cfg = apply_overrides(gwmodel.preset("tiny"), [f"heads.fp32={str(fp32).lower()}"])
        torch.manual_seed(0)
        model = gwmodel.build_model(cfg).eval()
        seen, out = _head_dtypes(model, batch, "2-world")
        assert seen["aggregator"] == {torch.bfloat16}  # autocast is on for the trunk
        for head in ("camera_head", "depth_head", "point_head"):
            assert seen[head] == ({torch.float32} if fp32 else {torch.bfloat16}), (fp32, head, seen[head])
        if fp32:
            assert out["depth"].dtype == out["future_depth"].dtype == torch.float32


def test_dinov2_blocks_are_checkpointed_while_they_train(monkeypatch):
    from gwmodel.model import patch_embed as pe

    calls = []
    real = pe.checkpoint

    def counting(fn, *a, **k):
        calls.append(1)
        return real(fn, *a, **k)

    monkeypatch.setattr(pe, "checkpoint", counting)
    torch.manual_seed(0)
    vit = pe.DinoV2(img_size=28, patch_size=14, embed_dim=32, depth=3, num_heads=2, num_register_tokens=2,
                    grad_checkpointing=True).train()
    ref = pe.DinoV2(img_size=28, patch_size=14, embed_dim=32, depth=3, num_heads=2, num_register_tokens=2).train()
    ref.load_state_dict(vit.state_dict())
    x = torch.rand(2, 3, 28, 42)
    vit(x).square().sum().backward()
    ref(x).square().sum().backward()
    assert len(calls) == 3
    for (n, a), (_, b) in zip(vit.named_parameters(), ref.named_parameters()):
        if a.grad is not None:
            torch.testing.assert_close(a.grad, b.grad, msg=n)
    calls.clear()
    vit.requires_grad_(False)
    vit(x)
    assert not calls  # frozen: nothing to recompute
    # the paper config passes the switch down (built on the meta device: no memory)
    with torch.device("meta"):
        paper = gwmodel.build_model(gwmodel.preset("paper"))
    assert paper.aggregator.patch_embed.grad_checkpointing is True


def test_spike_rule():
    rows = [{"step": i + 1, "loss": v} for i, v in enumerate([1.0, 10, 9, 8, 60, 7, 6, None, 30])]
    assert spikes(rows, warmup=2) == [(5, 60.0, 8.5)]  # 30 at step 9 is under 5x the median 8
    assert spikes(rows, warmup=0) == [(2, 10.0, 1.0), (5, 60.0, 8.5)]


def test_no_loss_spikes_at_the_demos_settings(tiny_mix, tmp_path):
    """Stage 1 then 2-plan (the stage whose fresh optimiser spiked most) at the demo's learning rate and warm-up:
    after warm-up no step's loss exceeds 5x the median of the (up to 20) steps before it."""
    from gwdata.commands.demo import FULL

    sets = [f"optim.warmup_steps={FULL.warmup_steps}"]
    runs = {}
    for stage, data, init in (("1", tiny_mix.mix, ()), ("2-plan", tiny_mix.datasets["openscene"], ("s1",))):
        cfg = resolve_config("tiny", stage, steps=14, lr=FULL.lr, sets=sets)
        out = tmp_path / stage
        spec = TrainSpec(data=str(data), stage=stage, cfg=cfg, out=out, init=tuple(str(tmp_path / i) for i in init),
                         workers=0, progress=False)
        assert train(spec, echo=lambda *a, **k: None) == 0
        runs[stage] = out
        (tmp_path / "s1").exists() or (tmp_path / "s1").symlink_to(out)
    for stage, out in runs.items():
        assert run_spikes(out, FULL.warmup_steps) == [], stage

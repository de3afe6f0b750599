"""`gwdata train` at the tiny config on the CPU, from the shared converted synthetic mix (tiny_mix, 112x56).

Every run here is real training of the real model; the runs are kept short (a few steps, one longer run) and
shared through module fixtures so the file stays within its time budget.
"""

import json
import os
import random
import signal

import pytest
import torch
from click.testing import CliRunner

from gwdata.commands import cli
from gwmodel.train import checkpoint as ckpt
from gwmodel.train.command import resolve_config
from gwmodel.train.trainer import TrainSpec, train

BASE = ["--config", "tiny", "--workers", "0", "--no-progress"]


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def _run_cli(*args):
    return CliRunner().invoke(cli, ["train", *BASE, *map(str, args)])


def _spec(data, stage, out, steps, hooks=None, init=(), resume=False, batch_size=None, grad_accum=None, lr=None,
          sets=()):
    cfg = resolve_config("tiny", stage, steps=steps, batch_size=batch_size, grad_accum=grad_accum, lr=lr, sets=sets)
    return TrainSpec(data=str(data), stage=stage, cfg=cfg, out=out, init=tuple(map(str, init)), resume=resume,
                     workers=0, progress=False, hooks=hooks or {})


def _metrics(run):
    return [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def stage1(tiny_mix, tmp_path_factory):
    """A 4-step stage-1 run on the 10:10:1:1 mix, checkpoints every 2 steps."""
    out = tmp_path_factory.mktemp("train") / "stage1"
    r = _run_cli("--data", tiny_mix.mix, "--stage", "1", "--out", out, "--steps", 4, "--ckpt-every", 2)
    assert r.exit_code == 0, r.output
    return out, r.output


@pytest.fixture(scope="module")
def stage2(tiny_mix, stage1, tmp_path_factory):
    """2-world and 2-plan runs of 3 steps each from the stage-1 run (OpenScene only)."""
    base = tmp_path_factory.mktemp("train2")
    runs = {}
    for stage in ("2-world", "2-plan"):
        out = base / stage
        r = _run_cli("--data", tiny_mix.datasets["openscene"], "--stage", stage, "--out", out, "--steps", 3,
                     "--init", stage1[0])
        assert r.exit_code == 0, r.output
        runs[stage] = (out, r.output)
    return runs


def test_stage1_run_folder_plan_and_metrics(stage1):
    out, output = stage1
    assert "global batch 2" in output and "openscene: 13 of 13 clips remain" in output
    assert "loss terms: camera on 26, depth on 26, points on 26 of 26 clips" in output
    assert "training from scratch" in output
    recs = _metrics(out)
    assert [r["step"] for r in recs] == [1, 2, 3, 4]  # tiny logs every step
    for r in recs:
        for k in ("loss", "loss/camera", "loss/depth", "loss/points", "lr", "grad_norm", "clips_per_s",
                  "data_wait", "depth_l1"):
            assert isinstance(r[k], float), k
        assert 0 <= r["data_wait"] < 1 and not r["skipped"]
    assert (out / "latest").read_text().strip() == "ckpt-4"
    assert sorted(p.name for p in out.glob("ckpt-*")) == ["ckpt-2", "ckpt-4"]
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["train"]["steps_stage1"] == 4
    state = ckpt.load_state(out / "ckpt-4")  # weights_only=True
    assert state["step"] == 4 and state["loader"]["consumed_samples"] == 8 and len(state["rng"]) == 1
    assert state["scheduler"]["step"] == 4
    model, cfg2 = ckpt.load_model_from(out)
    assert cfg2.train.steps_stage1 == 4 and not model.training


def test_resume_rules(stage1, tiny_mix):
    out, _ = stage1
    args = ["--data", tiny_mix.mix, "--stage", "1", "--out", out]
    r = _run_cli(*args, "--steps", 4)
    assert r.exit_code == 2 and "--resume" in r.output and "already holds a run" in r.output
    r = _run_cli(*args, "--steps", 4, "--resume")
    assert r.exit_code == 0 and "already finished" in r.output
    r = _run_cli(*args, "--steps", 5, "--resume")
    assert r.exit_code == 2 and "same --steps" in r.output
    r = _run_cli(*args, "--steps", 4, "--resume", "--set", "optim.warmup_steps=2")
    assert r.exit_code == 2 and "optim.warmup_steps" in r.output
    r = _run_cli("--data", tiny_mix.datasets["openscene"], "--stage", "2-world", "--out", out, "--steps", 4,
                 "--resume")
    assert r.exit_code == 2 and "stage 1" in r.output


def test_bad_input_is_one_line_before_compute(tiny_mix, tmp_path):
    out = tmp_path / "run"
    cases = [
        (["--data", tiny_mix.mix, "--stage", "1", "--pretrained", tmp_path / "missing.pth"], "does not exist"),
        (["--data", tiny_mix.mix, "--stage", "1", "--set", "backbone.patch_size=16"], "patch size 16"),
        (["--data", tiny_mix.datasets["paralleldomain"], "--stage", "2-plan"], "trajectory"),
        (["--data", tiny_mix.mix, "--stage", "1", "--set", "optim.nope=1"], "unknown key"),
        (["--data", tiny_mix.mix, "--stage", "1", "--set", "optim.lr=fast"], "optim.lr"),
        (["--data", tiny_mix.mix, "--stage", "1", "--cameras", "CAM_L0"], "CAM_L0"),
        (["--data", tiny_mix.datasets["openscene"], "--stage", "3", "--init", tmp_path], "two checkpoints"),
        (["--data", tmp_path, "--stage", "1"], "neither a mix"),
    ]
    for args, needle in cases:
        r = _run_cli(*args, "--out", out)
        assert r.exit_code == 2, (args, r.output)
        assert needle in r.output and r.output.count("\n") == 1, (args, r.output)
        assert not (out / "metrics.jsonl").exists()


def test_planning_stage_keeps_clips_with_a_trajectory_and_cameras(stage2):
    out, output = stage2["2-plan"]
    assert "openscene: 9 of 13 clips remain (4 no trajectory dropped)" in output
    assert "loss terms: traj on 9, score on 9, camera on 9, depth on 9, points on 9 of 9 clips" in output
    assert "init: " in output and "stage 1, step 4" in output
    recs = _metrics(out)
    assert all(isinstance(r["traj_l1"], float) and isinstance(r["loss/score"], float) for r in recs)
    world_out, world_output = stage2["2-world"]
    assert "wm on 13" in world_output
    assert all(isinstance(r["loss/wm"], float) for r in _metrics(world_out))
    # the subset dataset points at the original shards and goes through the same mixer
    mix = json.loads((out / "data" / "train.mix.json").read_text())
    assert mix["sources"][0]["clips"] == 9


def test_stage3_from_both_stage2_runs_plans_like_geoad_at_step0(stage2, tiny_mix, tmp_path):
    import gwmodel
    from gwdata.mix import MixDataset
    from gwmodel.train.initialise import load_stage3

    world_run, plan_run = stage2["2-world"][0], stage2["2-plan"][0]
    plan, cfg = ckpt.load_model_from(plan_run)
    model = gwmodel.build_model(cfg)
    lines = load_stage3(model, world_run, plan_run)
    assert any("zero-initialised" in x for x in lines)
    model.eval()
    batch = MixDataset(plan_run / "data" / "train.mix.json", batch_size=2).batch_at(0)
    with torch.no_grad():
        a = plan(batch, "2-plan")
        b = model(batch, "3")
    assert len(b["trajectories"]) == len(a["trajectories"]) + 1
    torch.testing.assert_close(b["trajectory"], a["trajectory"], rtol=0, atol=1e-6)
    torch.testing.assert_close(b["scores"], a["scores"], rtol=0, atol=1e-6)
    # and the command trains stage 3 from them at the stage-3 rate (paper 1e-5; tiny 3e-4, warmup cut to the run)
    r = _run_cli("--data", tiny_mix.datasets["openscene"], "--stage", "3", "--out", tmp_path / "s3", "--steps", 2,
                 "--init", world_run, "--init", plan_run)
    assert r.exit_code == 0, r.output
    recs = _metrics(tmp_path / "s3")
    assert recs[0]["lr"] == pytest.approx(3e-4)
    assert {"loss/wm", "loss/traj", "loss/score", "loss/depth"} <= set(recs[-1])


def test_stage3_backbone_from_either_stage2_run(stage2):
    """train.stage3_backbone: the aggregator, heads and ego MLP come from the named run; the planner always
    from 2-plan and the world model from 2-world."""
    import gwmodel
    from gwmodel.train.initialise import load_stage3

    world_run, plan_run = stage2["2-world"][0], stage2["2-plan"][0]
    w = ckpt.load_tensors(ckpt.resolve_checkpoint(world_run))
    p = ckpt.load_tensors(ckpt.resolve_checkpoint(plan_run))
    _, cfg = ckpt.load_model_from(plan_run)
    agg = [k for k in w if k.startswith("aggregator.") and not torch.equal(w[k], p[k])]
    assert agg  # the two runs' backbones differ, so the source is visible
    for side, src in (("plan", p), ("world", w)):
        model = gwmodel.build_model(cfg)
        load_stage3(model, world_run, plan_run, side)
        sd = model.state_dict()
        for k in agg + [k for k in sd if k.startswith(("depth_head.", "ego_encoder."))]:
            assert torch.equal(sd[k], src[k]), (side, k)
        for k in sd:
            if k.startswith("world_model."):
                assert torch.equal(sd[k], w[k]), k
            elif k.startswith("action_model.") and not k.startswith("action_model.future_stage."):
                assert torch.equal(sd[k], p[k]), k


def test_longer_run_learns_and_resume_is_bit_exact(tiny_mix, tmp_path):
    """One 30-step GeoAD run: depth_l1 and traj_l1 fall by >= 30 %. The same run stopped by SIGINT at a seeded
    random step, resumed, and stopped again 3 steps later, logs bit-identical losses on the same clips."""
    data = tiny_mix.datasets["openscene"]
    steps = 30
    # a shorter warmup, and the trajectory term (about 10x the others at the start) weighted down so that the
    # shared backbone learns depth within 30 steps too
    recipe = dict(lr=2e-3, sets=("optim.warmup_steps=5", "loss.traj_weight=0.1"))
    seen = {}

    def keys_into(store):
        def hook(step, micro, batch):
            store.setdefault(step, []).extend(m["key"] for m in batch["meta"])
        return hook

    ref = tmp_path / "ref"
    assert train(_spec(data, "2-plan", ref, steps, hooks={"batch": keys_into(seen)}, **recipe)) == 0
    recs = _metrics(ref)
    assert [r["step"] for r in recs] == list(range(1, steps + 1))

    def mean(key, rows):
        return sum(r[key] for r in rows) / len(rows)

    for key in ("depth_l1", "traj_l1"):
        first, last = mean(key, recs[:3]), mean(key, recs[-3:])
        assert last <= 0.7 * first, (key, first, last)

    k = random.Random(13).randint(3, 8)
    run = tmp_path / "stopped"
    seen2 = {}

    def stop_at(n):
        def hook(step, micro, batch):
            keys_into(seen2)(step, micro, batch)
            if step == n:
                os.kill(os.getpid(), signal.SIGINT)
        return hook

    assert train(_spec(data, "2-plan", run, steps, hooks={"batch": stop_at(k)}, **recipe)) == 130
    assert (run / "latest").read_text().strip() == f"ckpt-{k}"
    assert [r["step"] for r in _metrics(run)] == list(range(1, k + 1))
    assert train(_spec(data, "2-plan", run, steps, hooks={"batch": stop_at(k + 3)}, resume=True,
                       **recipe)) == 130
    got = _metrics(run)
    assert [r["step"] for r in got] == list(range(1, k + 4))  # each step once
    for a, b in zip(recs[:k + 3], got):
        for name in ("loss", "loss/traj", "loss/score", "loss/depth", "loss/points", "loss/camera", "lr",
                     "grad_norm", "depth_l1", "traj_l1"):
            assert a[name] == b[name], (a["step"], name, a[name], b[name])
    assert {s: seen[s] for s in seen2} == seen2


def test_nan_batch_is_skipped_and_three_in_a_row_stop(tiny_mix, tmp_path):
    def poison(steps):
        def hook(step, micro, batch):
            if step in steps:
                img = batch["images"].float() / 255.0
                img[0, 0, 0, 0, 0] = float("nan")
                batch["images"] = img
                return batch
        return hook

    out = tmp_path / "nan"
    code = train(_spec(tiny_mix.mix, "2-world", out, 6, hooks={"batch": poison({2, 4, 5, 6})}))
    assert code == 1
    recs = {r["step"]: r for r in _metrics(out)}
    assert recs[2]["skipped"] and recs[2]["loss"] is None and len(recs[2]["bad_keys"]) == 2
    assert not recs[3]["skipped"] and recs[3]["loss"] is not None and recs[3]["grad_norm"] is not None
    assert all(recs[s]["skipped"] for s in (4, 5, 6))
    state = ckpt.load_state(out / "ckpt-6")
    # the skipped steps advanced the loader and the schedule, never the optimiser
    assert state["loader"]["consumed_samples"] == 12 and state["scheduler"]["step"] == 6
    assert all(int(s["step"]) == 2 for s in state["optimizer"]["state"].values())
    assert all(torch.isfinite(t).all() for t in ckpt.load_tensors(out / "ckpt-6").values())


def test_sigkill_during_a_checkpoint_write_leaves_the_previous_one(stage1, tmp_path):
    import multiprocessing as mp
    import shutil

    run = tmp_path / "run"
    shutil.copytree(stage1[0], run)
    tensors = ckpt.load_tensors(run / "ckpt-4")
    state = ckpt.load_state(run / "ckpt-4")
    marker = tmp_path / "writing"

    def child():
        real = torch.save

        def slow_save(obj, f, *a, **k):
            real(obj, f, *a, **k)
            with open(f, "r+b") as fh:  # half the file is on disk when the kill comes
                fh.truncate(os.path.getsize(f) // 2)
            marker.write_text("x")
            import time
            time.sleep(60)

        torch.save = slow_save
        ckpt.write_checkpoint(run, 6, tensors, dict(state, step=6), keep_last=1)

    proc = mp.get_context("fork").Process(target=child)
    proc.start()
    import time
    for _ in range(600):
        if marker.exists() or not proc.is_alive():
            break
        time.sleep(0.05)
    assert marker.exists()
    os.kill(proc.pid, signal.SIGKILL)
    proc.join()
    assert (run / "latest").read_text().strip() == "ckpt-4"
    assert not (run / "ckpt-6").exists() and list(run.glob(".ckpt-6.tmp-*"))
    model, _ = ckpt.load_model_from(run)  # the previous checkpoint is whole
    assert ckpt.load_state(ckpt.resolve_checkpoint(run))["step"] == 4
    assert ckpt.remove_stale_temps(run) and not list(run.glob(".ckpt-*"))


DDP_WORKER = '''
import json, os, sys
import torch
torch.set_num_threads(1)
from safetensors.torch import save_file
from gwmodel.train.command import resolve_config
from gwmodel.train.trainer import TrainSpec, train

data, out, record = sys.argv[1:4]
seen = []

def batch(step, micro, b):
    seen.append([step, micro, [m["mix_position"] for m in b["meta"]], [m["key"] for m in b["meta"]]])

def end(model, rank):
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, f"{record}-{rank}.safetensors")
    with open(f"{record}-{rank}.json", "w") as f:
        json.dump(seen, f)

cfg = resolve_config("tiny", "2-world", steps=3, batch_size=2, grad_accum=1)
sys.exit(train(TrainSpec(data=data, stage="2-world", cfg=cfg, out=out, workers=0, progress=False, resume=True,
                         hooks={"batch": batch, "end": end})))
'''


def test_two_process_gloo_resume_matches_one_process_with_the_same_global_batch(tiny_mix, tmp_path):
    """A 1-process 2-world run on the 10:10:1:1 mix (batch 2 x 2 accumulation steps) stopped after step 1 is
    resumed under torchrun by 2 gloo processes (batch 2 each): the ranks read disjoint schedule positions that
    together are the 1-process run's global batches, end with identical weights, and match an uninterrupted
    1-process run to float tolerance."""
    import subprocess
    import sys

    from safetensors.torch import load_file

    single, positions = {}, []

    def end(model, rank):
        single.update({k: v.detach().clone() for k, v in model.state_dict().items()})

    def batch(step, micro, b):
        positions.append([step, micro, [m["mix_position"] for m in b["meta"]]])

    assert train(_spec(tiny_mix.mix, "2-world", tmp_path / "one", 3, batch_size=2, grad_accum=2,
                       hooks={"batch": batch, "end": end})) == 0

    def stop(step, micro, b):
        if step == 1 and micro == 1:
            os.kill(os.getpid(), signal.SIGINT)

    run = tmp_path / "ddp"
    assert train(_spec(tiny_mix.mix, "2-world", run, 3, batch_size=2, grad_accum=2, hooks={"batch": stop})) == 130
    script = tmp_path / "worker.py"
    script.write_text(DDP_WORKER)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                        str(script), str(tiny_mix.mix), str(run), str(tmp_path / "rank")],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "2 ranks x 1 accumulation step = global batch 4" in r.stdout and "resuming after step 1" in r.stdout
    seen = [json.loads((tmp_path / f"rank-{k}.json").read_text()) for k in (0, 1)]
    w0, w1 = (load_file(str(tmp_path / f"rank-{k}.safetensors")) for k in (0, 1))
    for step in (2, 3):
        p0 = [p for s, _, p, _ in seen[0] if s == step][0]
        p1 = [p for s, _, p, _ in seen[1] if s == step][0]
        assert not set(p0) & set(p1)  # disjoint schedule positions per rank ...
        # ... which together are the 1-process run's global batch of that step (its two micro-batches)
        assert p0 + p1 == [q for s, _, p in positions if s == step for q in p]
    for k in w0:
        assert torch.equal(w0[k], w1[k]), k  # DDP keeps the ranks identical
        torch.testing.assert_close(w0[k], single[k], rtol=1e-4, atol=1e-5)
    ref, got = _metrics(tmp_path / "one"), _metrics(run)
    assert [x["step"] for x in got] == [1, 2, 3]
    for a, b in zip(ref, got):
        assert b["loss"] == pytest.approx(a["loss"], rel=1e-5)
    # rank 0 wrote the checkpoint, with both ranks' RNG states
    assert len(ckpt.load_state(run / "ckpt-3")["rng"]) == 2


def test_config_file_then_options_then_set(tmp_path):
    f = tmp_path / "run.yaml"
    f.write_text("preset: tiny\noptim:\n  warmup_steps: 7\ntrain:\n  steps_plan: 11\n  batch_size: 3\n")
    cfg = resolve_config(str(f), "2-plan", batch_size=4, lr=5e-4, sets=["optim.lr=2e-4", "train.keep_last=2"])
    assert (cfg.optim.warmup_steps, cfg.train.steps_plan, cfg.train.batch_size) == (7, 11, 4)
    assert cfg.optim.lr == 2e-4 and cfg.train.keep_last == 2  # --set wins over --lr
    cfg = resolve_config(str(f), "2-plan", steps=5)
    assert cfg.train.steps_plan == 5 and cfg.train.steps_stage1 == 40
    from gwdata.errors import GwdataError

    with pytest.raises(GwdataError, match="train.batch_size"):
        resolve_config("tiny", "1", sets=["train.batch_size=0"])


def test_an_error_mid_run_keeps_the_completed_steps(tiny_mix, tmp_path):
    from gwdata.errors import GwdataError

    def broken(step, micro, batch):
        if step == 3:
            raise GwdataError("clip cannot be decoded (test)", "shard-000000.tar")

    out = tmp_path / "err"
    assert train(_spec(tiny_mix.datasets["openscene"], "2-world", out, 4, hooks={"batch": broken})) == 1
    state = ckpt.load_state(out / "ckpt-2")
    # the checkpoint is that of step 2: the batches the failed step fetched are served again on resume
    assert state["step"] == 2 and state["loader"]["consumed_samples"] == 4
    assert train(_spec(tiny_mix.datasets["openscene"], "2-world", out, 4, resume=True)) == 0
    assert [r["step"] for r in _metrics(out)] == [1, 2, 3, 4]


def test_stage1_from_an_official_layout_checkpoint(tiny_mix, tmp_path):
    """--pretrained goes through gwmodel.load_pretrained: a state dict in the official layout (here written from a
    tiny model, with a training wrapper's prefix and a track head) is loaded and reported; a shape mismatch is
    bad input before any step."""
    import gwmodel

    cfg = resolve_config("tiny", "1")
    torch.manual_seed(5)
    src = gwmodel.build_model(cfg).state_dict()
    official = {f"module.{k}": v for k, v in src.items() if k.startswith(("aggregator.", "camera_head.",
                                                                          "depth_head.", "point_head."))}
    official["module.track_head.fnet.weight"] = torch.zeros(3)
    path = tmp_path / "official.pth"
    torch.save(official, path)
    r = _run_cli("--data", tiny_mix.mix, "--stage", "1", "--out", tmp_path / "run", "--steps", 1,
                 "--pretrained", path)
    assert r.exit_code == 0, r.output
    assert f"pretrained: {path}" in r.output and f"loaded {len(official) - 1} tensors" in r.output
    assert "ignored 1 (track head)" in r.output
    k = next(k for k in official if k.endswith("camera_token"))
    official[k] = torch.zeros(1, 2, 1, 8)
    torch.save(official, path)
    r = _run_cli("--data", tiny_mix.mix, "--stage", "1", "--out", tmp_path / "run2", "--steps", 1,
                 "--pretrained", path)
    assert r.exit_code == 2 and "camera_token" in r.output and not (tmp_path / "run2" / "run.json").exists()


def test_checkpoints_keep_the_last_n_and_latest_names_the_newest(tmp_path):
    state = {"format": ckpt.STATE_FORMAT, "step": 0}
    for step in range(1, 6):
        ckpt.write_checkpoint(tmp_path, step, {"w": torch.full((2,), float(step))}, dict(state, step=step), 3)
    assert [s for s, _ in ckpt.checkpoints(tmp_path)] == [3, 4, 5]
    assert ckpt.resolve_checkpoint(tmp_path).name == "ckpt-5"
    # reaching a step again (a resume from an older checkpoint) replaces that folder whole
    ckpt.write_checkpoint(tmp_path, 4, {"w": torch.zeros(2)}, dict(state, step=4), 3)
    assert ckpt.resolve_checkpoint(tmp_path).name == "ckpt-4"
    assert torch.equal(ckpt.load_tensors(tmp_path / "ckpt-4")["w"], torch.zeros(2))
    assert not list(tmp_path.glob(".ckpt-*"))
    with pytest.raises(Exception, match="not a checkpoint folder"):
        ckpt.resolve_checkpoint(tmp_path / "ckpt-9")

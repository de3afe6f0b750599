"""Training over a dataset with one flipped byte: the corrupt clips are skipped (weighted 0), recorded and counted,
resumed and 2-process runs log the same losses as a straight one-process run, and the budget stops a run.

One copy of the shared OpenScene fixture (13 clips) gets one byte flipped in one frame; every clip holding that
frame fails its CRC32 check when read.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import tarfile

import pytest
from click.testing import CliRunner

import gwdata
from gwdata.commands import cli
from gwdata.mix import load_mix, write_mix
from gwmodel.train import checkpoint as ckpt
from gwmodel.train.trainer import train
from tests.test_train import DDP_WORKER, _metrics, _spec

pytestmark = pytest.mark.usefixtures("one_torch_thread")

BAD_POSITION = 5  # epoch position whose clip gets the flipped byte: step 2 of a global batch of 4


def _flip(path, offset):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x01
    path.write_bytes(bytes(data))


@pytest.fixture(scope="module")
def corrupt(tiny_mix, tmp_path_factory):
    """(mix manifest over the damaged copy, the damaged tar member's name, clip keys holding that frame)."""
    base = tmp_path_factory.mktemp("corrupt")
    folder = base / "openscene"
    shutil.copytree(tiny_mix.datasets["openscene"], folder)
    mix = base / "one.mix.json"
    write_mix([folder], "1", mix, seed=0)
    _, idx = load_mix(mix).schedule(0, BAD_POSITION, BAD_POSITION + 1)
    ds = gwdata.open_dataset(folder)
    row = ds.index.slice(int(idx[0]), 1).to_pylist()[0]
    j = row["member_names"].index("f1.jpg")
    off = row["member_offsets"][j]
    with tarfile.open(folder / row["shard"]) as tf:
        member = {m.offset_data: m.name for m in tf}[off]
    _flip(folder / row["shard"], off + row["member_sizes"][j] // 2)
    holders = set()
    for i in range(len(ds)):
        try:
            ds[i]
        except gwdata.errors.CorruptClip as e:
            assert e.record["member"] == member
            holders.add(ds.keys[i])
    assert row["key"] in holders and 1 < len(holders) < len(ds)
    return mix, member, holders


def _skips(run):
    p = run / "skipped_clips.jsonl"
    return [json.loads(x) for x in p.read_text().splitlines()] if p.exists() else []


def test_cli_run_with_workers_skips_and_records_the_corrupt_clips(corrupt, tmp_path):
    mix, member, holders = corrupt
    out = tmp_path / "run"
    r = CliRunner().invoke(cli, ["train", "--config", "tiny", "--no-progress", "--workers", "2", "--data", str(mix),
                                 "--stage", "2-world", "--out", str(out), "--steps", "2", "--batch-size", "2",
                                 "--grad-accum", "2"])
    assert r.exit_code == 0, r.output
    assert "Traceback" not in r.output
    lines = [x for x in r.output.splitlines() if "skipped a corrupt clip" in x]
    recs = _skips(out)
    assert lines and len(lines) == len(recs)
    for line, rec in zip(lines, recs):
        assert f"tar member {member} fails its CRC32 check" in line and f"clip {rec['clip']} frame " in line
        assert rec["member"] == member and rec["clip"] in holders and rec["frame"] is not None
        assert rec["shard"].endswith(".tar") and rec["reason"].startswith("fails its CRC32")
    assert BAD_POSITION in {rec["position"] for rec in recs}
    metrics = _metrics(out)
    assert sum(m["corrupt_clips"] for m in metrics) == len(recs) == metrics[-1]["corrupt_clips_total"]
    assert all(isinstance(m["loss"], float) for m in metrics)
    assert ckpt.load_state(out / "ckpt-2")["corrupt_clips"] == len(recs)
    assert f"{len(recs)} corrupt clip" in r.output.splitlines()[-1]


def test_resumed_and_two_process_runs_log_the_straight_runs_losses(corrupt, tmp_path):
    """Straight 1-process run (batch 2 x 2 accumulation) vs the same run stopped after step 1 and resumed in one
    process (identical losses), and resumed under torchrun by 2 gloo processes of batch 2 (global batch 4; the
    ranks see different corrupt clips, and the clip count is summed over them): same losses to float tolerance."""
    mix = corrupt[0]
    positions = []

    def batch(step, micro, b):
        positions.append([step, micro, [m["mix_position"] for m in b["meta"]],
                          [m["mix_padding"] for m in b["meta"]]])

    assert train(_spec(mix, "2-world", tmp_path / "one", 3, batch_size=2, grad_accum=2,
                       hooks={"batch": batch})) == 0
    # the schedule is untouched: step s reads positions 4(s-1) .. 4s-1; only the corrupt clips are weighted 0
    assert [q for _, _, p, _ in positions for q in p] == list(range(12))
    skipped = {r["position"] for r in _skips(tmp_path / "one")}
    assert skipped and [q for _, _, p, pad in positions for q, x in zip(p, pad) if x] == sorted(skipped)

    def stop(step, micro, b):
        if step == 1 and micro == 1:
            os.kill(os.getpid(), signal.SIGINT)

    run = tmp_path / "resumed"
    assert train(_spec(mix, "2-world", run, 3, batch_size=2, grad_accum=2, hooks={"batch": stop})) == 130
    shutil.copytree(run, tmp_path / "ddp")
    assert train(_spec(mix, "2-world", run, 3, batch_size=2, grad_accum=2, resume=True)) == 0
    ref = _metrics(tmp_path / "one")
    got = _metrics(run)
    assert [x["step"] for x in got] == [1, 2, 3]
    for a, b in zip(ref, got):
        for k in ("loss", "loss/depth", "loss/wm", "grad_norm", "corrupt_clips", "corrupt_clips_total"):
            assert a[k] == b[k], (a["step"], k)
    key = lambda r: (r["step"], r["position"], r["member"])  # noqa: E731
    assert sorted(map(key, _skips(run))) == sorted(map(key, _skips(tmp_path / "one")))

    script = tmp_path / "worker.py"
    script.write_text(DDP_WORKER)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                        str(script), str(mix), str(tmp_path / "ddp"), str(tmp_path / "rank")],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "2 ranks x 1 accumulation step = global batch 4" in r.stdout and "skipped a corrupt clip" in r.stdout
    seen = [json.loads((tmp_path / f"rank-{k}.json").read_text()) for k in (0, 1)]
    hit = [{q for s, _, p, _ in seen[k] for q in p if q in skipped and s > 1} for k in (0, 1)]
    assert hit[0] != hit[1]  # one rank read a corrupt clip the other did not
    ddp = _metrics(tmp_path / "ddp")
    for a, b in zip(ref, ddp):
        assert b["loss"] == pytest.approx(a["loss"], rel=1e-5), a["step"]
        # the gradient (its norm before clipping): each rank's loss scaled by the clips read on all ranks
        assert b["grad_norm"] == pytest.approx(a["grad_norm"], rel=1e-4), a["step"]
        assert b["corrupt_clips_total"] == a["corrupt_clips_total"]
    assert sorted(map(key, _skips(tmp_path / "ddp"))) == sorted(map(key, _skips(tmp_path / "one")))


def test_budget_stops_the_run_and_a_run_without_a_checkpoint_reruns_without_resume(corrupt, tmp_path):
    mix = corrupt[0]
    out = tmp_path / "run"
    args = ["train", "--config", "tiny", "--no-progress", "--workers", "0", "--data", str(mix), "--stage", "1",
            "--out", str(out), "--steps", "2", "--batch-size", "4"]
    r = CliRunner().invoke(cli, args + ["--max-bad-clips", "0"])
    assert r.exit_code == 1, r.output
    last = r.output.splitlines()[-1]
    # the first batch holds a corrupt clip: the run stops before its first step
    assert last.startswith("stopped at step 0 of 2: 1 corrupt clip skipped, over the budget of 0 (--max-bad-clips)")
    assert "skipped_clips.jsonl" in last and not ckpt.checkpoints(out)
    # no checkpoint was written: the same command starts the run again, without --resume
    r = CliRunner().invoke(cli, args + ["--max-bad-clips", "10"])
    assert r.exit_code == 0, r.output
    assert ckpt.load_state(out / "ckpt-2")["corrupt_clips"] == len(_skips(out)) > 0
    assert [m["step"] for m in _metrics(out)] == [1, 2]


def test_a_worker_error_is_one_line(tiny_mix, tmp_path):
    folder = tmp_path / "openscene"
    shutil.copytree(tiny_mix.datasets["openscene"], folder)
    shard = sorted((folder / "shards").glob("*.tar"))[0]
    os.rename(shard, tmp_path / "away.tar")
    out = tmp_path / "run"
    args = ["train", "--config", "tiny", "--no-progress", "--workers", "2", "--data", str(folder), "--stage", "1",
            "--out", str(out), "--steps", "1"]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code == 1, r.output
    assert "Traceback" not in r.output and "worker process" not in r.output
    last = r.output.splitlines()[-1]
    assert last == f"stopped at step 0 of 1 by an error: {shard}: shard is missing"


def test_a_step_whose_every_clip_is_corrupt_does_not_step_the_optimiser(corrupt, tmp_path):
    """Batch 1: a corrupt clip is the whole step. Its slot is filled from a neighbouring clip (weight 0), the step
    logs no loss, the optimiser does not step (AdamW would still decay the weights) and it is no bad step."""
    mix = corrupt[0]
    out = tmp_path / "run"
    steps = BAD_POSITION + 1
    assert train(_spec(mix, "1", out, steps, batch_size=1)) == 0
    empty = {r["step"] for r in _skips(out)}
    assert steps in empty and len(empty) < steps
    recs = {m["step"]: m for m in _metrics(out)}
    assert all(recs[s]["loss"] is None and not recs[s]["skipped"] for s in empty)
    assert all(isinstance(recs[s]["loss"], float) for s in set(recs) - empty)
    state = ckpt.load_state(out / f"ckpt-{steps}")
    assert {int(s["step"]) for s in state["optimizer"]["state"].values()} == {steps - len(empty)}
    assert state["bad_streak"] == 0 and state["scheduler"]["step"] == steps

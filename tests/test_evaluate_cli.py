"""`gwdata evaluate` from the command line on a tiny checkpoint trained a few steps on the shared tiny mix."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from gwdata.commands import cli

# GeoWorldAD's joint stage: world model and planner, so every metric group is measured
STAGE = "3"


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def tiny_run(tiny_mix, tmp_path_factory):
    """A tiny stage-3 run of 2 steps on the tiny mix's OpenScene clips (planning stages train on clips with a
    trajectory, which the dense-depth sources lack)."""
    from gwmodel.train.command import resolve_config
    from gwmodel.train.trainer import TrainSpec, train

    out = tmp_path_factory.mktemp("eval_run") / "run"
    cfg = resolve_config("tiny", STAGE, 2, 2, None, None, None, None, ())
    code = train(TrainSpec(data=str(tiny_mix.datasets["openscene"]), stage=STAGE, cfg=cfg, out=out, progress=False),
                 echo=lambda *a, **k: None)
    assert code == 0
    return out


def test_evaluate_writes_metrics_json_and_markdown(tiny_run, tiny_mix, tmp_path):
    out = tmp_path / "eval"
    r = CliRunner().invoke(cli, ["evaluate", "--checkpoint", str(tiny_run), "--data", str(tiny_mix.mix),
                                 "--out", str(out), "--clips", "2", "--no-progress"], obj={})
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["stage"] == "3" and doc["step"] == 2
    assert doc["clips"] == {"openscene": 2, "nuscenes": 2, "paralleldomain": 2, "realdrivesim": 2}
    os_ = doc["sources"]["openscene"]
    for method in ("model", "scene_blind_rows"):
        for mode in ("scale", "scale_shift", "metric"):
            v = os_["video_depth"][method][mode]
            assert 0 <= v["abs_rel"] and 0 <= v["delta_1.25"] <= 1 and v["pixels"] > 0
        assert set(os_["future_depth"][method]) == {"0.5s", "1s", "1.5s", "2s"}
    assert os_["pose"]["model"]["sequences"] == 2 and np.isfinite(os_["pose"]["model"]["ate"])
    # openscene's chosen clips include ones with an expert trajectory; planning is measured on those only
    plan = os_["planning"]
    assert set(plan) == {"model", "constant_velocity", "expert"}
    assert 1 <= plan["model"]["clips"] <= 2 and plan["expert"]["l2_4s"] == 0.0
    # the synthetic world's logged drive is collision-free and smooth: the approximation gives it full marks
    assert doc["all"]["planning"]["expert"]["pdms"] == 1.0
    for k in ("l2_1s", "l2_4s", "collision_2s", "nc", "ep", "ttc", "comfort", "pdms"):
        assert plan["model"][k] is not None
    # the dense-depth sources have no trajectory: no planning table for them
    assert "planning" not in doc["sources"]["realdrivesim"]
    assert doc["all"]["video_depth"]["model"]["scale"]["pixels"] == sum(
        doc["sources"][s]["video_depth"]["model"]["scale"]["pixels"] for s in doc["clips"])
    md = (out / "metrics.md").read_text()
    for s in ("## openscene (2 clips)", "## all sources (8 clips)", "scene-blind row median (reference)",
              "constant velocity (baseline)", "| model |", "ATE (m)", "L2 1s", "PDMS"):
        assert s in md, s


def test_evaluate_refuses_bad_input_in_one_line(tiny_run, tiny_mix, tmp_path):
    runner = CliRunner()
    r = runner.invoke(cli, ["evaluate", "--checkpoint", str(tmp_path), "--data", str(tiny_mix.mix),
                            "--out", str(tmp_path / "e")], obj={})
    assert r.exit_code == 2 and "not a checkpoint folder" in r.output
    r = runner.invoke(cli, ["evaluate", "--checkpoint", str(tiny_run), "--data", str(tmp_path / "nothing"),
                            "--out", str(tmp_path / "e")], obj={})
    assert r.exit_code == 2 and "no such dataset folder or mix manifest" in r.output
    assert len(r.output.strip().splitlines()) == 1
    r = runner.invoke(cli, ["evaluate", "--checkpoint", str(tiny_run), "--data", str(tiny_mix.mix),
                            "--out", str(tmp_path / "e"), "--device", "nonsense"], obj={})
    assert r.exit_code == 2 and "--device 'nonsense'" in r.output


def test_stage1_forward_on_one_dataset_folder(tiny_run, tiny_mix, tmp_path):
    """Stage 1 feeds all 8 frames: video depth covers every frame's ground truth; no future depth or plan of the
    model, while the baselines are still measured."""
    from gwdata import open_dataset

    out = tmp_path / "e1"
    folder = tiny_mix.datasets["nuscenes"]
    r = CliRunner().invoke(cli, ["evaluate", "--checkpoint", str(tiny_run), "--data", str(folder), "--out", str(out),
                                 "--clips", "1", "--stage", "1", "--no-progress"], obj={})
    assert r.exit_code == 0, r.output
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["stage"] == "1" and doc["clips"] == {"nuscenes": 1}
    res = doc["sources"]["nuscenes"]
    gt = open_dataset(folder, fields=["meta", "depth"])[0]["depth"]
    assert res["video_depth"]["model"]["metric"]["pixels"] == int((gt > 0).sum())
    assert set(res["future_depth"]) == {"scene_blind_rows"}
    assert "model" not in res.get("planning", {})


def _damage(ds, clip: int, member: str):
    """Flip one byte in the middle of ``member`` of clip ``clip``; returns the member's name in the tar."""
    import tarfile

    row = ds.index.slice(clip, 1).to_pylist()[0]
    j = row["member_names"].index(member)
    path = ds.folder / row["shard"]
    with tarfile.open(path) as tf:
        name = {m.offset_data: m.name for m in tf}[row["member_offsets"][j]]
    data = bytearray(path.read_bytes())
    data[row["member_offsets"][j] + row["member_sizes"][j] // 2] ^= 1
    path.write_bytes(bytes(data))
    return name


def test_corrupt_clips_are_skipped_and_each_pass_counts_clips_once(tiny_run, tiny_mix, tmp_path):
    import shutil

    import gwdata
    from gwmodel.evaluate import runner

    folder = tmp_path / "openscene"
    shutil.copytree(tiny_mix.datasets["openscene"], folder)
    ds = gwdata.open_dataset(folder)
    # the first clip's first depth frame and the last clip's last image are each held by that clip alone
    depth_member = _damage(ds, 0, "f0.depth.png")
    image_member = _damage(ds, len(ds) - 1, "f7.jpg")
    bars = []

    class Bar:
        def __init__(self, n, label):
            self.total, self.label, self.n = n, label, 0
            bars.append(self)

        def update(self, k):
            self.n += k

        def close(self):
            pass

    lines = []
    sources = runner.resolve_sources(folder)
    sources[0].indices = list(range(len(ds)))
    res = runner.evaluate(None, None, "1", sources, progress=Bar, on_skip=lines.append)
    # one bar per pass, each counting its clips once: 13 clips, then the 12 whose depth read in pass 1
    assert [(b.label.split(" (")[0], b.total, b.n) for b in bars] == [("reference depth", 13, 13),
                                                                       ("model and baselines", 12, 12)]
    assert res["clips"] == {"openscene": 11}
    assert [(r["member"], r["pass"]) for r in res["skipped"]] == [(depth_member, "reference depth"),
                                                                   (image_member, "model")]
    assert len(lines) == 2 and all("\n" not in x and "skipped a corrupt clip" in x for x in lines)
    assert res["sources"]["openscene"]["pose"]["static_camera"]["sequences"] == 11

    out = tmp_path / "eval"
    r = CliRunner().invoke(cli, ["evaluate", "--checkpoint", str(tiny_run), "--data", str(folder), "--out", str(out),
                                 "--clips", "13", "--no-progress"], obj={})
    assert r.exit_code == 0, r.output
    assert f"tar member {image_member} fails its CRC32 check" in r.output and "2 corrupt clips skipped" in r.output
    doc = json.loads((out / "metrics.json").read_text())
    assert doc["clips"] == {"openscene": 11} and len(doc["skipped"]) == 2
    assert f"tar member {depth_member}" in (out / "metrics.md").read_text()

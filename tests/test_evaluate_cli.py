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

"""End to end as a user runs it (the README's workflow): four native-format fixtures -> `gwdata convert` x4 with
the default options (only a smaller --width) -> `gwdata inspect` -> `gwdata mix --ratio 10:10:1:1` -> the
training loader. The defaults give every source the same 16:9 size, so the mix needs no reconversion."""

import json

import numpy as np
import pytest
from click.testing import CliRunner

from cli import cli
from gwdata.mix import MixDataset
from gwdata.synth.dgp_writer import write_paralleldomain, write_realdrivesim
from gwdata.synth.nuscenes_writer import SceneSpec, write_nuscenes
from gwdata.synth.openscene_writer import LogSpec, write_openscene

WIDTH = "112"  # the default 16:9 height follows: 112x56 for 16:9, 4:3 and 2:1 inputs alike (518x294 at 518)


@pytest.fixture(scope="module")
def converted(tmp_path_factory, world):
    raw = tmp_path_factory.mktemp("pipeline_raw")
    out = tmp_path_factory.mktemp("pipeline_out")
    write_nuscenes(raw / "nuscenes", world, scenes=[SceneSpec("scene-0001", 2.0, 10)], scale=0.1, radar=False,
                   lidar_sweeps=0, camera_sweeps=0)
    write_openscene(raw / "openscene", world, logs=[LogSpec("2021.05.12.22.00.38_veh-35_01008_01518", t0=2.0,
                                                             n_frames=10)], scale=0.08, render_cameras=("CAM_F0",))
    write_paralleldomain(raw / "pd", world, scenes=1, scale=0.2, n_frames=40)
    write_realdrivesim(raw / "rds", world, scenes=1, scale=0.0625, n_frames=10)
    runner = CliRunner()
    for source, folder in (("nuscenes", "nuscenes"), ("openscene", "openscene"), ("paralleldomain", "pd"),
                           ("realdrivesim", "rds")):
        r = runner.invoke(cli, ["convert", source, "--root", str(raw / folder), "--out", str(out / source),
                                "--width", WIDTH, "--workers", "1", "--no-progress"])
        assert r.exit_code == 0, (source, r.output)
        assert "manifest.json" in r.output
    return out


def test_every_source_converts_to_the_same_format(converted):
    formats = {}
    for source in ("nuscenes", "openscene", "paralleldomain", "realdrivesim"):
        m = json.loads((converted / source / "manifest.json").read_text())
        assert m["totals"]["clips"] > 0
        formats[source] = (tuple(m["clip_format"]["image_hw"]), m["clip_format"]["n_obs"], m["clip_format"]["n_fut"])
        r = CliRunner().invoke(cli, ["inspect", str(converted / source)])
        assert r.exit_code == 0 and "(8, 56, 112, 3)" in r.output
    assert len(set(formats.values())) == 1


def test_mix_and_load_a_mixed_batch(converted, tmp_path):
    mix_path = tmp_path / "stage1.mix.json"
    r = CliRunner().invoke(cli, ["mix", "--ratio", "10:10:1:1",
                                 *(str(converted / s) for s in ("openscene", "nuscenes", "paralleldomain",
                                                                "realdrivesim")),
                                 "--epoch-clips", "44", "--out", str(mix_path)])
    assert r.exit_code == 0, r.output
    ds = MixDataset(mix_path, epoch=0, batch_size=22, fields=["meta", "images", "depth", "points", "pose_enc",
                                                               "trajectory", "ego_status"])
    batches = list(ds.dataloader(num_workers=0))
    assert len(batches) == 2
    for b in batches:
        assert tuple(b["images"].shape) == (22, 8, 56, 112, 3)
        assert tuple(b["points"].shape) == (22, 8, 56, 112, 3)
        sources = [m["source"] for m in b["meta"]]
        assert sources.count("openscene") == 10 and sources.count("nuscenes") == 10
        assert sources.count("paralleldomain") == 1 and sources.count("realdrivesim") == 1
        depth = b["depth"].numpy()
        assert depth.max() <= 150.0 + 1 / 256  # the default --max-depth cap (storage itself reaches 256 m)
        for k, m in enumerate(b["meta"]):  # depth exactly on the frames the meta calls available
            has = (depth[k] > 0).reshape(depth.shape[1], -1).any(axis=1)
            assert has.tolist() == list(m["available"]["depth"]), m["key"]

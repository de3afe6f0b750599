"""Stored paths must stay inside their root: the helper, and every reader that takes a path from a file
(nuScenes sample_data filenames, DGP scene_splits, OpenScene blob paths, dataset manifests and their index, merged
manifests, done records, mix manifests). Each is tried with a ``../`` path and an absolute one."""

from __future__ import annotations

import json
import os
import pickle
import shutil
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import gwdata
from gwdata import mix as M
from gwdata.assembly import ClipOptions
from gwdata.convert import convert
from gwdata.errors import BadInput, GwdataError
from gwdata.manifest import DatasetWriter, load_manifest, merge_manifests
from gwdata.paths import inside, relative
from gwdata.sources import dgp
from gwdata.sources.base import SceneTask
from tests import toy_source  # noqa: F401  (registers the toy source)
from tests.clipfactory import make_clip, write_toy_dataset
from tests.toy_source import write_toy_scene

ESCAPES = ["../outside.bin", "a/../../outside.bin", "/etc/passwd"]


def _one_line_naming(err, where):
    text = str(err)
    assert len(text.splitlines()) == 1, text
    assert text.startswith(f"{where}: "), text
    return text


# --------------------------------------------------------------------------------------------------------------
# The helper


@pytest.mark.parametrize("rel", ["a/b.jpg", "./a/b.jpg", "a/x/../b.jpg", "a\\b.jpg", "a//b.jpg"])
def test_inside_keeps_paths_that_stay_in(tmp_path, rel):
    assert inside(tmp_path, rel, "meta.json") == str(tmp_path / "a" / "b.jpg")


@pytest.mark.parametrize("rel, why", [
    ("../x", "leads out of its folder"), ("a/../../x", "leads out of its folder"),
    ("..\\..\\x", "leads out of its folder"), ("a/..", "names no file"), (".", "names no file"),
    ("/etc/passwd", "absolute"), ("\\\\server\\share\\x", "absolute"), ("C:\\x", "absolute"), ("C:x", "absolute"),
    ("", "not a non-empty path"), (None, "not a non-empty path"), (7, "not a non-empty path"),
    ("a\x00b", "NUL"),
])
def test_inside_refuses_escapes(tmp_path, rel, why):
    with pytest.raises(GwdataError) as e:
        inside(tmp_path / "root", rel, tmp_path / "meta.json", "blob path")
    text = _one_line_naming(e.value, tmp_path / "meta.json")
    assert why in text and "blob path" in text


def test_inside_with_other_folders_and_error_type(tmp_path):
    parts = [tmp_path / "p0", tmp_path / "p1"]
    assert inside(tmp_path / "all", "../p1/shards/a.tar", "m.json", within=parts) == str(parts[1] / "shards/a.tar")
    for rel in ("../p2/a.tar", "../p1", "/p1/a.tar", "shards/a.tar"):  # own folder not listed in within
        with pytest.raises(BadInput):
            inside(tmp_path / "all", rel, "m.json", within=parts, error=BadInput)
    assert relative("../a/./b", "m.json") == "../a/b"  # relative() lets a path climb, only inside() confines


# --------------------------------------------------------------------------------------------------------------
# Raw metadata


@pytest.mark.parametrize("bad", ESCAPES)
def test_dgp_scene_splits_stay_in_the_dataset_folder(tmp_path, bad):
    p = tmp_path / "scene_dataset.json"
    p.write_text(json.dumps({"scene_splits": {"0": {"filenames": ["scene_000001/scene_ab.json"]}}}))
    assert dgp.read_scene_dataset(str(p)) == [("train", str(tmp_path / "scene_000001" / "scene_ab.json"))]
    p.write_text(json.dumps({"scene_splits": {"0": {"filenames": ["scene_000001/scene_ab.json", bad]}}}))
    with pytest.raises(BadInput) as e:
        dgp.read_scene_dataset(str(p))
    assert repr(bad) in _one_line_naming(e.value, p)


@pytest.fixture(scope="module")
def nuscenes_root(tmp_path_factory, world):
    from gwdata.synth.nuscenes_writer import SceneSpec, write_nuscenes
    root = tmp_path_factory.mktemp("nus_paths")
    write_nuscenes(root, world, scenes=[SceneSpec("scene-0001", 0.0, 3)], scale=0.1, images="flat",
                   lidar_sweeps=0, camera_sweeps=0, radar=False, cameras=["CAM_FRONT"], lidar_azimuth_steps=64)
    return root


@pytest.mark.parametrize("bad", ESCAPES)
def test_nuscenes_filenames_stay_in_the_dataroot(nuscenes_root, tmp_path, bad):
    from gwdata.sources.nuscenes import NuScenesSource
    root = tmp_path / "nus"
    shutil.copytree(nuscenes_root, root)
    table = root / "v1.0-mini" / "sample_data.json"
    rows = json.loads(table.read_text())
    cam = next(r for r in rows if "CAM_FRONT" in r["filename"] and r["is_key_frame"])
    cam["filename"] = bad
    table.write_text(json.dumps(rows))
    opts = {"split": None, "cameras": None, "version": None, "can_bus": None, "lidar_sweeps": 0}
    tasks = NuScenesSource(str(root), opts).list_scenes()
    errors = [t.payload.get("error") for t in tasks]
    assert errors[0] is not None, "a sample_data filename leading out of the dataroot was accepted"
    assert errors[0].startswith(f"{table}: ") and repr(bad) in errors[0] and cam["token"] in errors[0]


@pytest.fixture(scope="module")
def openscene_log(tmp_path_factory, world):
    from gwdata.synth.openscene_writer import LogSpec, write_openscene
    root = tmp_path_factory.mktemp("os_paths")
    logs = write_openscene(root, world, logs=[LogSpec("log_a", t0=1.0, n_frames=2)], render_cameras=(),
                           lidar_channels=4, lidar_azimuth_steps=16)
    return root, logs["log_a"]


@pytest.mark.parametrize("key", ["lidar_path", "CAM_F0.data_path"])
@pytest.mark.parametrize("bad", ESCAPES)
def test_openscene_blob_paths_stay_in_sensor_blobs(openscene_log, tmp_path, key, bad):
    from gwdata.sources.openscene import OpenSceneSource
    root, log = openscene_log
    frames = pickle.loads(Path(log.pickle).read_bytes())
    if key == "lidar_path":
        frames[1]["lidar_path"] = bad
    else:
        frames[1]["cams"]["CAM_F0"]["data_path"] = bad
    p = tmp_path / "log_a.pkl"
    p.write_bytes(pickle.dumps(frames))
    task = SceneTask(scene="log_a", payload={"pickle": str(p), "blobs": str(root / "sensor_blobs" / "mini"),
                                            "split": "mini"})
    with pytest.raises(BadInput) as e:
        OpenSceneSource.load_scene(task, {"split": None, "cameras": None, "scene_filter": None})
    text = _one_line_naming(e.value, p)
    assert "frame 1" in text and key in text and repr(bad) in text


# --------------------------------------------------------------------------------------------------------------
# The project's own files


def _edit_json(path, edit):
    doc = json.loads(Path(path).read_text())
    edit(doc)
    Path(path).write_text(json.dumps(doc))


@pytest.mark.parametrize("bad", ESCAPES)
@pytest.mark.parametrize("field", ["shard", "index"])
def test_manifest_paths_stay_in_the_dataset_folder(tmp_path, bad, field):
    write_toy_dataset(tmp_path / "ds", n_clips=2)
    mf = tmp_path / "ds" / "manifest.json"
    load_manifest(mf)

    def edit(m):
        if field == "shard":
            m["shards"][0]["path"] = bad
        else:
            m["index"]["path"] = bad
    _edit_json(mf, edit)
    with pytest.raises(GwdataError) as e:
        gwdata.open_dataset(tmp_path / "ds")
    assert repr(bad) in _one_line_naming(e.value, mf.resolve())


def test_index_may_name_only_the_manifest_shards(tmp_path):
    write_toy_dataset(tmp_path / "ds", n_clips=2)
    index = tmp_path / "ds" / "index.parquet"
    table = pq.read_table(index)
    shards = table.column("shard").to_pylist()
    shards[1] = "../../outside.tar"
    pq.write_table(table.set_column(table.column_names.index("shard"), "shard", pa.array(shards)), index)
    with pytest.raises(GwdataError) as e:
        gwdata.open_dataset(tmp_path / "ds")
    assert "'../../outside.tar'" in _one_line_naming(e.value, index)


def _toy_part(folder, first: int, n: int = 2):
    """A dataset folder of ``n`` toy clips keyed from ``first`` (parts of one job have distinct keys)."""
    header = {"source": "toy", "split": "train", "converter": {"name": "toy", "version": "1"}, "options": {},
              "options_hash": "0" * 16}
    w = DatasetWriter(folder, header, prefix=f"toy-{first}", max_clips=4)
    for i in range(first, first + n):
        w.add(make_clip(key=f"toy_{i:05d}", hw=(28, 42), seed=i))
    return w.close()


def test_merged_manifest_reads_only_its_parts_folders(tmp_path):
    _toy_part(tmp_path / "p0", 0)
    _toy_part(tmp_path / "p1", 2)
    merge_manifests([tmp_path / "p0", tmp_path / "p1"], tmp_path / "all")
    merge_manifests([tmp_path / "all"], tmp_path / "again")  # a merge of a merge reads the grand-parts' shards
    assert len(gwdata.open_dataset(tmp_path / "all")) == len(gwdata.open_dataset(tmp_path / "again")) == 4
    for folder in ("all", "again"):
        mf = tmp_path / folder / "manifest.json"
        for bad in ("../elsewhere/shards/x.tar", "/abs/shards/x.tar"):
            keep = mf.read_text()
            _edit_json(mf, lambda m: m["shards"][0].update(path=bad))
            with pytest.raises(GwdataError) as e:
                load_manifest(mf)
            assert repr(bad) in _one_line_naming(e.value, mf.resolve())
            mf.write_text(keep)
    mf = tmp_path / "all" / "manifest.json"
    for bad, why in (("/etc/manifest.json", "absolute"), ("../elsewhere/manifest.json", "not an existing"),
                     ("../p0/index.parquet", "not an existing")):
        _edit_json(mf, lambda m: m.update(merged_from=[bad, "../p1/manifest.json"]))
        with pytest.raises(GwdataError) as e:
            load_manifest(mf)
        assert why in _one_line_naming(e.value, mf.resolve())


@pytest.fixture(scope="module")
def toy_converted(tmp_path_factory, world):
    from gwdata.synth import nuscenes_cameras
    base = tmp_path_factory.mktemp("toy_paths")
    write_toy_scene(base / "raw", "scene-0", world, nuscenes_cameras(scale=0.05)[0], 1.0, 8)
    assert convert("toy", str(base / "raw"), base / "out", TOY_OPTS, {"split": "train"}, workers=1,
                   progress=False).clips == 1
    return base


TOY_OPTS = ClipOptions(width=56)


@pytest.mark.parametrize("field", ["parts.part", "parts.path", "index.part"])
@pytest.mark.parametrize("bad", ESCAPES + ["done/other.json"])
def test_done_record_paths_stay_in_their_folders(toy_converted, tmp_path, field, bad):
    out = tmp_path / "out"
    shutil.copytree(toy_converted / "out", out)
    done = out / ".gwdata" / "done" / "scene-0.json"

    def edit(rec):
        if field == "index.part":
            rec["index"]["part"] = bad
        else:
            rec["parts"][0][field.split(".")[1]] = bad
    _edit_json(done, edit)
    (out / "manifest.json").unlink()  # so the rerun packs again (an unchanged folder is not repacked)
    with pytest.raises(GwdataError) as e:
        convert("toy", str(toy_converted / "raw"), out, TOY_OPTS, {"split": "train"}, workers=1, progress=False)
    assert repr(bad) in _one_line_naming(e.value, done)


@pytest.mark.parametrize("bad, why", [("/data/nus/manifest.json", "absolute"), ("../ds/index.parquet", "not a manifest.json"),
                                      ("", "not a non-empty path")])
def test_mix_source_paths_are_relative_manifests(tmp_path, bad, why):
    write_toy_dataset(tmp_path / "ds", n_clips=2)
    out = tmp_path / "mixes" / "m.mix.json"
    M.write_mix([tmp_path / "ds"], "1", out)
    assert M.load_mix(out, verify=True).source_paths() == [tmp_path / "ds" / "manifest.json"]
    _edit_json(out, lambda d: d["sources"][0].update(manifest=bad))
    with pytest.raises(M.MixError) as e:
        M.load_mix(out)
    assert why in _one_line_naming(e.value, out)

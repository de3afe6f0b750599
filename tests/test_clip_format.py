"""Clip format v2: write -> read round trip of every key, storage tolerances, selective decoding."""

import json

import numpy as np
import pytest
import webdataset as wds

import gwdata
from gwdata import clip as clipfmt
from gwdata import geometry
from gwdata.segment import expand_segment
from tests.clipfactory import make_clip, write_toy_dataset


def _psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * np.log10(255.0 ** 2 / max(mse, 1e-12))


def test_round_trip_every_key():
    c = make_clip(seed=3)
    d = clipfmt.decode_clip(clipfmt.encode_clip(c))
    assert tuple(d) == clipfmt.CLIP_KEYS
    assert d["meta"] == c["meta"]
    for k in ("T_ego_cam", "rel_pose", "T_cur_ego"):
        assert d[k].dtype == np.float64
        np.testing.assert_array_equal(d[k], c[k])
    for k in ("intrinsics", "pose_enc", "trajectory"):
        assert d[k].dtype == np.float32
        np.testing.assert_array_equal(d[k], c[k].astype(np.float32))
    np.testing.assert_array_equal(d["ego_status_valid"], c["ego_status_valid"])
    assert d["ego_status"].dtype == np.float32
    np.testing.assert_array_equal(d["ego_status"], c["ego_status"])  # values; NaN (unknown) where NaN
    assert np.isnan(d["ego_status"]).any() and (d["ego_status"] != 0).sum() >= 3  # the check sees both kinds
    np.testing.assert_array_equal(d["agents"]["boxes"], c["agents"]["boxes"])
    np.testing.assert_array_equal(d["agents"]["valid"], c["agents"]["valid"])
    assert list(d["agents"]["track_ids"]) == list(c["agents"]["track_ids"])
    assert list(d["agents"]["categories"]) == list(c["agents"]["categories"])
    # depth: 1/256 m quantisation, zeros stay zeros
    err = np.abs(d["depth"] - c["depth"])
    assert err.max() <= clipfmt.DEPTH_TOLERANCE_M + 1e-6
    assert np.all((d["depth"] == 0) == (c["depth"] == 0))
    # images: JPEG q95
    assert d["images"].dtype == np.uint8 and d["images"].shape == c["images"].shape
    assert np.abs(d["images"].astype(int) - c["images"]).mean() < clipfmt.IMAGE_MEAN_ABS_TOLERANCE
    assert _psnr(d["images"], c["images"]) > 35
    # point maps are the stored depth unprojected at pixel centres
    for i in range(d["depth"].shape[0]):
        np.testing.assert_allclose(d["points"][i], geometry.unproject_depth(d["depth"][i], d["intrinsics"][i]))
    assert np.all(d["points"][d["depth"] == 0] == 0)


def test_depth_limits_and_quantisation():
    d = np.array([[0.0, 1.0, 100.123, clipfmt.MAX_STORED_DEPTH]], np.float32)
    back = clipfmt.decode_depth_png(clipfmt.encode_depth_png(d))
    assert np.abs(back - d).max() <= clipfmt.DEPTH_TOLERANCE_M
    with pytest.raises(ValueError):
        clipfmt.encode_depth_png(np.array([[300.0]]))
    nan_inf = clipfmt.decode_depth_png(clipfmt.encode_depth_png(np.array([[np.nan, np.inf, -1.0]])))
    assert np.all(nan_inf == 0)


def test_unavailable_frames_are_not_stored_and_decode_to_zeros():
    c = make_clip(image_available=[True] * 4 + [False] * 4)
    members = clipfmt.encode_clip(c)
    assert "f3.jpg" in members and "f4.jpg" not in members
    d = clipfmt.decode_clip(members)
    assert np.all(d["images"][4:] == 0) and d["images"][:4].any()
    assert d["meta"]["available"]["image"] == [True] * 4 + [False] * 4


def test_shape_checks():
    c = make_clip()
    c["trajectory"] = np.zeros((7, 3))
    with pytest.raises(ValueError, match="trajectory"):
        clipfmt.encode_clip(c)


def test_npz_is_deterministic_and_has_no_pickles():
    c = make_clip()
    a = clipfmt.encode_clip(c)["geom.npz"]
    b = clipfmt.encode_clip(c)["geom.npz"]
    assert a == b
    arrays = clipfmt.decode_npz(a)  # np.load(allow_pickle=False) inside
    assert set(arrays) == set(clipfmt.GEOM_ARRAYS)
    with pytest.raises(TypeError):
        clipfmt.encode_npz({"x": np.array([object()])})


def test_sanitize_key():
    assert clipfmt.sanitize_key("scene-0001.CAM/FRONT tok") == "scene-0001_CAM_FRONT_tok"
    with pytest.raises(ValueError):
        clipfmt.sanitize_key("")


def test_open_dataset_random_access_fields_frames(tmp_path):
    write_toy_dataset(tmp_path, n_clips=7, max_clips=3)
    ds = gwdata.open_dataset(tmp_path)
    assert len(ds) == 7 and ds.index.num_rows == 7
    assert ds.manifest["totals"]["shards"] == 3
    ref = make_clip(key="toy_00005", scene="s1", seed=5)
    c = ds[5]
    assert c["meta"]["key"] == "toy_00005"
    np.testing.assert_array_equal(c["rel_pose"], ref["rel_pose"])
    assert ds[-1]["meta"]["key"] == "toy_00006"
    with pytest.raises(IndexError):
        ds[7]
    assert [x["meta"]["key"] for x in ds] == [f"toy_{i:05d}" for i in range(7)]
    # selective decoding: only meta reads one member per clip
    meta_only = gwdata.open_dataset(tmp_path / "manifest.json", fields=["meta"])
    assert set(meta_only.read_members(2)) == {"meta.json"}
    assert list(meta_only[2]) == ["meta"]
    obs = gwdata.open_dataset(tmp_path, fields=["images", "depth"], frames={"images": "obs", "depth": [7, 0]})
    c = obs[1]
    assert c["images"].shape[0] == 4 and c["depth"].shape[0] == 2
    # only the selected frames' members are read from disk: observed images, depth of frames 7 and 0
    assert set(obs.read_members(1)) == {"meta.json"} | {f"f{i}.jpg" for i in range(4)} | \
        {"f7.depth.png", "f0.depth.png"}
    np.testing.assert_array_equal(c["depth"], gwdata.open_dataset(tmp_path)[1]["depth"][[7, 0]])
    geo = gwdata.open_dataset(tmp_path, fields=["rel_pose", "points"], frames={"points": "fut"})
    assert set(geo.read_members(1)) == {"meta.json", "geom.npz"} | {f"f{i}.depth.png" for i in range(4, 8)}
    assert geo[1]["points"].shape[0] == 4
    with pytest.raises(ValueError):
        gwdata.open_dataset(tmp_path, fields=["nope"])


def test_plain_webdataset_reads_the_shards(tmp_path):
    write_toy_dataset(tmp_path, n_clips=5, max_clips=2)
    ds = gwdata.open_dataset(tmp_path)
    keys = []
    for sample in wds.WebDataset(ds.shard_paths(), shardshuffle=False, empty_check=False):
        for c in expand_segment(sample, fields=["meta", "depth"]):
            assert c["meta"]["segment"] == sample["__key__"]
            keys.append(c["meta"]["key"])
            np.testing.assert_array_equal(c["depth"], ds[len(keys) - 1]["depth"])
    assert keys == ds.keys


def test_index_columns(tmp_path):
    write_toy_dataset(tmp_path, n_clips=3)
    ds = gwdata.open_dataset(tmp_path)
    row = ds.index.slice(1, 1).to_pylist()[0]
    assert row["key"] == "toy_00001" and row["scene"] == "s0" and len(row["timestamps_us"]) == 8
    assert row["member_names"][0] == "meta.json"
    assert all(row["image_available"]) and row["trajectory_available"]
    meta = json.loads(ds.read_members(1)["meta.json"])
    assert meta["timestamps_us"] == row["timestamps_us"]


def test_corrupt_member_names_shard_and_clip(tmp_path):
    from gwdata.errors import GwdataError

    write_toy_dataset(tmp_path, n_clips=2, max_clips=2)
    ds = gwdata.open_dataset(tmp_path)
    row = ds.index.slice(1, 1).to_pylist()[0]
    j = row["member_names"].index("f2.jpg")
    shard = tmp_path / row["shard"]
    data = bytearray(shard.read_bytes())
    off = row["member_offsets"][j]
    data[off:off + 64] = b"\0" * 64  # destroy the JPEG header
    shard.write_bytes(bytes(data))
    with pytest.raises(GwdataError, match=r"toy-train-000000\.tar: clip toy_00001 frame 2: tar member "
                                          r"seg_toy_00001\.f2\.jpg fails its CRC32 check .*run gwdata manifest "
                                          r"verify"):
        gwdata.open_dataset(tmp_path)[1]


def test_frames_argument_is_checked_at_open(tmp_path):
    write_toy_dataset(tmp_path, n_clips=1)
    for bad in ({"images": "foo"}, {"images": "12"}, {"image": "obs"}, {"trajectory": "obs"}):
        with pytest.raises(ValueError):
            gwdata.open_dataset(tmp_path, frames=bad)
    assert gwdata.open_dataset(tmp_path, frames={"images": [0, 3]})[0]["images"].shape[0] == 2

"""Clip storage v2: segments (each frame stored once), per-member CRC32, segment iteration, streamed index and
manifest, and the v1 refusal."""

import json
import shutil
import tarfile

import numpy as np
import pyarrow.parquet as pq
import pytest
import webdataset as wds

import gwdata
from gwdata import clip as clipfmt
from gwdata import manifest as mf
from gwdata.atomic import canonical_json
from gwdata.errors import GwdataError
from gwdata.segment import MEMBER_OVERHEAD, SEGMENT_MEMBER, SegmentBuilder, expand_segment
from tests.clipfactory import make_clip

F = 8


def chain_clips(L=20, hw=(28, 42), scene="s0", seed=0):
    """Encoded clips (member dicts, stride 1) of one chain of L frames; each frame is encoded once, so its bytes
    are the same object in every clip holding it, as in the runner."""
    base = make_clip(key="x", scene=scene, hw=hw, seed=seed)
    rng = np.random.default_rng(seed)
    H, W = hw
    v, u = np.mgrid[0:H, 0:W]
    jpegs = [clipfmt.encode_jpeg((127 + 100 * np.sin(u[..., None] / 5.0 + v[..., None] / 7.0 + rng.uniform(0, 6, 3)))
                                 .astype(np.uint8)) for _ in range(L)]
    pngs = [clipfmt.encode_depth_png(np.round(rng.uniform(2, 80, hw), 1)) for _ in range(L)]
    clips = []
    for a in range(L - F + 1):
        meta = json.loads(json.dumps(base["meta"]))
        meta.update(key=f"{scene}_c{a:03d}", current_token=f"t{a + 3}", frame_tokens=[f"t{a + i}" for i in range(F)],
                    timestamps_us=[1_000_000 + 500_000 * (a + i) for i in range(F)])
        clips.append(clipfmt.assemble_members(meta, base, jpegs[a:a + F], pngs[a:a + F]))
    return clips


def _write(folder, clips, **kw):
    w = mf.DatasetWriter(folder, {"source": "toy", "split": "train"}, prefix="toy-train", **kw)
    for c in clips:
        w.add_encoded(c)
    return w.close()


def _stored_frames(folder):
    """(member name, count) of the image members in all shards, by sequential tar reading."""
    names = []
    for sample in wds.WebDataset(gwdata.open_dataset(folder).shard_paths(), shardshuffle=False, empty_check=False):
        names += [f"{sample['__key__']}.{k}" for k in sample if k.endswith(".jpg")]
    return names


def test_segments_store_each_frame_once_and_decode_like_v1(tmp_path):
    clips = chain_clips(L=20)
    _write(tmp_path / "one", clips)
    ds = gwdata.open_dataset(tmp_path / "one")
    assert len(ds) == 13 and len(set(ds.index.column("segment").to_pylist())) == 1
    assert len(_stored_frames(tmp_path / "one")) == 20  # 13 clips x 8 frames, each frame once
    for i, c in enumerate(clips):
        got = ds[i]
        want = clipfmt.decode_clip(c)  # what the same clip decoded to in v1, where it was stored whole
        assert got["meta"] == dict(want["meta"], schema_version="gwdata.clip/2", segment=got["meta"]["segment"],
                                   segment_start=i)
        for k in clipfmt.CLIP_KEYS:
            if k not in ("meta", "agents"):
                np.testing.assert_array_equal(got[k], want[k], err_msg=k)
        for k in want["agents"]:
            np.testing.assert_array_equal(got["agents"][k], want["agents"][k])
    # a long chain is cut into overlapping segments; each clip lies inside one, no frame is lost
    _write(tmp_path / "cut", clips, max_segment_frames=12)
    cut = gwdata.open_dataset(tmp_path / "cut")
    segs = cut.index.column("segment").to_pylist()
    starts = cut.index.column("segment_start").to_pylist()
    assert len(set(segs)) == 3 and max(starts) + F <= 12
    assert len(_stored_frames(tmp_path / "cut")) == 12 + 12 + 10  # overlaps of F - 1 = 7 frames
    for i in range(13):
        np.testing.assert_array_equal(cut[i]["images"], ds[i]["images"])
    # the shard clip limit cuts segments too: a segment never spans two shards
    m = _write(tmp_path / "shards", clips, max_clips=5)
    assert [s["clips"] for s in m["shards"]] == [5, 5, 3]


def test_clips_that_do_not_continue_a_segment_start_a_new_one(tmp_path):
    a = chain_clips(L=9, scene="s0", seed=1)
    b = chain_clips(L=9, scene="s1", seed=2)  # same tokens, other scene and bytes
    _write(tmp_path, a + b)
    ds = gwdata.open_dataset(tmp_path)
    assert len(set(ds.index.column("segment").to_pylist())) == 2
    # a frame unavailable in one clip but present in the next breaks the continuation (never guessed)
    odd = chain_clips(L=9, seed=3)
    members = [dict(c) for c in odd]
    del members[1]["f0.jpg"]
    members[1]["meta.json"] = json.dumps(dict(json.loads(members[1]["meta.json"]), available=dict(
        json.loads(members[1]["meta.json"])["available"], image=[False] + [True] * 7))).encode()
    builder = SegmentBuilder()
    finished = [s for m in members for s in builder.add(m)] + builder.close()
    assert [s.n_clips for s in finished] == [1, 1]


def test_bytes_per_clip_within_1_15_of_ideal(tmp_path):
    L = 30
    clips = chain_clips(L=L, hw=(126, 224))  # at 28x42 the tar headers would outweigh the frames
    m = _write(tmp_path, clips)
    members = clips
    frame_bytes = sum(len(v) for k, v in members[0].items() if k.startswith("f")) / F
    small = np.mean([len(x["meta.json"]) + len(x["geom.npz"]) for x in members])
    ideal = L / (L - F + 1) * frame_bytes + small
    per_clip = m["totals"]["bytes"] / len(clips)
    v1 = np.mean([sum(len(v) + MEMBER_OVERHEAD for v in x.values()) for x in members])
    assert per_clip <= 1.15 * ideal, (per_clip, ideal)
    assert per_clip < v1 / 4  # v1 stored every frame in every clip


def _flip(path, offset):
    data = bytearray(path.read_bytes())
    data[offset] ^= 0x01
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("member", ["f2.jpg", "f5.depth.png", "geom.npz", "meta.json"])
def test_a_flipped_byte_in_any_member_is_refused(tmp_path, member):
    _write(tmp_path / "ds", chain_clips(L=10))
    ds = gwdata.open_dataset(tmp_path / "ds")
    row = ds.index.slice(1, 1).to_pylist()[0]
    j = row["member_names"].index(member)
    _flip(tmp_path / "ds" / row["shard"], row["member_offsets"][j] + row["member_sizes"][j] // 2)
    ds = gwdata.open_dataset(tmp_path / "ds")
    with pytest.raises(GwdataError) as e:
        ds[1]
    msg = str(e.value)
    assert "\n" not in msg and row["shard"].split("/")[1] in msg and f"clip {row['key']}" in msg
    # the member is named as it is in the tar (the one whose data holds the flipped byte), with its frame
    with tarfile.open(tmp_path / "ds" / row["shard"]) as tf:
        in_tar = {m.offset_data: m.name for m in tf}[row["member_offsets"][j]]
    assert f"tar member {in_tar} fails its CRC32 check" in msg and "gwdata manifest verify" in msg
    assert in_tar != f"{row['segment']}.{member}"  # clip 1 of the segment: not its clip-local name
    frame = int(member[1]) if member.startswith("f") else None
    assert e.value.record == {"shard": str(tmp_path / "ds" / row["shard"]), "member": in_tar,
                              "clip": row["key"], "frame": frame, "reason": "fails its CRC32 check (the shard is "
                                                                            "corrupt)"}
    assert (f"clip {row['key']} frame {frame}:" in msg) == (frame is not None)
    with pytest.raises(GwdataError, match="CRC32"):
        next(s for s in ds.iter_segments())
    assert len(mf.verify_checksums(ds.manifest)) == 1  # whole-shard sha256 still catches it


def test_shared_member_bytes_are_reused_only_for_the_same_index_entry(tmp_path):
    """Overlapping clips may reuse member bytes already CRC-checked (read_members' shared map), but only where
    their index entry is the same: a clip whose entry names another CRC for the same bytes is checked itself."""
    _write(tmp_path / "ds", chain_clips(L=10))
    ds = gwdata.open_dataset(tmp_path / "ds")
    shared = {}
    ds.read_members(0, _shared=shared)
    before = len(shared)
    assert ds.read_members(1, _shared=shared) == ds.read_members(1)
    assert len(shared) - before < F  # clip 1's shared frames came from the map
    row = ds.index.slice(1, 1).to_pylist()[0]
    j = ds._row_start[1] + row["member_names"].index("f0.jpg")  # clip 1's frame 0 is clip 0's frame 1
    ds._crc = ds._crc.copy()
    ds._crc[j] ^= 1
    with pytest.raises(GwdataError, match=r"frame 0: tar member \S+\.f1\.jpg fails its CRC32 check"):
        ds.read_members(1, _shared=shared)


def test_segment_meta_is_checked_too(tmp_path):
    _write(tmp_path, chain_clips(L=10))
    ds = gwdata.open_dataset(tmp_path)
    row = ds.index.slice(0, 1).to_pylist()[0]
    _flip(tmp_path / row["shard"], row["segment_offset"] + 3)
    with pytest.raises(GwdataError, match=f"tar member {row['segment']}.{SEGMENT_MEMBER} fails its CRC32"):
        next(gwdata.open_dataset(tmp_path).iter_segments())


def test_plain_webdataset_yields_segments_and_the_helper_expands_them(tmp_path):
    clips = chain_clips(L=12, scene="a") + chain_clips(L=10, scene="b", seed=4)
    _write(tmp_path, clips, max_segment_frames=9)
    ds = gwdata.open_dataset(tmp_path)
    samples = list(wds.WebDataset(ds.shard_paths(), shardshuffle=False, empty_check=False))
    assert [s["__key__"] for s in samples] == list(dict.fromkeys(ds.index.column("segment").to_pylist()))
    got = [c for s in samples for c in expand_segment(s, fields=["meta", "images", "points"])]
    assert [c["meta"]["key"] for c in got] == ds.keys
    sel = gwdata.open_dataset(tmp_path, fields=["meta", "images", "points"])
    for i, c in enumerate(got):
        np.testing.assert_array_equal(c["images"], sel[i]["images"])
        np.testing.assert_array_equal(c["points"], sel[i]["points"])
    with pytest.raises(ValueError, match="reconverted"):
        next(expand_segment({"__key__": "k", "meta.json": b"{}"}))


def test_iter_segments_decodes_each_frame_once(tmp_path, monkeypatch):
    clips = chain_clips(L=14)
    _write(tmp_path, clips, max_segment_frames=10)
    ds = gwdata.open_dataset(tmp_path, fields=["meta", "images", "depth", "points"], frames={"images": "obs"})
    want = [ds[i] for i in range(len(ds))]
    calls = {"jpg": 0}
    real = clipfmt.decode_jpeg

    def counting(data):
        calls["jpg"] += 1
        return real(data)

    monkeypatch.setattr(clipfmt, "decode_jpeg", counting)
    seen = []
    for seg in ds.iter_segments():
        L = len(seg.meta["frame_tokens"])
        assert seg.images.shape == (L, 28, 42, 3) and seg.depth.shape == (L, 28, 42)
        assert seg.image_available.all()
        for i, c in seg.clips():
            seen.append(i)
            a = c["meta"]["segment_start"]
            np.testing.assert_array_equal(c["images"], want[i]["images"])
            np.testing.assert_array_equal(c["depth"], seg.depth[a:a + F])
            np.testing.assert_array_equal(c["points"], want[i]["points"])
    assert seen == list(range(len(ds)))
    # 7 clips in segments of frames 0-9, 3-12 and 6-13: each segment's frames decoded once, none per clip
    assert calls["jpg"] == 10 + 10 + 8


def test_index_row_groups_are_fixed_and_the_manifest_is_canonical(tmp_path):
    clips = chain_clips(L=16)
    rows = []
    for n in (3, 5):
        path = tmp_path / f"idx{n}.parquet"
        w = mf.IndexWriter(path, row_group_rows=4)
        m = _write(tmp_path / f"d{n}", clips)
        table = pq.read_table(tmp_path / f"d{n}" / "index.parquet")
        for k in range(0, table.num_rows, n):  # the same rows arriving in chunks of 3 or 5
            w.add_table(table.slice(k, n))
        w.close()
        rows.append(path.read_bytes())
        assert pq.ParquetFile(path).metadata.num_row_groups == 3  # 9 rows in groups of 4
    assert rows[0] == rows[1]
    loaded = mf.load_manifest(tmp_path / "d3")
    loaded.pop("_path")
    assert canonical_json(loaded) == (tmp_path / "d3" / "manifest.json").read_bytes()
    assert m["totals"] == {"clips": 9, "shards": 1, "bytes": m["shards"][0]["bytes"], "scenes": 1}


def test_a_v1_folder_asks_for_reconversion(tmp_path):
    _write(tmp_path, chain_clips(L=9))
    m = json.loads((tmp_path / "manifest.json").read_text())
    m["schema_version"] = "gwdata.manifest/1"
    (tmp_path / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(GwdataError) as e:
        gwdata.open_dataset(tmp_path)
    assert "\n" not in str(e.value) and "clip format v1" in str(e.value) and "reconvert" in str(e.value)


def test_merge_streams_the_indexes(tmp_path):
    _write(tmp_path / "p0", chain_clips(L=10, scene="a"))
    _write(tmp_path / "p1", chain_clips(L=11, scene="b", seed=5))
    merged = mf.merge_manifests([tmp_path / "p0", tmp_path / "p1"], tmp_path / "all")
    assert merged["totals"]["clips"] == 3 + 4 and merged["totals"]["scenes"] == 2
    ds = gwdata.open_dataset(tmp_path / "all")
    np.testing.assert_array_equal(ds[5]["images"], gwdata.open_dataset(tmp_path / "p1")[2]["images"])
    shutil.rmtree(tmp_path / "p1")
    with pytest.raises(GwdataError, match="p1"):
        gwdata.open_dataset(tmp_path / "all")[5]


def _same_clip(a: dict, b: dict) -> None:
    assert list(a) == list(b)
    for k in a:
        if k == "meta":
            assert a[k] == b[k]
        elif k in ("agents", "map") and b[k] is not None:
            assert list(a[k]) == list(b[k]), k
            for kk in b[k]:
                np.testing.assert_array_equal(np.asarray(a[k][kk]), np.asarray(b[k][kk]), err_msg=kk)
        elif b[k] is None:  # an optional member the clip does not carry (the drivable-area map)
            assert a[k] is None, k
        else:
            assert a[k].dtype == b[k].dtype, k
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_plain_webdataset_pipeline_checks_crcs_against_the_index(tmp_path):
    """wds.WebDataset(...).compose(expand_segments(ds)) yields every clip equal, field by field, to open_dataset's;
    a flipped byte is refused naming the tar member; a sample webdataset already decoded is refused."""
    from gwdata.errors import CorruptClip
    from gwdata.segment import expand_segments

    clips = chain_clips(L=12, scene="a") + chain_clips(L=10, scene="b", seed=4)
    _write(tmp_path / "ds", clips, max_segment_frames=9)
    ds = gwdata.open_dataset(tmp_path / "ds")
    got = list(wds.WebDataset(ds.shard_paths(), shardshuffle=False, empty_check=False).compose(expand_segments(ds)))
    assert len(got) == len(ds) >= 8
    for i, c in enumerate(got):
        _same_clip(c, ds[i])
    assert got[3]["depth"].dtype == np.float32 and got[3]["depth"].max() > 1  # metres, not 8-bit
    # the stage's frame selection matches open_dataset's too (a folder works as the index)
    sel = dict(fields=["meta", "points"], frames={"points": "obs"})
    part = list(wds.WebDataset(ds.shard_paths(), shardshuffle=False, empty_check=False)
                .compose(expand_segments(tmp_path / "ds", **sel)))
    _same_clip(part[5], gwdata.open_dataset(tmp_path / "ds", **sel)[5])

    with pytest.raises(GwdataError, match=r'decode\("rgb8"\) turns each 16-bit depth PNG.*destroying the depth'):
        next(iter(wds.WebDataset(ds.shard_paths(), shardshuffle=False, empty_check=False).decode("rgb8")
                  .compose(expand_segments(ds))))

    row = ds.index.slice(4, 1).to_pylist()[0]
    j = row["member_names"].index("f1.depth.png")
    _flip(tmp_path / "ds" / row["shard"], row["member_offsets"][j] + 40)
    with tarfile.open(tmp_path / "ds" / row["shard"]) as tf:
        in_tar = {m.offset_data: m.name for m in tf}[row["member_offsets"][j]]
    pipe = wds.WebDataset(ds.shard_paths(), shardshuffle=False, empty_check=False).compose(expand_segments(ds))
    with pytest.raises(CorruptClip) as e:
        list(pipe)
    msg = str(e.value)
    assert f"tar member {in_tar} fails its CRC32 check against the index" in msg and "\n" not in msg
    assert e.value.record["member"] == in_tar and e.value.record["frame"] is not None
    # without the index, plain webdataset serves the damaged member (what the stage is for)
    from gwdata.segment import expand_segment

    assert len([c for s in wds.WebDataset(ds.shard_paths(), shardshuffle=False, empty_check=False)
                for c in expand_segment(s, fields=["meta"])]) == len(ds)

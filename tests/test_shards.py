"""Shards and manifests: deterministic bytes, atomic publication, checksums, merging."""

import os
import signal
import subprocess
import sys
import tarfile
import textwrap
import time

import pytest

from gwdata import manifest as mf
from gwdata.errors import GwdataError
from gwdata.shards import ShardSetWriter, file_sha256
from tests.clipfactory import write_toy_dataset


def test_identical_input_gives_identical_bytes(tmp_path):
    a = write_toy_dataset(tmp_path / "a", n_clips=6, max_clips=4)
    b = write_toy_dataset(tmp_path / "b", n_clips=6, max_clips=4)
    assert [s["sha256"] for s in a["shards"]] == [s["sha256"] for s in b["shards"]]
    assert (tmp_path / "a/manifest.json").read_bytes() == (tmp_path / "b/manifest.json").read_bytes()
    assert (tmp_path / "a/index.parquet").read_bytes() == (tmp_path / "b/index.parquet").read_bytes()
    for s in a["shards"]:
        assert file_sha256(tmp_path / "a" / s["path"]) == s["sha256"]


def test_tar_members_are_normalised(tmp_path):
    write_toy_dataset(tmp_path, n_clips=2)
    with tarfile.open(tmp_path / "shards/toy-train-000000.tar") as tf:
        ms = tf.getmembers()
    assert ms and all(m.mtime == 0 and m.uid == 0 and m.gid == 0 and m.uname == "" and m.mode == 0o644 for m in ms)
    assert ms[0].name == "seg_toy_00000.segment.json"


def test_shard_rotation_by_clips_and_bytes(tmp_path):
    w = ShardSetWriter(tmp_path, "x", max_clips=2, max_bytes=10_000)
    for i in range(5):
        w.add_sample(f"k{i}", {"a.bin": b"\1" * 3000})
    shards = w.close()
    assert [s.clips for s in shards] == [2, 2, 1]
    # a sample holding several clips counts them all; it never spans two shards
    w = ShardSetWriter(tmp_path / "seg", "s", max_clips=5, max_bytes=1 << 20)
    for i, n in enumerate([3, 2, 4, 1, 1]):
        w.add_sample(f"k{i}", {"a.bin": b"\1" * 100}, clips=n)
    assert [s.clips for s in w.close()] == [5, 5, 1]
    assert all(s.bytes <= 10_000 + 4096 for s in shards)
    # a single clip larger than max_bytes still gets its own shard, never an empty one
    w = ShardSetWriter(tmp_path / "big", "y", max_clips=10, max_bytes=100)
    w.add_sample("k0", {"a.bin": b"\1" * 1000})
    w.add_sample("k1", {"a.bin": b"\1" * 1000})
    assert [s.clips for s in w.close()] == [1, 1]
    assert ShardSetWriter(tmp_path / "none", "z").close() == []
    assert not (tmp_path / "none").exists()


def test_killed_writer_leaves_no_partial_shard(tmp_path):
    """SIGKILL mid-shard: shards under a final name are complete; the one being written is only a temp file."""
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {repo!r})
        from gwdata.shards import ShardSetWriter
        w = ShardSetWriter({str(tmp_path)!r}, "kill", max_clips=200)
        for i in range(10 ** 7):
            w.add_sample(f"k{{i}}", {{"a.bin": b"x" * 10000}})
            if i == 250:
                print("writing", flush=True)
        """)
    p = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE)
    assert p.stdout.readline().strip() == b"writing"
    time.sleep(0.05)
    p.send_signal(signal.SIGKILL)
    p.wait()
    files = sorted(os.listdir(tmp_path / "shards"))
    final = [f for f in files if f.endswith(".tar")]
    temps = [f for f in files if ".tmp-" in f]
    assert len(temps) <= 1 and len(final) + len(temps) == len(files), files
    assert final, files  # at least the first shard was finished before the kill
    for f in final:
        with tarfile.open(tmp_path / "shards" / f) as tf:
            assert len(tf.getmembers()) == 200  # complete, never partial


def test_merge_refuses_duplicate_keys(tmp_path):
    write_toy_dataset(tmp_path / "p0", n_clips=3, source="toy", seed=0)
    write_toy_dataset(tmp_path / "p1", n_clips=2, source="toy", seed=1)  # same keys toy_00000, toy_00001
    with pytest.raises(GwdataError, match="appears twice"):
        mf.merge_manifests([tmp_path / "p0", tmp_path / "p1"], tmp_path / "merged")


def test_merge_checks_checksums_and_joins(tmp_path):
    from gwdata.manifest import DatasetWriter
    from tests.clipfactory import make_clip

    header = {"source": "toy", "split": "train", "converter": {"name": "toy", "version": "1"}, "options": {},
              "options_hash": "0" * 16}
    for part in range(2):
        w = DatasetWriter(tmp_path / f"p{part}", header, prefix=f"toy-p{part}", max_clips=2)
        for i in range(3):
            w.add(make_clip(key=f"c{part}_{i}", seed=part * 10 + i))
        w.close()
    merged = mf.merge_manifests([tmp_path / "p0", tmp_path / "p1"], tmp_path / "all")
    assert merged["totals"]["clips"] == 6 and merged["totals"]["shards"] == 4
    assert merged["shards"][0]["path"].startswith("../p0/")
    import gwdata
    ds = gwdata.open_dataset(tmp_path / "all")
    assert [c["meta"]["key"] for c in ds] == [f"c{p}_{i}" for p in range(2) for i in range(3)]
    assert mf.verify_checksums(mf.load_manifest(tmp_path / "all")) == []
    # a corrupted shard is named
    shard = tmp_path / "p1" / "shards" / "toy-p1-000000.tar"
    data = bytearray(shard.read_bytes())
    data[600] ^= 0xFF
    shard.write_bytes(bytes(data))
    problems = mf.verify_checksums(mf.load_manifest(tmp_path / "p1"))
    assert len(problems) == 1 and "toy-p1-000000.tar" in problems[0]
    with pytest.raises(GwdataError, match="checksum"):
        mf.merge_manifests([tmp_path / "p0", tmp_path / "p1"], tmp_path / "again")


def test_bad_manifest_errors_name_the_file(tmp_path):
    with pytest.raises(GwdataError, match="no manifest.json"):
        mf.load_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(GwdataError, match="manifest.json: manifest is not valid JSON"):
        mf.load_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text('{"schema_version": "other"}')
    with pytest.raises(GwdataError, match="not a gwdata.manifest/2"):
        mf.load_manifest(tmp_path)


def test_merge_refuses_to_write_into_an_input(tmp_path):
    write_toy_dataset(tmp_path / "p0", n_clips=2)
    with pytest.raises(GwdataError, match="one of the folders being merged"):
        mf.merge_manifests([tmp_path / "p0"], tmp_path / "p0")


def test_fast_tar_header_is_tarfiles_header_byte_for_byte():
    import random

    from gwdata.shards import _tarfile_header, tar_header

    rng = random.Random(0)
    names = ["a", "x" * 100, "x" * 101, "é" * 50, "é" * 51, "scene-0001_CAM_FRONT.f12.jpg"]
    names += ["".join(rng.choice("abcXYZ019_-.") for _ in range(rng.randint(1, 110))) for _ in range(300)]
    for name in names:
        for size in (0, 1, 511, 512, 123456789, rng.randint(0, 8 ** 11 - 1), 8 ** 11):
            assert tar_header(name, size) == _tarfile_header(name, size), (name, size)

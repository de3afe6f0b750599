"""Tests for gwdata.mix (schedule, mix manifest, loader) and the ``gwdata mix`` command.

Expected values come from independent checks written here: one-hot prefix counts against exact integer
arithmetic, sorted passes against ``range(L)``, streams against the public ``schedule`` function.
"""

from __future__ import annotations

import json
import math
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from gwdata import mix as M
from gwdata.manifest import DatasetWriter
from cli import cli
from gwdata.shards import file_sha256
from tests.clipfactory import make_clip, write_toy_dataset

SOURCES = (("openscene", 30), ("nuscenes", 24), ("paralleldomain", 5), ("realdrivesim", 3))
HW = (28, 42)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("mixdata")
    for i, (name, n) in enumerate(SOURCES):
        write_toy_dataset(root / name, n, source=name, hw=HW, seed=i + 1)
    return root


@pytest.fixture(scope="module")
def mix_path(data):
    out = data / "mixes" / "stage1.mix.json"
    M.write_mix([data / n for n, _ in SOURCES], "10:10:1:1", out, seed=7)
    return out


def _fake_mix(tmp_path, ratio, clips, epoch_clips, seed=0, name="m"):
    """A mix manifest whose sources need not exist: the schedule is a function of the mix file alone."""
    doc = {"schema_version": M.MIX_SCHEMA, "ratio": list(ratio), "seed": seed, "epoch": {"clips": epoch_clips},
           "sources": [{"name": f"s{i}", "clips": c, "manifest": f"s{i}/manifest.json", "sha256": "0"}
                       for i, c in enumerate(clips)]}
    p = tmp_path / f"{name}.mix.json"
    p.write_text(json.dumps(doc))
    return p


def _assert_prefix_bound(src, ratio):
    """Every prefix n: |count_s(n) - w_s n| < 1, in exact integers (R * |c - r n / R| < R)."""
    R = sum(ratio)
    n = np.arange(1, len(src) + 1, dtype=np.int64)
    for s, r in enumerate(ratio):
        c = np.cumsum(src == s, dtype=np.int64)
        dev = np.abs(c * R - r * n)
        assert dev.max() < R, f"source {s}: prefix deviation {dev.max() / R:.3f}"


# --------------------------------------------------------------------------------------------------------------
# Ratios and the period


def test_parse_ratio_positional_and_named():
    names = ["openscene", "nuscenes", "paralleldomain", "realdrivesim"]
    assert M.parse_ratio("10:10:1:1", names) == [10, 10, 1, 1]
    assert M.parse_ratio("realdrivesim=1, OpenScene=10,nuscenes=10,paralleldomain=1", names) == [10, 10, 1, 1]
    assert M.parse_ratio("1.5:3/2:0.25:1", names) == [Fraction(3, 2), Fraction(3, 2), Fraction(1, 4), 1]


@pytest.mark.parametrize("text,needle", [
    ("10:10:1", "3 part(s) but 4"), ("10:10:0:1", "is 0: leave that source out"), ("10:x:1:1", "not a number"),
    ("openscene=10,nuscenes=10,paralleldomain=1", "no weight for realdrivesim"),
    ("openscene=10,nuscene=10,paralleldomain=1,realdrivesim=1", "'nuscene', which is not a source"),
    ("openscene=10,openscene=1,nuscenes=1,paralleldomain=1,realdrivesim=1", "twice"),
    ("openscene=10,10", "not NAME=WEIGHT"), ("-1:1:1:1", "is negative"), ("1:-0.5:1:1", "is negative"),
    ("1e1001:1:1:1", "exponents beyond"), ("inf:1:1:1", "not a number")])
def test_parse_ratio_errors(text, needle):
    with pytest.raises(M.MixError) as e:
        M.parse_ratio(text, ["openscene", "nuscenes", "paralleldomain", "realdrivesim"])
    assert needle in str(e.value)
    if "negative" in needle:  # the hint for 0 (leave the source out) is not the hint for a negative weight
        assert "leave" not in str(e.value)


def test_help_and_behaviour_agree_on_number_forms(data, tmp_path):
    """Every number form the --ratio help names is accepted; extreme exponents give the approximation the help
    promises (every source keeps a share), not an error."""
    help_text = " ".join(CliRunner().invoke(cli, ["mix", "--help"]).output.split())
    srcs = [data / n for n, _ in SOURCES]
    for example, ratio in (("1.5", [3, 2, 2, 2]), ("2e-3", [1, 500, 500, 500]), ("3/2", [3, 2, 2, 2])):
        assert example in help_text
        code, text = _run([*srcs, "--ratio", f"{example}:1:1:1", "--out", tmp_path / "f.mix.json"])
        assert code == 0 and M.load_mix(tmp_path / "f.mix.json").ratio == ratio, text
    assert "1e400" in help_text and "approximated" in help_text
    code, text = _run([*srcs, "--ratio", "1e400:1:1:1", "--out", tmp_path / "big.mix.json"])
    assert code == 0, text
    mix = M.load_mix(tmp_path / "big.mix.json")
    assert mix.period == M.MAX_PERIOD and min(mix.ratio) == 1 and not mix.doc["ratio_exact"]
    assert "needs a period over 1000000" in text
    ints, exact = M.integer_ratio([Fraction(10) ** 400, 1, 1, 1])
    assert not exact and ints == [M.MAX_PERIOD - 3, 1, 1, 1]


def test_integer_ratio_exact_and_capped():
    assert M.integer_ratio([Fraction(3, 2), 1, Fraction(1, 4)]) == ([6, 4, 1], True)
    assert M.integer_ratio([20, 20, 2, 2]) == ([10, 10, 1, 1], True)
    fr = [Fraction("1.234567"), Fraction("2.345678"), Fraction("0.000123")]
    ints, exact = M.integer_ratio(fr, max_period=1000)
    assert not exact and sum(ints) <= 1000 and min(ints) >= 1
    total = sum(fr)
    for f, r in zip(fr, ints):
        assert abs(float(f / total) - r / sum(ints)) <= 1.0 / 1000 + 1e-12


def test_period_bound_many_ratios():
    rng = np.random.default_rng(3)
    ratios = [(10, 10, 1, 1), (1,), (1, 1), (7, 3, 1), (1, 1000), (13, 5, 2, 1, 1)]
    ratios += [tuple(int(x) for x in rng.integers(1, 200, rng.integers(2, 9))) for _ in range(40)]
    for r in ratios:
        p = M.build_period(r)
        assert len(p) == sum(r)
        assert [int(np.sum(p == s)) for s in range(len(r))] == list(r)
        _assert_prefix_bound(p, r)


def test_schedule_prefix_bound_1e6(tmp_path, mix_path):
    rng = np.random.default_rng(11)
    cases = [(mix_path, [10, 10, 1, 1])]
    for i in range(3):
        r = [int(x) for x in rng.integers(1, 60, rng.integers(2, 7))]
        cases.append((_fake_mix(tmp_path, r, [int(c) for c in rng.integers(1, 5000, len(r))], 10**6,
                                name=f"r{i}"), r))
    for path, ratio in cases:
        if path == mix_path:  # the real mix's epoch is short: same ratio, 10^6-clip epoch
            path = _fake_mix(tmp_path, ratio, [n for _, n in SOURCES], 10**6, name="long")
        for epoch in (0, 3):
            src, clip = M.schedule(path, epoch, 0, 10**6)
            assert src.dtype.kind == "i" and clip.dtype.kind == "i" and len(src) == len(clip) == 10**6
            _assert_prefix_bound(src, ratio)


def test_batches_of_32_hold_the_mixture(tmp_path):
    path = _fake_mix(tmp_path, [10, 10, 1, 1], [1000, 800, 40, 30], 10**6)
    src, _ = M.schedule(path, 0, 0, 10**6)
    per_batch = np.stack([(src.reshape(-1, 32) == s).sum(1) for s in range(4)], 1)
    for s, (lo, hi) in enumerate([(14, 15), (14, 15), (1, 2), (1, 2)]):
        assert per_batch[:, s].min() >= lo and per_batch[:, s].max() <= hi, s


# --------------------------------------------------------------------------------------------------------------
# Clip orders


def test_every_pass_is_a_fresh_permutation(mix_path):
    mix = M.load_mix(mix_path)
    seqs = [[] for _ in range(mix.k)]
    for e in range(12):
        src, clip = M.schedule(mix_path, e, 0, mix.epoch_clips)
        for s in range(mix.k):
            seqs[s].append(clip[src == s])
            assert len(seqs[s][-1]) == mix.per_epoch[s]
    for s, L in enumerate(mix.clips):
        seq = np.concatenate(seqs[s])
        passes = [seq[i:i + L] for i in range(0, len(seq) - L + 1, L)]
        assert len(passes) >= 3
        for p in passes:
            assert sorted(p.tolist()) == list(range(L)), (s, p)
        if L >= 5:
            assert len({tuple(p) for p in passes}) == len(passes), "passes should differ"


def test_large_source_epochs_take_successive_slices(tmp_path):
    path = _fake_mix(tmp_path, [1, 1], [1000, 10], 500)  # source 0: 250 clips per epoch, 4 epochs per pass
    got = np.concatenate([c[s == 0] for s, c in (M.schedule(path, e, 0, 500) for e in range(4))])
    assert sorted(got.tolist()) == list(range(1000))


def test_schedule_ranges_and_seeds_agree(tmp_path):
    path = _fake_mix(tmp_path, [10, 10, 1, 1], [200003, 70001, 97, 2], 400_000, seed=5)
    src, clip = M.schedule(path, 2, 0, 400_000)
    rng = np.random.default_rng(0)
    bounds = [(0, 32), (65530, 65600), (131000, 400_000), (399_999, 400_000), (5, 5)]
    bounds += [tuple(sorted(int(x) for x in rng.integers(0, 400_001, 2))) for _ in range(6)]
    for a, b in bounds:
        s2, c2 = M.schedule(path, 2, a, b)
        np.testing.assert_array_equal(s2, src[a:b])
        np.testing.assert_array_equal(c2, clip[a:b])
    other = _fake_mix(tmp_path, [10, 10, 1, 1], [200003, 70001, 97, 2], 400_000, seed=6, name="other")
    s3, c3 = M.schedule(other, 2, 0, 400_000)
    np.testing.assert_array_equal(s3, src)  # the seed changes clip orders, not the mixture
    assert np.mean(c3 == clip) < 0.05
    assert (M.schedule(path, 3, 0, 1000)[1] != clip[:1000]).any()
    with pytest.raises(ValueError):
        M.schedule(path, 0, 10, 400_001)


def test_schedule_of_1e7_samples_is_vectorised(tmp_path):
    """10^7 positions in one call (its speed is measured in bench/bench_loader.py, not here)."""
    path = _fake_mix(tmp_path, [10, 10, 1, 1], [120_000, 1_000_003, 100, 3], 10**7)
    src, clip = M.schedule(path, 1, 0, 10**7)
    assert len(clip) == 10**7 and len(src) == 10**7
    counts = np.bincount(src, minlength=4)
    assert np.all(np.abs(counts - 10**7 * np.array([10, 10, 1, 1]) / 22) < 1)
    assert clip[src == 3].max() < 3 and clip[src == 1].max() < 1_000_003


# --------------------------------------------------------------------------------------------------------------
# The mix manifest and the command


def _run(args):
    res = CliRunner().invoke(cli, ["mix", *(str(a) for a in args)])
    return res.exit_code, res.output


def test_command_writes_a_canonical_mix(data, tmp_path):
    out = tmp_path / "recipes" / "a.mix.json"
    code, text = _run([*(data / n for n, _ in SOURCES), "--ratio", "10:10:1:1", "--out", out, "--seed", 3])
    assert code == 0, text
    assert "period 22" in text and "paralleldomain" in text and "repeats" in text and "5/11" in text
    assert "loader: an epoch is ceil(62 / G) batches per rank" in text and "tail batch" in text
    doc = json.loads(out.read_text())
    assert doc["schema_version"] == "gwdata.mix/1" and doc["seed"] == 3 and doc["ratio"] == [10, 10, 1, 1]
    assert doc["weights_exact"] == ["5/11", "5/11", "1/22", "1/22"]
    assert doc["epoch"] == {"clips": 62, "defined_by": "all_clips", "per_source": doc["epoch"]["per_source"],
                            "passes": doc["epoch"]["passes"]}
    assert sum(doc["epoch"]["per_source"]) == 62
    for src, (name, n) in zip(doc["sources"], SOURCES):
        assert src["name"] == name and src["clips"] == n
        p = out.parent / src["manifest"]
        assert not Path(src["manifest"]).is_absolute() and p.resolve() == (data / name / "manifest.json").resolve()
        assert src["sha256"] == file_sha256(p)
    first = out.read_bytes()
    named = tmp_path / "recipes" / "b.mix.json"
    code, text = _run([*(data / n for n, _ in SOURCES), "--out", named, "--seed", 3,
                       "--ratio", "realdrivesim=1,paralleldomain=1,nuscenes=10,openscene=10"])
    assert code == 0, text
    assert named.read_bytes() == first  # named and positional forms give the same mix
    code, _ = _run([*(data / n for n, _ in SOURCES), "--ratio", "10:10:1:1", "--out", out, "--seed", 3])
    assert out.read_bytes() == first  # deterministic


def test_command_epoch_options(data, tmp_path):
    srcs = [data / n for n, _ in SOURCES]
    out = tmp_path / "e.mix.json"
    code, text = _run([*srcs, "--ratio", "10:10:1:1", "--out", out, "--epoch-source", "nuscenes"])
    assert code == 0, text
    mix = M.load_mix(out)
    assert mix.doc["epoch"]["defined_by"] == "source:nuscenes"
    assert mix.per_epoch[1] == 24 and mix.count(1, mix.epoch_clips - 1) == 23  # exactly one pass, shortest
    code, text = _run([*srcs, "--ratio", "10:10:1:1", "--out", out, "--epoch-clips", 1000])
    assert code == 0 and M.load_mix(out).epoch_clips == 1000
    code, text = _run([*srcs, "--ratio", "10:10:1:1", "--out", out, "--epoch-clips", 10, "--epoch-source", "x"])
    assert code == 2 and "not both" in text
    code, text = _run([*srcs, "--ratio", "10:10:1:1", "--out", out, "--epoch-source", "waymo"])
    assert code == 2 and "waymo" in text and "openscene" in text
    code, text = _run([*srcs, "--ratio", "1.5:1.5:0.25:0.25", "--out", out])
    assert code == 0 and M.load_mix(out).ratio == [6, 6, 1, 1]
    with pytest.raises(M.MixError, match="not both"):  # the one check of the conflict, in build_mix
        M.build_mix(srcs, "10:10:1:1", out, epoch_clips=10, epoch_source="nuscenes")
    with pytest.raises(M.MixError, match="must be positive"):  # non-text ratios: integer_ratio's check
        M.build_mix(srcs, [10, 10, 0, 1], out)


def _one_line_error(code, text, *needles):
    assert code == 2, text
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), text
    for n in needles:
        assert n in lines[0], (n, lines[0])


def test_command_errors(data, tmp_path):
    srcs = [data / n for n, _ in SOURCES]
    out = tmp_path / "x.mix.json"
    _one_line_error(*_run([*srcs, "--ratio", "10:10:1", "--out", out]), "3 part(s) but 4 manifest(s)")
    _one_line_error(*_run([*srcs, "--ratio", "openscene=1,nuscenes=1,pd=1,realdrivesim=1", "--out", out]),
                    "'pd'", "paralleldomain")
    _one_line_error(*_run([srcs[0], srcs[0], "--ratio", "1:1", "--out", out]), "given twice")
    _one_line_error(*_run([tmp_path / "nothing", "--ratio", "1", "--out", out]), "no manifest.json")
    _one_line_error(*_run([*srcs, "--ratio", "10:10:1:1", "--out", out, "--split", "val"]),
                    "not split 'val'", "openscene")
    assert not out.exists()


def test_same_clips_twice_are_refused(data, tmp_path):
    """The same dataset converted twice (here: copied under another folder) shares every clip key."""
    import shutil
    shutil.copytree(data / "nuscenes", tmp_path / "nuscenes_again")
    out = tmp_path / "x.mix.json"
    _one_line_error(*_run([data / "openscene", data / "nuscenes", tmp_path / "nuscenes_again", "--ratio", "1:1:1",
                           "--out", out]),
                    "share 24 clip keys", "'nuscenes_00000'", "nuscenes_again", "converted twice")
    # sizes differ too: the duplicate is what the user is told about, not a reconversion to one size
    write_toy_dataset(tmp_path / "nuscenes_small", 24, source="nuscenes", hw=(20, 30))
    _one_line_error(*_run([data / "nuscenes", tmp_path / "nuscenes_small", "--ratio", "1:1", "--out", out]),
                    "share 24 clip keys")
    assert not out.exists()


def test_command_format_mismatch(data, tmp_path):
    write_toy_dataset(tmp_path / "small", 3, source="small", hw=(20, 30))
    w = DatasetWriter(tmp_path / "short", {"source": "short", "split": "train"}, prefix="short")
    for i in range(3):
        w.add(make_clip(key=f"short_{i}", source="short", hw=HW, n_obs=3, seed=i))
    w.close()
    out = tmp_path / "x.mix.json"
    _one_line_error(*_run([data / "openscene", data / "nuscenes", tmp_path / "small", "--ratio", "1:1:1",
                           "--out", out]),
                    "image_hw differs", "small 30x20", "gwdata convert --size 42x28", "reconvert small")
    _one_line_error(*_run([data / "openscene", tmp_path / "short", "--ratio", "1:1", "--out", out]),
                    "n_obs differs", "openscene 4", "short 3")


def test_split_selection(tmp_path):
    write_toy_dataset(tmp_path / "a" / "train", 4, source="a", split="train")
    write_toy_dataset(tmp_path / "a" / "val", 4, source="a", split="val")
    write_toy_dataset(tmp_path / "b" / "val", 4, source="b", split="val")
    out = tmp_path / "v.mix.json"
    code, text = _run([tmp_path / "a", tmp_path / "b", "--ratio", "1:1", "--split", "val", "--out", out])
    assert code == 0, text
    assert [s["manifest"] for s in json.loads(out.read_text())["sources"]] == \
        ["a/val/manifest.json", "b/val/manifest.json"]
    # datasets name splits differently: without --split a difference is a note in the plan, not an error
    code, text = _run([tmp_path / "a" / "train", tmp_path / "b" / "val", "--ratio", "1:1", "--out", out])
    assert code == 0 and "splits differ between sources (a train, b val)" in text and "split mixed" in text
    _one_line_error(*_run([tmp_path / "a" / "train", tmp_path / "b" / "val", "--ratio", "1:1", "--split", "val",
                           "--out", out]), "not split 'val'")


def test_changed_source_is_refused(tmp_path):
    write_toy_dataset(tmp_path / "a", 4, source="a")
    write_toy_dataset(tmp_path / "b", 4, source="b")
    out = tmp_path / "m.mix.json"
    M.write_mix([tmp_path / "a", tmp_path / "b"], "1:1", out)
    man = tmp_path / "b" / "manifest.json"
    man.write_text(man.read_text().replace('"train"', '"train" ', 1))
    with pytest.raises(M.MixError, match="changed since the mix was written"):
        M.MixDataset(out, fields=["meta"])
    M.schedule(out, 0, 0, 8)  # the schedule itself needs only the mix file


# --------------------------------------------------------------------------------------------------------------
# The loader


def _stream(mix_path, workers, state=None, stop=None, **kw):
    kw.setdefault("fields", ["meta"])
    kw.setdefault("batch_size", 4)
    ds = M.MixDataset(mix_path, rank=kw.pop("rank", 0), world_size=kw.pop("world_size", 1), **kw)
    if state is not None:
        ds.load_state_dict(state)
    out = []
    for i, batch in enumerate(ds.dataloader(num_workers=workers)):
        out.append([(m["mix_source"], m["key"], m["mix_position"]) for m in batch["meta"]])
        if stop is not None and i + 1 == stop:
            break
    return out, ds.state_dict(), ds


def test_stream_matches_schedule_for_any_worker_count(mix_path):
    mix = M.load_mix(mix_path)
    ref, state, ds = _stream(mix_path, 0)
    assert mix.epoch_clips == 62  # 15 whole batches of 4 and a tail batch of 2
    assert len(ref) == 16 == len(M.MixDataset(mix_path, fields=["meta"], batch_size=4))
    assert [len(b) for b in ref] == [4] * 15 + [2]
    assert state["epoch"] == 1 and state["consumed_samples"] == 0  # the loader moved on to the next epoch
    src, clip = M.schedule(mix_path, 0, 0, mix.epoch_clips)
    flat = [x for b in ref for x in b]
    assert [p for _, _, p in flat] == list(range(mix.epoch_clips))  # nothing omitted
    assert [(n, k) for n, k, _ in flat] == [(mix.names[s], ds.datasets[s].keys[c]) for s, c in
                                             zip(src[:len(flat)], clip[:len(flat)])]
    for k in (1, 2):
        assert _stream(mix_path, k)[0] == ref


def test_resume_with_other_worker_count(mix_path):
    ref, _, _ = _stream(mix_path, 0)
    rng = np.random.default_rng(2024)
    stops = [int(rng.integers(1, len(ref) - 1)) for _ in range(3)] + [len(ref) - 1, len(ref) - 1]
    for (first, second), stop in zip(((1, 2), (2, 0), (0, 1), (2, 1), (0, 2)), stops):
        head, state, _ = _stream(mix_path, first, stop=stop)
        assert state["consumed_samples"] == 4 * stop and state["epoch"] == 0
        tail, _, _ = _stream(mix_path, second, state=state)
        assert head + tail == ref, (first, second, stop)
    # stopped after the tail batch, before the loader moved on: nothing is left of the epoch
    head, state, ds = _stream(mix_path, 1, stop=len(ref))
    assert head == ref and state["consumed_samples"] == 62 and len(ds) == 0
    assert _stream(mix_path, 0, state=state)[0] == []


def test_next_epoch_and_state_checks(mix_path, data, tmp_path):
    mix = M.load_mix(mix_path)
    ds = M.MixDataset(mix_path, fields=["meta"], batch_size=4)
    loader = ds.dataloader()
    list(loader)
    assert (ds.epoch, ds.consumed_samples) == (1, 0)
    keys1 = [m["key"] for b in loader for m in b["meta"]]
    src, clip = M.schedule(mix_path, 1, 0, len(keys1))
    assert keys1 == [ds.datasets[s].keys[c] for s, c in zip(src, clip)]
    ds.set_epoch(5)
    assert (ds.epoch, ds.consumed_samples) == (5, 0)
    other = tmp_path / "other.mix.json"
    M.write_mix([data / n for n, _ in SOURCES], "10:10:1:1", other, seed=8)
    with pytest.raises(ValueError, match="another mix manifest"):
        M.MixDataset(other, fields=["meta"]).load_state_dict(ds.state_dict())
    with pytest.raises(ValueError, match="persistent_workers"):
        ds.dataloader(num_workers=1, persistent_workers=True)
    # an epoch shorter than one global batch is a single tail batch
    short = M.MixDataset(mix_path, fields=["meta"], batch_size=mix.epoch_clips + 1)
    assert len(short) == 1
    assert [m["mix_position"] for b in short.dataloader() for m in b["meta"]] == list(range(mix.epoch_clips))


def _served(mix, W, B, consumed=0):
    """Per rank: the list of (positions, padding) batches left after ``consumed``, from Mix.batch_positions."""
    n = mix.global_batches(W * B, consumed)
    return [[mix.batch_positions(W, B, r, b, consumed) for b in range(n)] for r in range(W)]


@pytest.mark.parametrize("N,W,B", [(62, 3, 2), (60, 3, 4), (61, 4, 5), (63, 4, 5), (80, 4, 5), (7, 8, 1),
                                   (1, 3, 2), (5, 2, 8), (103, 5, 4), (100, 7, 3), (32, 1, 32), (33, 1, 32)])
def test_ranks_partition_every_epoch_shape(N, W, B):
    """Union of all ranks' non-padding positions == range(N) once; equal batch counts; padding only in the
    tail, only on ranks that would otherwise have nothing (covers T < W, T >= W and T = 0)."""
    mix = M.Mix({"schema_version": M.MIX_SCHEMA, "ratio": [3, 1], "seed": 1, "epoch": {"clips": N},
                 "sources": [{"name": "a", "clips": 10}, {"name": "b", "clips": 4}]})
    G = W * B
    T = N % G
    for consumed in sorted({0, N - T, N - T + (T > 1), max(0, N - T - G + 3), N - 1}):
        per_rank = _served(mix, W, B, consumed)
        assert {len(b) for b in per_rank} == {math.ceil((N - consumed) / G)}  # same on every rank
        served = []
        for r, batches in enumerate(per_rank):
            for b, (pos, pad) in enumerate(batches):
                assert 1 <= len(pos) <= B and np.all(np.diff(pos) == 1)  # contiguous, never empty
                last = b == len(batches) - 1
                if pad:
                    assert last and len(pos) == 1 and int(pos[0]) < W  # a repeat of a first position
                else:
                    served.extend(pos.tolist())
                    if not last or (N - consumed) % G == 0:
                        assert len(pos) == B
        assert sorted(served) == list(range(consumed, N)), (consumed, served)
        t = (N - consumed) % G
        pads = [r for r, batches in enumerate(per_rank) if batches and batches[-1][1]]
        assert pads == (list(range(t, W)) if 0 < t < W else [])
        if t:
            sizes = [len(batches[-1][0]) for batches in per_rank if not batches[-1][1]]
            assert max(sizes) - min(sizes) <= 1 and sum(sizes) == t
            assert sizes == sorted(sizes, reverse=True)
    with pytest.raises(IndexError):
        mix.batch_positions(W, B, 0, mix.global_batches(G))


def test_plan_says_whether_there_is_a_tail(mix_path):
    mix = M.load_mix(mix_path)  # 62 clips

    def line(W, B):
        (text,) = mix.loader_lines(W, B)
        return text

    assert "no tail batch (62 is a multiple of 31)" in line(1, 31)
    assert "16 batches per rank" in line(1, 4) and "tail batch of 2 positions (2 positions per rank)" in line(1, 4)
    assert "tail batch of 62 positions (8 positions on ranks 0-5, 7 on ranks 6-7)" in line(8, 8)
    assert "11 batches per rank" in line(3, 2) and "1 padding clip (mix_padding) on rank 2" in line(3, 2)
    assert "tail batch" in "".join(mix.plan_lines())
    assert M.MixDataset(mix_path, fields=["meta"], rank=1, world_size=3, batch_size=2).plan_lines()[-1] == line(3, 2)


def test_ranks_partition_the_epoch(mix_path, monkeypatch):
    W, B = 3, 2  # 62 = 10 global batches of 6 and a tail of 2: ranks 0, 1 get one position, rank 2 padding
    G = W * B
    per_rank = []
    for r in range(W):
        batches, _, _ = _stream(mix_path, r % 2, rank=r, world_size=W, batch_size=B)
        per_rank.append(batches)
    assert {len(b) for b in per_rank} == {11} == {len(M.MixDataset(mix_path, fields=["meta"], rank=r, world_size=W,
                                                                    batch_size=B)) for r in range(W)}
    for r, batches in enumerate(per_rank):
        for b, batch in enumerate(batches[:-1]):
            assert [p for _, _, p in batch] == list(range(b * G + r * B, b * G + (r + 1) * B))
    assert [[p for _, _, p in b[-1]] for b in per_rank] == [[60], [61], [0]]
    assert per_rank[2][-1][0][:2] == per_rank[0][0][0][:2]  # the padding repeats position 0's clip
    positions = sorted(p for batches in per_rank for batch in batches for _, _, p in batch)
    assert positions == [0] + list(range(62))
    ds = M.MixDataset(mix_path, fields=["meta"], rank=2, world_size=W, batch_size=B)
    assert [m["mix_padding"] for b in ds.dataloader() for m in b["meta"]] == [False] * 20 + [True]
    assert ds.consumed_samples == 0 and ds.epoch == 1
    monkeypatch.setenv("RANK", "2")
    monkeypatch.setenv("WORLD_SIZE", "3")
    ds = M.MixDataset(mix_path, fields=["meta"], batch_size=B)
    assert (ds.rank, ds.world_size, ds.global_batch) == (2, 3, 6)
    assert [m["mix_position"] for m in ds.batch_at(0)["meta"]] == [4, 5]


def _ranks_after(mix_path, state, W, B, workers=0):
    """All W ranks resuming from ``state``: their non-padding (source, key, position), rank by rank, the padding
    positions, and each rank's batch count."""
    served, padding, counts = [], [], []
    for r in range(W):
        ds = M.MixDataset(mix_path, fields=["meta"], rank=r, world_size=W, batch_size=B)
        ds.load_state_dict(state)
        n = 0
        for batch in ds.dataloader(num_workers=workers):
            n += 1
            for m in batch["meta"]:
                (padding if m["mix_padding"] else served).append((m["mix_source"], m["key"], m["mix_position"]))
        counts.append(n)
    return served, padding, counts


def test_ddp_resume_around_the_tail(mix_path):
    """Resume with 3 ranks x 2 right before the tail batch, in the middle of the epoch, and (from a run with
    other sizes) inside the tail: the ranks serve exactly the positions left, in equal batch counts."""
    ref = [x for b in _stream(mix_path, 0)[0] for x in b]  # positions 0..61 in order, with their clips
    W, B = 3, 2
    for stop in (10, 4):  # 10: right before the tail batch (consumed 60); 4: mid-epoch
        head, state, _ = _stream(mix_path, 1, stop=stop, rank=1, world_size=W, batch_size=B)
        assert state["consumed_samples"] == 6 * stop
        for workers in (0, 2):
            served, padding, counts = _ranks_after(mix_path, state, W, B, workers)
            assert counts == [11 - stop] * 3 and padding == [ref[0]]
            assert sorted(served, key=lambda x: x[2]) == ref[6 * stop:]
    # a single-GPU run with batch 3 stopped after 19 batches (consumed 57) resumes on 3 ranks x 2: the 5 positions
    # left are one tail batch of 2 / 2 / 1 positions
    _, state, _ = _stream(mix_path, 0, stop=19, batch_size=3)
    assert state["consumed_samples"] == 57
    served, padding, counts = _ranks_after(mix_path, state, W, B, workers=1)
    assert counts == [1, 1, 1] and served == ref[57:] and padding == []
    # consumed 60 from a batch-4 run: 2 positions left for 3 ranks, rank 2 gets padding
    _, state, _ = _stream(mix_path, 0, stop=15)
    served, padding, counts = _ranks_after(mix_path, state, W, B)
    assert counts == [1, 1, 1] and served == ref[60:] and padding == [ref[0]]


def test_fields_frames_and_map_access(mix_path):
    ds = M.MixDataset(mix_path, fields=["depth", "rel_pose"], frames={"depth": "obs"}, batch_size=3)
    batch = next(iter(ds))
    assert set(batch) == {"meta", "depth", "rel_pose"}
    assert batch["depth"].shape == (3, 4, *HW) and batch["depth"].dtype == torch.float32
    assert batch["rel_pose"].shape == (3, 8, 4, 4)
    one = ds.clip_at(1)
    assert one["meta"]["key"] == batch["meta"][1]["key"] and one["meta"]["mix_position"] == 1
    np.testing.assert_array_equal(one["depth"], batch["depth"][1].numpy())
    for m in batch["meta"]:
        assert m["mix_source"] == m["source"] and m["mix_epoch"] == 0


def test_collate_pads_agents():
    clips = [make_clip(key=f"c{i}", n_agents=n, seed=i) for i, n in enumerate((0, 3, 1))]
    b = M.collate(clips)
    assert b["images"].shape == (3, 8, 28, 42, 3) and b["images"].dtype == torch.uint8
    assert b["T_ego_cam"].dtype == torch.float64 and b["ego_status_valid"].dtype == torch.bool
    assert b["agents"]["boxes"].shape == (3, 9, 3, 7) and b["agents"]["valid"].shape == (3, 9, 3)
    valid = b["agents"]["valid"].numpy()
    assert not valid[0].any() and valid[1].all() and valid[2, :, :1].all() and not valid[2, :, 1:].any()
    np.testing.assert_array_equal(b["agents"]["boxes"][1].numpy(), clips[1]["agents"]["boxes"])
    assert b["agents"]["track_ids"] == [[], ["trk0", "trk1", "trk2"], ["trk0"]]
    assert [m["key"] for m in b["meta"]] == ["c0", "c1", "c2"]
    assert math.isnan(float(b["ego_status"][0, 4]))


def test_spawned_workers_and_no_torch_on_import(mix_path):
    import subprocess
    import sys

    code = "import sys, gwdata.mix, gwdata.commands.mix; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[1])
    ds = M.MixDataset(mix_path, fields=["meta"], batch_size=4)
    want = [[m["key"] for m in ds.batch_at(b)["meta"]] for b in range(3)]
    got = []
    for batch in ds.dataloader(num_workers=1, multiprocessing_context="spawn"):
        got.append([m["key"] for m in batch["meta"]])
        if len(got) == 3:
            break
    assert got == want and ds.consumed_samples == 12

#!/usr/bin/env python
"""Benchmark: clip storage v2 (segments, per-member CRC32, streamed index) against v1 and the ideal.

Sections, each measured in this one run on the same converted synthetic scenes:

- ``bytes``: bytes per clip of the v2 shards, of the same clips in the v1 layout (every clip stored whole:
  meta, geometry and its 8 frames' JPEG and depth PNG, one tar sample per clip) and of the ideal: each distinct
  frame's image + depth once plus every clip's own meta + geometry, no container overhead. The v1 shards are
  written here from the v2 clips' members, so both hold exactly the same bytes per member.
- ``loader``: clips/s of random access over every clip (all fields decoded), v2 (``gwdata.open_dataset``, CRC
  checked) against v1 (the same byte-range reads and the same decoder, no CRC), interleaved v1, v2, v1, v2 ...
  for ``--runs`` runs; reports each run's ratio, the median and the spread.
- ``checksum``: the share of v2 read time spent in ``zlib.crc32`` (timed alone over the same member bytes).
- ``convert``: worker CPU time per source frame of the nuScenes runner with one worker, v2 and (with
  ``--v1-tree``) v1, against the shared floor (bench/floor.py, bench/README.md), interleaved rounds in fresh
  processes through bench/convbench.py on bench_nuscenes.py's native 1600x900 fixture.
- ``rss``: peak RSS of ``gwdata convert`` (parent: scheduling, packing, the streamed index and manifest; workers:
  scene assembly) on the tiny toy source (tests/toy_source.py ``toy-tiny``) at 10^3, 10^4 and 10^5 clips.

    python bench/bench_storage.py                          # all sections (the 10^5-clip rss run takes minutes)
    python bench/bench_storage.py --sections bytes,loader,checksum --runs 7
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from gwdata import clip as clipfmt  # noqa: E402
from gwdata import open_dataset  # noqa: E402
from gwdata.shards import RangeReader, TarSampleWriter  # noqa: E402


def _bench_nuscenes():
    spec = importlib.util.spec_from_file_location("bench_nuscenes", REPO / "bench" / "bench_nuscenes.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def convert_fixture(root: Path, out: Path):
    from gwdata.assembly import ClipOptions
    from gwdata.convert import convert

    if not (out / "manifest.json").exists():
        convert("nuscenes", str(root), out, ClipOptions(), {"split": None, "cameras": "CAM_FRONT",
                                                            "version": "v1.0-mini", "can_bus": None,
                                                            "lidar_sweeps": 0},
                workers=1, progress=False, echo=lambda *_: None)
    return open_dataset(out)


def write_v1(ds, folder: Path) -> list:
    """The dataset's clips in the v1 layout (one sample per clip, all its members); returns per clip
    (shard path, {member: (offset, size)})."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "v1-000000.tar"
    w = TarSampleWriter(path)
    index = []
    for i in range(len(ds)):
        members = ds.read_members(i, _wanted=np.ones(len(ds._vocab), bool))
        e = w.add_sample(ds.keys[i], members)
        index.append((str(path), {n: (o, s) for n, o, s in zip(e.names, e.offsets, e.sizes)}))
    w.close()
    return index


def section_bytes(ds, v1_dir: Path) -> dict:
    v2_bytes = sum(s["bytes"] for s in ds.manifest["shards"])
    v1_bytes = os.path.getsize(v1_dir / "v1-000000.tar")
    frames, small = {}, 0
    names = ds.index.column("member_names").to_pylist()
    sizes = ds.index.column("member_sizes").to_pylist()
    offs = ds.index.column("member_offsets").to_pylist()
    shards = ds.index.column("shard").to_pylist()
    for nm, sz, of, sh in zip(names, sizes, offs, shards):
        for n, s, o in zip(nm, sz, of):
            if n.startswith("f"):
                frames[(sh, o)] = s  # a frame member shared by clips of one segment has one offset
            else:
                small += s
    ideal = sum(frames.values()) + small
    n = len(ds)
    return {"clips": n, "v1": v1_bytes / n, "v2": v2_bytes / n, "ideal": ideal / n}


def _v1_clip(reader, entry):
    path, members = entry
    return clipfmt.decode_clip({k: reader.read(path, o, s) for k, (o, s) in members.items()})


def section_loader(ds, v1_index, runs: int, seed: int = 0) -> dict:
    order = np.random.default_rng(seed).permutation(len(ds))
    reader = RangeReader()
    ratios, v1_rates, v2_rates = [], [], []
    for _ in range(runs):
        t = time.perf_counter()
        for i in order:
            _v1_clip(reader, v1_index[i])
        v1 = len(order) / (time.perf_counter() - t)
        t = time.perf_counter()
        for i in order:
            ds[int(i)]
        v2 = len(order) / (time.perf_counter() - t)
        v1_rates.append(v1)
        v2_rates.append(v2)
        ratios.append(v2 / v1)
    return {"runs": runs, "v1": v1_rates, "v2": v2_rates, "ratios": ratios}


def section_checksum(ds) -> dict:
    data = [ds.read_members(i) for i in range(len(ds))]
    t = time.perf_counter()
    for i in range(len(ds)):
        ds[i]
    read = time.perf_counter() - t
    t = time.perf_counter()
    for members in data:
        for v in members.values():
            zlib.crc32(v)
    crc = time.perf_counter() - t
    return {"read_s": read, "crc_s": crc, "share": crc / read,
            "mb": sum(len(v) for m in data for v in m.values()) / 1e6}


def section_convert(fixture: Path, repeat: int, v1_tree) -> dict:
    """Interleaved rounds of (v1 runner, v2 runner, floor) through bench/convbench.py: worker CPU time per frame
    of one-worker conversions and of bench/floor.py on the same frames. ``v1_tree``: a checkout of the v1 code
    (e.g. ``git archive 4fa48aa | tar -x -C DIR``); bench/convbench.py, floor.py and bench_nuscenes.py are copied
    into it so both runners are timed by the same harness."""
    from bench import convbench

    bn = _bench_nuscenes()
    scripts = {"v2": str(REPO / "bench" / "bench_nuscenes.py")}
    if v1_tree:
        for f in ("convbench.py", "floor.py", "bench_nuscenes.py", "__init__.py"):
            if (REPO / "bench" / f).exists():
                shutil.copy(REPO / "bench" / f, Path(v1_tree) / "bench" / f)
        scripts = {"v1": str(Path(v1_tree) / "bench" / "bench_nuscenes.py"), **scripts}
    res = {k: [] for k in scripts}
    floors = []
    for k in range(repeat):
        for name, script in scripts.items():
            r = convbench.run_child(script, "convert", "nuscenes", str(fixture), bn.SOURCE_OPTIONS,
                                    ("nuscenes.nuscenes",))
            res[name].append(1e3 * r["worker_cpu"] / r["frames"])
        f = convbench.run_child(scripts["v2"], "floor", "nuscenes", str(fixture), bn.SOURCE_OPTIONS)
        floors.append(1e3 * f["cpu_seconds"] / f["frames"])
        print(f"round {k + 1}: " + ", ".join(f"{n} {v[-1]:.1f}" for n, v in res.items()) +
              f", floor {floors[-1]:.1f} ms/frame", file=sys.stderr)
    return {"floor": floors, **res}


def child_rss(n_clips: int, workers: int) -> dict:
    import tests.toy_source as toy
    from gwdata.assembly import ClipOptions
    from gwdata.convert import convert

    tmp = Path(tempfile.mkdtemp(prefix="bench_rss_"))
    try:
        per_scene = min(n_clips, 250)
        toy.write_tiny_source(tmp / "raw", n_clips // per_scene, per_scene + 7)  # 4+4 frames: L - 7 clips
        t = time.perf_counter()
        s = convert("toy-tiny", str(tmp / "raw"), tmp / "out", ClipOptions(width=28), {"split": None},
                    workers=workers, progress=False, echo=lambda *_: None)
        dt = time.perf_counter() - t
        index_mb = (tmp / "out" / "index.parquet").stat().st_size / 2 ** 20
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {"clips": s.clips, "seconds": dt, "index_mb": index_mb,
            "parent_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "worker_mb": resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024}


def section_rss(sizes, workers) -> list:
    rows = []
    for n in sizes:
        r = subprocess.run([sys.executable, __file__, "--child", "rss", str(n), str(workers)], check=True,
                           stdout=subprocess.PIPE, text=True, cwd=REPO)
        rows.append(json.loads(r.stdout.strip().splitlines()[-1]))
        print(f"rss {n}: {rows[-1]}", file=sys.stderr)
    return rows


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sections", default="bytes,loader,checksum,convert,rss")
    ap.add_argument("--fixture", default=str(REPO / "bench_out" / "nuscenes_native"),
                    help="bench_nuscenes.py's fixture folder (written when missing)")
    ap.add_argument("--samples", type=int, default=40, help="keyframes of the fixture scene")
    ap.add_argument("--runs", type=int, default=7, help="interleaved loader runs")
    ap.add_argument("--repeat", type=int, default=3, help="convert/floor runs (best kept)")
    ap.add_argument("--rss-clips", default="1000,10000,100000")
    ap.add_argument("--rss-workers", type=int, default=2)
    ap.add_argument("--v1-tree", default=None, help="a checkout of the v1 code for the convert section")
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps(child_rss(int(args.child[1]), int(args.child[2]))))
        return
    sections = set(args.sections.split(","))
    fixture = Path(args.fixture)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=REPO).stdout.strip()
    print(f"Machine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}; commit "
          f"{commit}; load average {os.getloadavg()[0]:.1f}")
    if sections & {"bytes", "loader", "checksum", "convert"}:
        _bench_nuscenes().write_fixture(fixture, args.samples, 1084)
    tmp = Path(tempfile.mkdtemp(prefix="bench_storage_"))
    try:
        if sections & {"bytes", "loader", "checksum"}:
            ds = convert_fixture(fixture, tmp / "v2")
            v1_index = write_v1(ds, tmp / "v1")
            hw = ds.manifest["clip_format"]["image_hw"]
            print(f"\ndata: synthetic nuScenes CAM_FRONT, one chain of {args.samples} keyframes at 2 Hz, converted "
                  f"with the defaults ({hw[1]}x{hw[0]}, 4+4 frames, stride 1): {len(ds)} clips")
        if "bytes" in sections:
            b = section_bytes(ds, tmp / "v1")
            print("\n| layout | KB per clip | vs ideal |\n|---|---:|---:|")
            for k in ("v1", "v2", "ideal"):
                print(f"| {k} | {b[k] / 1e3:.1f} | {b[k] / b['ideal']:.3f}x |")
            print(f"v1 / v2 = {b['v1'] / b['v2']:.2f}x")
        if "loader" in sections:
            r = section_loader(ds, v1_index, args.runs)
            q = r["ratios"]
            print(f"\nloader, random access, all fields: v2/v1 clips/s per run "
                  f"{', '.join(f'{x:.3f}' for x in q)}; median {statistics.median(q):.3f}, spread "
                  f"{min(q):.3f}-{max(q):.3f}; v1 median {statistics.median(r['v1']):.1f} clips/s, v2 median "
                  f"{statistics.median(r['v2']):.1f} clips/s")
        if "checksum" in sections:
            c = section_checksum(ds)
            print(f"\nchecksum: crc32 over the {c['mb']:.1f} MB a full v2 pass reads takes {1e3 * c['crc_s']:.1f} ms "
                  f"of the pass's {1e3 * c['read_s']:.0f} ms: {100 * c['share']:.2f} % of read time")
        if "convert" in sections:
            c = section_convert(fixture, args.repeat, args.v1_tree)
            fl = c.pop("floor")
            print(f"\nconvert (nuScenes 1600x900 -> 518 wide, 1 worker, worker CPU ms per source frame, median "
                  f"(min-max) of {args.repeat} interleaved rounds): floor {statistics.median(fl):.1f} "
                  f"({min(fl):.1f}-{max(fl):.1f})")
            for name, v in c.items():
                q = [x / f for x, f in zip(v, fl)]
                print(f"- {name}: {statistics.median(v):.1f} ({min(v):.1f}-{max(v):.1f}) ms/frame, "
                      f"{statistics.median(q):.2f}x the floor ({min(q):.2f}-{max(q):.2f})")
        if "rss" in sections:
            rows = section_rss([int(x) for x in args.rss_clips.split(",")], args.rss_workers)
            print("\n| clips | parent peak RSS MB | worker peak RSS MB | index MB | seconds |\n"
                  "|---:|---:|---:|---:|---:|")
            for r in rows:
                print(f"| {r['clips']} | {r['parent_mb']:.0f} | {r['worker_mb']:.0f} | {r['index_mb']:.2f} | "
                      f"{r['seconds']:.0f} |")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()

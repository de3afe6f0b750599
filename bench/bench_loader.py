#!/usr/bin/env python
"""Benchmark: the mixing loader (gwdata.mix.MixDataset) against plain sequential webdataset and raw shard reads.

Rows, all in one run over the same shards (page cache warm after the first read; say so when quoting):

- ``raw read``: every shard file read sequentially in 4 MiB blocks (the disk / page-cache floor).
- ``webdataset``: plain ``webdataset.WebDataset(shards, shardshuffle=False)`` iterated in order, each sample (a
  segment) expanded into its clips with ``gwdata.segment.expand_segment`` (same fields as the loader; each
  frame decoded once per segment), no batching; once more with every member checked against its dataset's index
  (``expand_segment(..., index=ds)``, what ``expand_segments`` does).
- ``MixDataset``: one epoch of the mix through ``ds.dataloader(num_workers=k)`` (random access through the
  per-clip index, exact mixture, resumable), collated into torch batches; also once without collation.

MB/s counts the stored bytes each row reads: the whole shards for raw reads and webdataset, the members of each
delivered clip for the loader (a frame shared by overlapping clips is read once per clip there). Every row runs
``--repeat`` times, interleaved (row 1, row 2, ..., row 1, ...) so that load from other users hits all rows
alike; the table gives each row's best time and the median (min–max) over the runs, and the ratio against the
webdataset row of the same round. The schedule's own cost is reported per sample, for one bulk call over
10^6 positions and for per-batch calls.

    python bench/bench_loader.py                          # builds toy datasets in a temp dir
    python bench/bench_loader.py --data OS/ --data NUS/ --ratio 1:1 --batch-size 16
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from gwdata import open_dataset  # noqa: E402
from gwdata import clip as clipfmt  # noqa: E402
from gwdata import mix as mixlib  # noqa: E402
from gwdata import segment  # noqa: E402

from bench.convbench import commit  # noqa: E402


def build_toy(folder: Path, sizes, hw) -> list:
    from tests.clipfactory import write_toy_dataset

    out = []
    for i, n in enumerate(sizes):
        d = folder / f"toy{i}"
        write_toy_dataset(d, n, source=f"toy{i}", hw=hw, max_clips=32, seed=i + 1)
        out.append(d)
    return out


def clip_bytes(ds) -> np.ndarray:
    sizes = ds.index.column("member_sizes").combine_chunks()
    offs = sizes.offsets.to_numpy()
    vals = np.concatenate([[0], np.cumsum(sizes.values.to_numpy())])
    return vals[offs[1:]] - vals[offs[:-1]]


def bench_raw(shards) -> tuple:
    t = time.perf_counter()
    total = 0
    for p in shards:
        with open(p, "rb", buffering=0) as f:
            while True:
                b = f.read(4 << 20)
                if not b:
                    break
                total += len(b)
    return time.perf_counter() - t, total


def bench_wds(shards, fields, frames, batch_size=None, indexes=None) -> tuple:
    """Plain sequential webdataset; with ``batch_size``, also collated like the loader (same collate); with
    ``indexes`` (the datasets, in shard order), every member CRC-checked against its dataset's index."""
    import webdataset as wds  # imported (and warmed) in main(), outside the timings

    t = time.perf_counter()
    n = nbytes = 0
    pending = []
    parts = [([str(s) for s in shards], None)] if indexes is None else [(ds.shard_paths(), ds) for ds in indexes]
    samples = (s for urls, ds in parts for s in (
        (x, ds) for x in wds.WebDataset(urls, shardshuffle=False, empty_check=False)))
    for sample, ds in samples:
        nbytes += sum(len(v) for k, v in sample.items() if not k.startswith("__"))
        for clip in segment.expand_segment(sample, fields=fields, frames=frames, index=ds):
            n += 1
            if batch_size:
                pending.append(clip)
                if len(pending) == batch_size:
                    mixlib.collate(pending)
                    pending = []
            del clip
    return time.perf_counter() - t, n, nbytes


def cpu_seconds() -> float:
    """User + system CPU time of this process and its waited-for children (DataLoader workers)."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def run_rows(specs, repeat):
    """Run every row ``repeat`` times, interleaved (row 1, row 2, ..., row 1, ...) so that changing load on a
    shared machine hits all rows alike. Returns per row (name, workers, clips, nbytes, [wall s], [CPU s])."""
    runs = {name + workers: [name, workers, 0, 0, [], []] for name, workers, _ in specs}
    for _ in range(max(1, repeat)):
        for name, workers, fn in specs:
            c = cpu_seconds()
            dt, n, nbytes = fn()
            r = runs[name + workers]
            r[2], r[3] = n, nbytes
            r[4].append(dt)
            r[5].append(cpu_seconds() - c)
    return [tuple(runs[name + workers]) for name, workers, _ in specs]


def bench_loader(mix_path, workers, fields, frames, batch_size, bytes_per_clip, collate=True) -> tuple:
    kw = {} if collate else {"collate_fn": None}
    ds = mixlib.MixDataset(mix_path, fields=fields, frames=frames, batch_size=batch_size, rank=0, world_size=1,
                           **kw)
    t = time.perf_counter()
    n = nbytes = 0
    for batch in ds.dataloader(num_workers=workers):
        metas = batch["meta"] if collate else [c["meta"] for c in batch]
        for m in metas:
            nbytes += bytes_per_clip[m["mix_source"]][m["key"]]
        n += len(metas)
    return time.perf_counter() - t, n, nbytes


def bench_schedule(mix: mixlib.Mix, batch_size: int) -> tuple:
    doc = dict(mix.doc)
    doc["epoch"] = dict(doc["epoch"], clips=max(mix.epoch_clips, 10_000_000))
    big = mixlib.Mix(doc)
    big.schedule(0, 0, 1000)  # warm caches
    n = 1_000_000
    t = time.perf_counter()
    big.schedule(3, 0, n)
    bulk = (time.perf_counter() - t) / n * 1e6
    calls = 2000
    t = time.perf_counter()
    for b in range(calls):
        big.schedule(3, b * batch_size, (b + 1) * batch_size)
    per_batch = (time.perf_counter() - t) / (calls * batch_size) * 1e6
    n7 = 10_000_000
    big.schedule(3, 0, n7)  # first touch of the output memory
    t = time.perf_counter()
    big.schedule(3, 0, n7)
    t7 = time.perf_counter() - t
    return bulk, per_batch, t7


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", action="append", default=[], help="converted dataset folder (repeatable)")
    ap.add_argument("--ratio", default=None, help="mix ratio (default: equal weights, or 10:10:1:1 for toy data)")
    ap.add_argument("--toy-sizes", default="120,120,12,12", help="clips per toy source when no --data")
    ap.add_argument("--hw", default="128x224", help="toy image size HxW")
    ap.add_argument("--batch-size", type=int, default=8)
    ap.add_argument("--workers", default="0,1,2")
    ap.add_argument("--fields", default=None, help="comma-separated clip fields (default: all)")
    ap.add_argument("--frames", default=None, help="frame selection for images/depth/points: all|obs|fut")
    ap.add_argument("--repeat", type=int, default=5, help="interleaved runs per row")
    ap.add_argument("--keep", action="store_true", help="keep the temp dir")
    args = ap.parse_args(argv)

    import torch.utils.data  # noqa: F401  (import costs stay out of the timed rows)
    import webdataset  # noqa: F401

    fields = args.fields.split(",") if args.fields else None
    frames = {k: args.frames for k in clipfmt.PER_FRAME_FIELDS} if args.frames else None
    tmp = Path(tempfile.mkdtemp(prefix="gwdata-bench-"))
    try:
        if args.data:
            data = [Path(d) for d in args.data]
            ratio = args.ratio or ":".join("1" for _ in data)
        else:
            h, w = (int(v) for v in args.hw.lower().split("x"))
            sizes = [int(s) for s in args.toy_sizes.split(",")]
            t = time.perf_counter()
            data = build_toy(tmp, sizes, (h, w))
            print(f"built {len(sizes)} toy datasets ({sum(sizes)} clips, {h}x{w}) in "
                  f"{time.perf_counter() - t:.1f} s", file=sys.stderr)
            ratio = args.ratio or ("10:10:1:1" if len(sizes) == 4 else ":".join("1" for _ in sizes))
        mix_path = tmp / "bench.mix.json"
        mix = mixlib.write_mix(data, ratio, mix_path, seed=0)
        dsets = [open_dataset(d, fields=["meta"]) for d in data]
        shards = [p for ds in dsets for p in ds.shard_paths()]
        bytes_per_clip = {name: dict(zip(ds.keys, clip_bytes(ds).tolist())) for name, ds in zip(mix.names, dsets)}
        total_clips = sum(len(ds) for ds in dsets)

        bs = args.batch_size
        specs = [
            ("raw read (shard bytes)", "-", lambda: (lambda r: (r[0], total_clips, r[1]))(bench_raw(shards))),
            ("webdataset.WebDataset + decode", "0", lambda: bench_wds(shards, fields, frames)),
            ("webdataset.WebDataset + decode, CRC-checked against the index (expand_segments)", "0",
             lambda: bench_wds(shards, fields, frames, indexes=dsets)),
            ("MixDataset, no collate", "0",
             lambda: bench_loader(mix_path, 0, fields, frames, bs, bytes_per_clip, collate=False)),
            ("webdataset.WebDataset + decode + collate", "0",
             lambda: bench_wds(shards, fields, frames, batch_size=bs)),
        ]
        for k in [int(x) for x in args.workers.split(",")]:
            specs.append(("MixDataset + collate", str(k),
                          lambda k=k: bench_loader(mix_path, k, fields, frames, bs, bytes_per_clip)))
        rows = run_rows(specs, args.repeat)
        wds_times = rows[1][4]
        bulk, per_batch, t7 = bench_schedule(mix, args.batch_size)

        fmt = mix.doc["clip_format"]
        print(f"\nMachine: {platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}; "
              f"data: {', '.join(f'{n} ({c})' for n, c in zip(mix.names, mix.clips))} clips, image "
              f"{fmt['image_hw'][0]}x{fmt['image_hw'][1]}, {fmt['n_obs']}+{fmt['n_fut']} frames; ratio "
              f"{':'.join(map(str, mix.ratio))}; epoch {mix.epoch_clips} clips; batch {args.batch_size}; fields "
              f"{','.join(fields) if fields else 'all'}; page cache warm; {args.repeat} interleaved runs per row; "
              f"times include DataLoader worker start-up; CPU = main process + workers; commit {commit()}.\n")
        print("| reader | workers | clips | best s | median s (min–max) | clips/s (best) | MB/s read (best) | "
              "clips/s vs webdataset, same round: median (min–max) | CPU ms/clip (median) |")
        print("|---|---|---:|---:|---:|---:|---:|---:|---:|")
        wds_n = rows[1][2]
        for name, k, n, nbytes, walls, cpus in rows:
            best = min(walls)
            rel = [(n / w) / (wds_n / w0) for w, w0 in zip(walls, wds_times)]
            rel_s = "-" if name.startswith("raw") else \
                f"{statistics.median(rel):.2f}x ({min(rel):.2f}–{max(rel):.2f})"
            print(f"| {name} | {k} | {n} | {best:.3f} | {statistics.median(walls):.3f} ({min(walls):.3f}–"
                  f"{max(walls):.3f}) | {n / best:.1f} | {nbytes / best / 1e6:.1f} | {rel_s} | "
                  f"{1e3 * statistics.median(cpus) / n:.1f} |")
        print(f"\nSchedule cost: {bulk:.3f} µs/sample in one call over 10^6 positions "
              f"(10^7 positions: {t7:.2f} s); {per_batch:.2f} µs/sample in per-batch calls of "
              f"{args.batch_size}.")
    finally:
        if args.keep:
            print(f"kept {tmp}", file=sys.stderr)
        else:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()

#!/usr/bin/env python
"""Benchmark: `gwdata view` recordings — size against the clips' shard bytes, and writing time against decoding
the same clips through ``gwdata.open_dataset``, measured side by side in this one run.

Fixture (written once under bench_out/view/): the synthetic world as OpenScene (sparse LiDAR depth, one log of
20 frames at 2 Hz: 13 clips) and ParallelDomain (dense depth, 60 frames at 10 Hz: 5 chains of 12 frames, 25
clips), converted at the default 518x294. Per source, 10 clips evenly spaced through the index (``gwdata view --clips 10``).

- ``size``: the .rrd bytes against (a) the clips' bytes in the shards, i.e. the members each clip reads (its 8
  JPEGs, 8 depth PNGs, meta and geometry; a frame shared by two clips counts twice, as the recording logs it
  twice) and (b) the distinct shard bytes those members occupy (each shared frame once).
- ``time``: ``--runs`` interleaved rounds of (1) decoding the 10 clips with every field
  (``[ds[i] for i in indices]``, images, depth and point maps included) and (2) writing their recording
  (``gwdata.view.record.write_recording``, without a checkpoint). Wall time (the recording's writer thread is
  flushed before the clock stops) and the process's CPU time (all threads). Ratio = write / decode, median of
  the rounds' ratios.

    python bench/bench_view.py --runs 5
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from gwdata import open_dataset  # noqa: E402
from gwdata.view.clips import choose, resolve_sources  # noqa: E402

OUT = REPO / "bench_out" / "view"
CLIPS = 10


def fixture() -> dict:
    """{source: converted dataset folder}, written once."""
    from gwdata.assembly import ClipOptions
    from gwdata.convert import convert
    from gwdata.synth import World
    from gwdata.synth.dgp_writer import write_paralleldomain
    from gwdata.synth.openscene_writer import LogSpec, write_openscene

    folders = {s: OUT / "converted" / s for s in ("openscene", "paralleldomain")}
    if all((f / "manifest.json").exists() for f in folders.values()):
        return folders
    world = World(seed=0, duration_s=40.0)
    raw = {s: OUT / "raw" / s for s in folders}
    write_openscene(raw["openscene"], world, logs=[LogSpec("2021.05.12.22.00.38_veh-35_01008_01518", t0=2.0,
                                                           n_frames=20)], scale=0.3, render_cameras=("CAM_F0",))
    write_paralleldomain(raw["paralleldomain"], world, scenes=1, scale=1.0, n_frames=60)
    for s, out in folders.items():
        summary = convert(s, raw[s], out, ClipOptions(), {"split": None, "cameras": None}, workers=1,
                          progress=False, echo=lambda *a, **k: None)
        assert summary.manifest is not None and not summary.errors, summary.lines()
    return folders


def shard_bytes(ds, indices) -> tuple:
    """(bytes of the members the clips read, summed per clip; distinct shard byte ranges of those members)."""
    idx = ds.index
    shards, offs, sizes = idx.column("shard").to_pylist(), idx.column("member_offsets"), idx.column("member_sizes")
    per_clip, distinct = 0, set()
    for i in indices:
        o, s = offs[i].as_py(), sizes[i].as_py()
        per_clip += sum(s)
        distinct.update((shards[i], a, b) for a, b in zip(o, s))
    return per_clip, sum(b for _, _, b in distinct)


def one_round(folder, indices, rrd) -> dict:
    from gwdata.view.record import write_recording

    ds = open_dataset(folder)
    t0, c0 = time.perf_counter(), time.process_time()
    clips = [ds[i] for i in indices]
    t1, c1 = time.perf_counter(), time.process_time()
    del clips
    sources = choose(resolve_sources(folder), CLIPS)
    t2, c2 = time.perf_counter(), time.process_time()
    write_recording(sources, rrd)
    t3, c3 = time.perf_counter(), time.process_time()
    return {"decode_wall": t1 - t0, "decode_cpu": c1 - c0, "write_wall": t3 - t2, "write_cpu": c3 - c2}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=5)
    args = ap.parse_args()
    folders = fixture()
    print("| source | depth | clips | clips' shard bytes | distinct shard bytes | .rrd bytes | .rrd / clips' bytes "
          "| decode s (wall, cpu) | write s (wall, cpu) | write / decode (wall, cpu) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for s, folder in folders.items():
            ds = open_dataset(folder)
            (src,) = choose(resolve_sources(folder), CLIPS)
            per_clip, distinct = shard_bytes(ds, src.indices)
            rrd = Path(tmp) / f"{s}.rrd"
            rounds = [one_round(folder, src.indices, rrd) for _ in range(args.runs)]
            size = rrd.stat().st_size
            med = {k: statistics.median(r[k] for r in rounds) for k in rounds[0]}
            rw = statistics.median(r["write_wall"] / r["decode_wall"] for r in rounds)
            rc = statistics.median(r["write_cpu"] / r["decode_cpu"] for r in rounds)
            spread = [round(r["write_wall"] / r["decode_wall"], 2) for r in rounds]
            print(f"| {s} | {ds[0]['meta']['depth_kind']} | {len(src.indices)} | {per_clip:,} | {distinct:,} | "
                  f"{size:,} | {size / per_clip:.2f} | {med['decode_wall']:.3f}, {med['decode_cpu']:.3f} | "
                  f"{med['write_wall']:.3f}, {med['write_cpu']:.3f} | {rw:.2f}, {rc:.2f} (wall per round: "
                  f"{spread}) |")


if __name__ == "__main__":
    main()

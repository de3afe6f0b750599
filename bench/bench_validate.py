"""Benchmark of `gwdata validate`: time per clip, the decode vs check share, and a full validation's CPU time
against the conversion's CPU time of the same data, measured in the same run.

Uses native-size raw data, as the converter benches do: nuScenes CAM_FRONT 1600x900 JPEG with a 32 x 1084-point
LiDAR (bench/bench_nuscenes.py's fixture, 40 keyframes) and ParallelDomain yaw-0 640x480 with dense depth (60
frames at 10 Hz). Per source and round, in this process: convert with one worker (default clip options: 518
wide, 4 + 4 frames at 0.5 s), then validate the result with one worker (every shard hashed, every clip checked),
and report:

- conversion and validation CPU seconds (``time.process_time``: one worker, so the whole cost) and their ratio
  (the target: <= 0.5), per round and the median; the first round also pays each side's first calls;
- CPU ms per stored frame of each side, validation wall ms per clip;
- the decode share: the validator's CPU reading, CRC-checking and decoding members vs running the checks.

Usage: python bench/bench_validate.py [--rounds 3] [--samples 40] [--pd-frames 60] [--out bench_out/validate]
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _cpu(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.process_time() - c0, time.perf_counter() - t0


def _pd_fixture(root: Path, frames: int):
    from gwdata.synth import World
    from gwdata.synth.dgp_writer import write_paralleldomain

    stamp = root / f".done{frames}"
    if not stamp.exists():
        shutil.rmtree(root, ignore_errors=True)
        write_paralleldomain(str(root), World(seed=0, duration_s=40.0), scenes=[{"t0": 2.0, "n_frames": frames}],
                             scale=1.0)
        stamp.touch()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=3, help="(convert, validate) pairs per source, in this process")
    ap.add_argument("--samples", type=int, default=40, help="nuScenes keyframes (one scene)")
    ap.add_argument("--lidar-azimuth", type=int, default=1084)
    ap.add_argument("--pd-frames", type=int, default=60, help="ParallelDomain frames at 10 Hz")
    ap.add_argument("--out", default=str(REPO / "bench_out" / "validate"))
    args = ap.parse_args()

    from bench.bench_nuscenes import SOURCE_OPTIONS, write_fixture
    from gwdata.assembly import ClipOptions
    from gwdata.convert import convert
    from gwdata.validate import validate

    out = Path(args.out)
    ns_raw = REPO / "bench_out" / "nuscenes_native"
    write_fixture(ns_raw, args.samples, args.lidar_azimuth)
    _pd_fixture(out / "raw_pd", args.pd_frames)
    jobs = {"nuscenes": ("nuscenes", ns_raw, dict(SOURCE_OPTIONS)),
            "paralleldomain": ("paralleldomain", out / "raw_pd", {"split": None, "cameras": None})}
    rows = []
    for name, (source, raw, opts) in jobs.items():
        rounds = []
        for _ in range(args.rounds):
            shutil.rmtree(out / name, ignore_errors=True)
            summary, conv_cpu, _ = _cpu(lambda: convert(source, str(raw), out / name, ClipOptions(), dict(opts),
                                                        workers=1, progress=False, echo=lambda *a: None))
            assert summary.manifest is not None, summary.lines()
            run, val_cpu, val_wall = _cpu(lambda: validate(out / name, workers=1, progress=False))
            r = run.sources[0].result
            rounds.append({"convert_cpu_s": round(conv_cpu, 3), "validate_cpu_s": round(val_cpu, 3),
                           "ratio": round(val_cpu / conv_cpu, 3), "status": run.status,
                           "validate_ms_per_clip": round(1000 * val_wall / max(r.clips, 1), 1),
                           "decode_share": round(r.decode_s / max(r.decode_s + r.check_s, 1e-9), 3)})
        rows.append({"source": name, "clips": r.clips, "frames": r.frames, "rounds": rounds,
                     "median_ratio": round(statistics.median(x["ratio"] for x in rounds), 3)})
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                            cwd=REPO).stdout.strip()
    print(json.dumps({"commit": commit, "rows": rows}, indent=1))
    print("| source | clips | stored frames | convert CPU ms / frame | validate CPU ms / frame | validate / convert "
          "(rounds) | median | ms per clip (wall) | decode share | verdict |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for x in rows:
        rs, f = x["rounds"], max(x["frames"], 1)

        def per_frame(k):
            return " / ".join(f"{1000 * r[k] / f:.1f}" for r in rs)

        print(f"| {x['source']} | {x['clips']} | {x['frames']} | {per_frame('convert_cpu_s')} | "
              f"{per_frame('validate_cpu_s')} | {' / '.join(str(r['ratio']) for r in rs)} | "
              f"**{x['median_ratio']}** | {min(r['validate_ms_per_clip'] for r in rs)}–"
              f"{max(r['validate_ms_per_clip'] for r in rs)} | "
              f"{min(r['decode_share'] for r in rs):.0%}–{max(r['decode_share'] for r in rs):.0%} | "
              f"{', '.join(sorted({r['status'] for r in rs}))} |")


if __name__ == "__main__":
    main()

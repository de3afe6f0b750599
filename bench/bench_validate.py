"""Benchmark of `gwdata validate`: time per clip, the decode vs check share, and a full validation's CPU time
against the conversion's CPU time of the same data, measured in the same run.

Writes the synthetic world as nuScenes (CAM_FRONT, LiDAR depth) and ParallelDomain (dense depth), converts each
in this process (workers=1, so process CPU time is the whole cost), then validates each in this process
(workers=1) and reports:

- conversion CPU s and validation CPU s (``time.process_time``), and their ratio (the target: <= 0.5);
- validation wall ms per clip;
- the decode share: seconds spent reading and decoding members vs running the checks (the scanner's timers).

Usage: python bench/bench_validate.py [--samples 24] [--width 518] [--out bench_out/validate]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import time
from pathlib import Path


def _cpu(fn):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.process_time() - c0, time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=24, help="nuScenes keyframes (one scene)")
    ap.add_argument("--pd-frames", type=int, default=60, help="ParallelDomain frames at 10 Hz")
    ap.add_argument("--width", type=int, default=518)
    ap.add_argument("--out", default="bench_out/validate")
    args = ap.parse_args()

    from gwdata.assembly import ClipOptions
    from gwdata.convert import convert
    from gwdata.synth import World
    from gwdata.synth.dgp_writer import write_paralleldomain
    from gwdata.synth.nuscenes_writer import SceneSpec, write_nuscenes
    from gwdata.validate import validate

    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    world = World(seed=0, duration_s=40.0)
    scale = args.width / 1600 * 1.02
    write_nuscenes(out / "raw_ns", world, scenes=[SceneSpec("scene-0001", 3.0, args.samples)], scale=scale,
                   cameras=["CAM_FRONT"], radar=False, lidar_sweeps=0, camera_sweeps=0, workers=2)
    write_paralleldomain(str(out / "raw_pd"), world, scenes=[{"t0": 2.0, "n_frames": args.pd_frames}],
                         scale=args.width / 640 * 1.02)
    jobs = {"nuscenes": ("nuscenes", {"split": None, "cameras": "CAM_FRONT", "version": "v1.0-mini",
                                      "can_bus": None, "lidar_sweeps": 0}),
            "paralleldomain": ("paralleldomain", {"split": None, "cameras": None})}
    rows = []
    for name, (source, opts) in jobs.items():
        raw = out / ("raw_ns" if source == "nuscenes" else "raw_pd")
        summary, conv_cpu, conv_wall = _cpu(lambda: convert(
            source, str(raw), out / name, ClipOptions(width=args.width), dict(opts), workers=1, progress=False,
            echo=lambda *a: None))
        assert summary.manifest is not None, summary.lines()
        run, val_cpu, val_wall = _cpu(lambda: validate(out / name, workers=1, progress=False))
        r = run.sources[0].result
        rows.append({"source": name, "clips": r.clips, "frames": r.frames, "convert_cpu_s": round(conv_cpu, 2),
                     "validate_cpu_s": round(val_cpu, 2), "ratio": round(val_cpu / conv_cpu, 3),
                     "validate_ms_per_clip": round(1000 * val_wall / max(r.clips, 1), 1),
                     "decode_share": round(r.decode_s / max(r.decode_s + r.check_s, 1e-9), 3),
                     "status": run.status})
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True).stdout.strip()
    print(json.dumps({"commit": commit, "width": args.width, "rows": rows}, indent=1))
    print("| source | clips | frames | convert CPU s | validate CPU s | validate / convert | ms per clip | "
          "decode share | verdict |")
    print("|---|---|---|---|---|---|---|---|---|")
    for x in rows:
        print(f"| {x['source']} | {x['clips']} | {x['frames']} | {x['convert_cpu_s']} | {x['validate_cpu_s']} | "
              f"{x['ratio']} | {x['validate_ms_per_clip']} | {x['decode_share']:.0%} | {x['status']} |")


if __name__ == "__main__":
    main()

"""The alignment check on sparse single scenes over many seeds (not a test): the clean time-offset bias, clean
false alarms, and whether the fault is caught.

Per seed: one 40-keyframe nuScenes-style scene of World(seed) (bench/align_scenes.py: CAM_FRONT, 518 wide, a
6-ring LiDAR so that the scene is as sparse as a real one: ~150-250 depth-edge points), converted correctly and
with the camera's ego pose taken ``--offset-ms`` after the image (default 35 ms: the synthetic CAM_FRONT leads
the LiDAR by 35 ms, so this is "camera poses at the LiDAR time"). Prints per seed the pooled time offset with
its 95 % CI, edge points and the geometry.alignment status of both, then the mean clean estimate, the clean
false alarms (warn or fail) and the faults caught (fail).

Usage: python bench/bench_validate_align.py [--seeds 10] [--offset-ms 35] [--native-res] [--out bench_out/align]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--keyframes", type=int, default=40)
    ap.add_argument("--offset-ms", type=float, default=35.0)
    ap.add_argument("--native-res", action="store_true")
    ap.add_argument("--lidar-sweeps", type=int, default=0, help="converter option (the raw data has 2 sweeps "
                    "between keyframes when this is > 0)")
    ap.add_argument("--out", default=str(REPO / "bench_out" / "align"))
    args = ap.parse_args()

    from tests.align_scenes import convert_ns, late_camera_copy, write_scenes
    from gwdata.validate import validate

    out = Path(args.out)
    tag = f"k{args.keyframes}" + ("_native" if args.native_res else "") + f"_sw{args.lidar_sweeps}"
    rows = []
    for seed in range(args.seeds):
        raw_sw = 2 if args.lidar_sweeps else 0
        raw = out / (f"raw_s{seed}" if args.keyframes == 40 and not raw_sw else f"raw_s{seed}_k{args.keyframes}_sw{raw_sw}")
        write_scenes(raw, seed, [("scene-0001", 1.0, args.keyframes)], lidar_sweeps=raw_sw)
        d = out / f"s{seed}_{tag}"
        opts = {"native_res": True} if args.native_res else {}
        if args.lidar_sweeps:
            opts["lidar_sweeps"] = args.lidar_sweeps
        late = d / f"late{int(args.offset_ms)}"
        if not (late / "manifest.json").exists():
            convert_ns(raw, d / "clean", **dict(opts))
            late_camera_copy(raw, d / "raw_late", int(round(args.offset_ms * 1000)))
            convert_ns(d / "raw_late", late, **dict(opts))
        row = []
        for k in (d / "clean", late):
            run = validate(k, workers=2, progress=False)
            src = run.sources[0]
            p = next(iter(src.pooled.values()))
            st = src.result.checks["geometry.alignment"].status
            row.append((1000 * p.time_offset, 1000 * p.time_ci[0], 1000 * p.time_ci[1], p.time_points, st))
        rows.append(row)
        print(f"seed {seed}: " + " | ".join(f"{n} {a:+6.1f} ms [{b:+6.1f}, {c:+6.1f}], {pts} edge points, {st}"
                                            for n, (a, b, c, pts, st) in zip(("clean", "fault"), row)), flush=True)
    c = np.array([r[0][0] for r in rows])
    f = np.array([r[1][0] for r in rows])
    print(f"\n{tag}, fault {args.offset_ms:g} ms, {len(rows)} seeds: clean mean {c.mean():+.1f} ms (sd {c.std():.1f}); "
          f"fault mean {f.mean():+.1f} ms (sd {f.std():.1f}); clean false alarms: "
          f"{sum(r[0][4] == 'fail' for r in rows)} fail, {sum(r[0][4] == 'warn' for r in rows)} warn; fault caught "
          f"(fail): {sum(r[1][4] == 'fail' for r in rows)} of {len(rows)}")


if __name__ == "__main__":
    main()

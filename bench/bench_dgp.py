"""Benchmark: `gwdata convert paralleldomain` / `realdrivesim` CPU time per source frame vs the floor.

Writes the synthetic world at native size (PD 640x480, 3 scenes of 50 frames at 10 Hz like PD-4D; RDS
2048x1024, 3 scenes of 20 frames at 2 Hz, the 2nd and 3rd byte copies of the 1st). Per interleaved round, in
fresh processes (bench/convbench.py): the real runner with one worker (default output: 518 wide, 0.5 s step,
4 + 4 frames), then the floor (bench/floor.py, defined in bench/README.md) on the same source frames.

    python bench/bench_dgp.py [--out bench_out/dgp] [--pd-frames 50] [--rds-frames 20] [--pd-scenes 3]
                              [--rds-scenes 3] [--sources paralleldomain,realdrivesim] [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from bench import convbench  # noqa: E402


def write_fixtures(out, pd_frames, rds_frames, pd_scenes, rds_scenes):
    from gwdata.synth import World
    from gwdata.synth.dgp_writer import write_paralleldomain, write_realdrivesim

    world = World(seed=0, duration_s=40.0)
    pd_root, rds_root = os.path.join(out, "pd_raw"), os.path.join(out, "rds_raw")
    stamp_pd = os.path.join(pd_root, f".done{pd_frames}x{pd_scenes}")
    stamp_rds = os.path.join(rds_root, f".done{rds_frames}x{rds_scenes}")
    if not os.path.exists(stamp_pd):
        t = time.time()
        write_paralleldomain(pd_root, world, scenes=pd_scenes, scale=1.0, n_frames=pd_frames, cameras=("yaw-0",))
        open(stamp_pd, "w").close()
        print(f"wrote PD fixture ({pd_scenes} x {pd_frames} frames 640x480) in {time.time() - t:.0f}s", file=sys.stderr)
    if not os.path.exists(stamp_rds):
        t = time.time()
        write_realdrivesim(rds_root, world, scenes=1, scale=1.0, n_frames=rds_frames)
        # further scenes are byte copies of the first (rendering 2048x1024 is slow; decoding cost is the same)
        for k in range(2, rds_scenes + 1):
            for mod in ("rgb/rgb", "depth", "semantic_segmentation_2d", "calibration", ""):
                shutil.copytree(os.path.join(rds_root, mod, "scene_000001"),
                                os.path.join(rds_root, mod, f"scene_{k:06d}"))
        open(stamp_rds, "w").close()
        print(f"wrote RDS fixture ({rds_scenes} x {rds_frames} frames 2048x1024) in {time.time() - t:.0f}s",
              file=sys.stderr)
    return pd_root, rds_root


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default=os.path.join(REPO, "bench_out", "dgp"))
    ap.add_argument("--pd-frames", type=int, default=50)
    ap.add_argument("--rds-frames", type=int, default=20)
    ap.add_argument("--pd-scenes", type=int, default=3)
    ap.add_argument("--rds-scenes", type=int, default=3)
    ap.add_argument("--sources", default="paralleldomain,realdrivesim")
    ap.add_argument("--repeat", type=int, default=5,
                    help="fresh processes per source, each 2 alternating (convert, floor) pairs")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        convbench.child_main(a.child)
        return
    pd_root, rds_root = write_fixtures(a.out, a.pd_frames, a.rds_frames, a.pd_scenes, a.rds_scenes)
    opts = {"split": None, "cameras": None}
    cases = {"ParallelDomain": ("paralleldomain", pd_root, opts, ()),
             "RealDriveSim": ("realdrivesim", rds_root, opts, ())}
    want = a.sources.split(",")
    cases = [(k, *v) for k, v in cases.items() if v[0] in want]
    res = convbench.rounds(__file__, cases, a.repeat)
    convbench.report(res, {"ParallelDomain": "640×480 RGBA PNG + depth npz",
                           "RealDriveSim": "2048×1024 RGBA PNG + depth npz"}, a.repeat)


if __name__ == "__main__":
    main()

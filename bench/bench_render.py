#!/usr/bin/env python
"""Benchmark: the synthetic world's renderer (gwdata.synth), camera frames and LiDAR sweeps.

One process, OpenCV single-threaded. For each case the first call is timed on its own (it builds the per-camera
ray table, cached afterwards), then ``--repeat`` warm calls at other times of the drive; the warm figure is the
median with its range. CPU seconds (the machine is shared) and wall seconds are both reported.

    python bench/bench_render.py [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.convbench import commit  # noqa: E402


def cases():
    from gwdata.synth import world as w

    nus = w.nuscenes_cameras()[0]
    small = w.nuscenes_cameras(scale=518 / 1600)[0]
    ops = w.openscene_cameras()[0]

    def cam(c):
        return lambda world, t: world.render(c, t)

    return [
        (f"camera {small.width}×{small.height} (nuScenes CAM_FRONT scaled)", cam(small)),
        (f"camera {nus.width}×{nus.height} (nuScenes CAM_FRONT)", cam(nus)),
        (f"camera {ops.width}×{ops.height} with distortion (OpenScene CAM_F0)", cam(ops)),
        ("LiDAR sweep 32×1024", lambda world, t: world.lidar_sweep(w.nuscenes_lidar_extrinsics(), t, 32, 1024)),
    ]


def timed(fn):
    c, t = time.process_time(), time.perf_counter()
    fn()
    return time.process_time() - c, time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="warm calls per case")
    a = ap.parse_args()
    import cv2

    from gwdata.synth import World

    cv2.setNumThreads(1)
    world = World(seed=0, duration_s=40.0)
    rows = []
    for name, fn in cases():
        first = timed(lambda: fn(world, 5.0))
        warm = [timed(lambda k=k: fn(world, 6.0 + 0.5 * k)) for k in range(a.repeat)]
        rows.append((name, first, warm))
        print(f"{name}: first {first[0]:.2f} s CPU, warm median {statistics.median(x[0] for x in warm):.2f} s",
              file=sys.stderr)
    print(f"Synthetic-world render, {platform.machine()}, {os.cpu_count()} cores, Python "
          f"{platform.python_version()}, commit {commit()}; one process; warm = median (min–max) of "
          f"{a.repeat} calls at other times of the drive.")
    print()
    print("| frame | first call CPU s (wall s) | warm CPU s | warm wall s |")
    print("|---|---:|---:|---:|")
    for name, first, warm in rows:
        cpu, wall = [x[0] for x in warm], [x[1] for x in warm]
        print(f"| {name} | {first[0]:.2f} ({first[1]:.2f}) | {statistics.median(cpu):.2f} ({min(cpu):.2f}–"
              f"{max(cpu):.2f}) | {statistics.median(wall):.2f} ({min(wall):.2f}–{max(wall):.2f}) |")


if __name__ == "__main__":
    main()

#!/usr/bin/env python
"""Benchmark: `gwdata convert nuscenes` on a native 1600x900 synthetic nuScenes v1.0 dataset, next to the floor.

Per interleaved round, in fresh processes (bench/convbench.py): the real runner with one worker (default clip
options: 518 wide, CAM_FRONT, no extra sweeps) from the 13 JSON tables to packed shards + manifest, then the
floor (bench/floor.py, defined in bench/README.md) on the same 40 keyframes. The figure is worker CPU time per
frame over the floor's; start-up (module imports, table load) and packing are reported on their own.

    python bench/bench_nuscenes.py                     # writes bench_out/nuscenes_native once (~2 min)
    python bench/bench_nuscenes.py --samples 40 --repeat 5
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench import convbench  # noqa: E402

VERSION = "v1.0-mini"
CAMERA = "CAM_FRONT"


def write_fixture(root: Path, samples: int, azimuth: int):
    from gwdata.synth import World
    from gwdata.synth.nuscenes_writer import SceneSpec, write_nuscenes

    marker = root / "bench.json"
    spec = {"samples": samples, "azimuth": azimuth, "camera": CAMERA}
    if marker.exists() and json.loads(marker.read_text()) == spec:
        return
    shutil.rmtree(root, ignore_errors=True)
    t = time.perf_counter()
    write_nuscenes(root, World(seed=0, duration_s=40.0), scenes=[SceneSpec("scene-0001", 2.0, samples)],
                   version=VERSION, scale=1.0, cameras=[CAMERA], images="render", lidar_azimuth_steps=azimuth,
                   lidar_sweeps=0, camera_sweeps=0, radar=False, workers=os.cpu_count() or 1)
    marker.write_text(json.dumps(spec))
    print(f"fixture: {samples} samples of {CAMERA} at 1600x900 written in {time.perf_counter() - t:.0f} s -> {root}",
          file=sys.stderr)


SOURCE_OPTIONS = {"split": None, "cameras": CAMERA, "version": VERSION, "can_bus": None, "lidar_sweeps": 0}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REPO / "bench_out" / "nuscenes_native"))
    ap.add_argument("--samples", type=int, default=40, help="keyframes of the one scene (a real scene has ~40)")
    ap.add_argument("--lidar-azimuth", type=int, default=1084, help="32 rings x this (~34k points like nuScenes)")
    ap.add_argument("--repeat", type=int, default=5, help="fresh processes, each 2 alternating (convert, floor) pairs")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        convbench.child_main(a.child)
        return
    root = Path(a.data)
    write_fixture(root, a.samples, a.lidar_azimuth)
    n_pts = next((root / "samples" / "LIDAR_TOP").glob("*.pcd.bin")).stat().st_size // 20
    label = "nuScenes"
    res = convbench.rounds(__file__, [(label, "nuscenes", str(root), SOURCE_OPTIONS, ("gwdata.convert", "gwdata.sources.nuscenes"))],
                           a.repeat)
    convbench.report(res, {label: f"1600×900 JPEG + {n_pts}-point `.pcd.bin`, {CAMERA}"}, a.repeat)


if __name__ == "__main__":
    main()

#!/usr/bin/env python
"""Benchmark: `gwdata convert openscene` on native 1920x1080 synthetic OpenScene logs, next to the floor.

Per interleaved round, in fresh processes (bench/convbench.py): the real runner with one worker (default clip
options: 518 wide) from the log pickle to packed shards + manifest, then the floor (bench/floor.py, defined in
bench/README.md) on the same frames. The cameras are distorted: the converter undistorts straight onto the
output grid, which the floor does not do (it only resizes), so undistortion is part of the converter's ratio.

    python bench/bench_openscene.py                    # writes bench_out/openscene_native once (~1-2 min)
    python bench/bench_openscene.py --frames 24 --cameras CAM_F0,CAM_B0
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bench import convbench  # noqa: E402

LOG = "2021.05.12.22.00.38_veh-35_01008_01518"


def write_fixture(root: Path, frames: int, cameras, channels: int, azimuth: int):
    from gwdata.synth import World
    from gwdata.synth.openscene_writer import LogSpec, write_openscene

    marker = root / "bench.json"
    spec = {"frames": frames, "cameras": list(cameras), "channels": channels, "azimuth": azimuth}
    if marker.exists() and json.loads(marker.read_text()) == spec:
        return
    shutil.rmtree(root, ignore_errors=True)
    t = time.perf_counter()
    write_openscene(root, World(seed=0, duration_s=40.0), [LogSpec(LOG, t0=4.0, n_frames=frames)], split="mini",
                    scale=1.0, render_cameras=tuple(cameras), lidar_channels=channels, lidar_azimuth_steps=azimuth)
    marker.write_text(json.dumps(spec))
    print(f"fixture: {frames} frames x {len(cameras)} cameras at 1920x1080 written in "
          f"{time.perf_counter() - t:.0f} s -> {root}", file=sys.stderr)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REPO / "bench_out" / "openscene_native"))
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--cameras", default="CAM_F0")
    ap.add_argument("--lidar-channels", type=int, default=64)
    ap.add_argument("--lidar-azimuth", type=int, default=2048)
    ap.add_argument("--repeat", type=int, default=5, help="fresh processes, each 2 alternating (convert, floor) pairs")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        convbench.child_main(a.child)
        return
    root = Path(a.data)
    write_fixture(root, a.frames, a.cameras.split(","), a.lidar_channels, a.lidar_azimuth)
    first_pcd = next((root / "sensor_blobs" / "mini" / LOG / "MergedPointCloud").glob("*.pcd"))
    n_pts = int(next(x for x in first_pcd.read_bytes()[:1000].split(b"\n") if x.startswith(b"POINTS")).split()[1])
    label = "OpenScene"
    res = convbench.rounds(__file__, [(label, "openscene", str(root), {"split": "mini", "cameras": a.cameras,
                                                                        "scene_filter": None}, ())], a.repeat)
    convbench.report(res, {label: f"1920×1080 distorted JPEG + {n_pts}-point PCD, {a.cameras}"},
                     a.repeat)


if __name__ == "__main__":
    main()

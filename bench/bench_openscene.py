#!/usr/bin/env python
"""Benchmark: `gwdata convert openscene` on native 1920x1080 synthetic OpenScene logs, next to the floor.

Rows, measured in one run on the same files (page cache warm: the fixture was just written or read):

- ``convert``: the real runner (``gwdata.convert.convert``, one worker, default clip options: 518 wide), from log
  pickle to packed shards + manifest. Source frames/s = frames processed / wall time of the whole call.
- ``floor``: per source frame, the work no converter can skip: read + decode the 1920x1080 JPEG, crop/resize to
  the output size, encode the output JPEG (q95) and the 16-bit depth PNG, read the MergedPointCloud .pcd.
- ``floor + undistort``: the floor plus the cv2.remap undistortion an OpenScene frame needs (its cameras are
  distorted), with the remap tables built once.

Each row runs in a fresh Python process so its peak RSS (resource.getrusage maxrss) is that of one worker.

    python bench/bench_openscene.py                    # writes bench_out/openscene_native once (~2 min)
    python bench/bench_openscene.py --frames 24 --cameras CAM_F0,CAM_B0
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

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


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def _best(times) -> dict:
    wall, cpu = min(times)
    return {"seconds": wall, "cpu_seconds": cpu}


def child_convert(root: str, cameras: str, passes: int) -> dict:
    from gwdata.assembly import ClipOptions
    from gwdata.convert import convert

    times = []
    for _ in range(passes):
        out = tempfile.mkdtemp(prefix="bench_os_")
        try:
            t, c = time.perf_counter(), time.process_time()
            s = convert("openscene", root, out, ClipOptions(), {"split": "mini", "cameras": cameras,
                                                                 "scene_filter": None}, workers=1, progress=False,
                        echo=lambda *_: None)
            times.append((time.perf_counter() - t, time.process_time() - c))
        finally:
            shutil.rmtree(out, ignore_errors=True)
    return {**_best(times), "frames": s.frames, "clips": s.clips, "maxrss_mb": _maxrss_mb()}


def child_floor(root: str, cameras: str, undistort: bool, passes: int) -> dict:
    import cv2
    import numpy as np

    from gwdata import clip as clipfmt
    from gwdata import geometry, imaging
    from gwdata.sources import pcd, safe_pickle

    blobs = Path(root) / "sensor_blobs" / "mini"
    frames = safe_pickle.load_pickle(Path(root) / "navsim_logs" / "mini" / f"{LOG}.pkl")
    cams = cameras.split(",")
    # depth maps to encode, made outside the timed loop (projection is converter work, not floor)
    jobs = []
    for fr in frames:
        pts = pcd.read_pcd_xyz(blobs / fr["lidar_path"])
        for c in cams:
            cam = fr["cams"][c]
            T = geometry.make_se3(cam["sensor2lidar_rotation"], cam["sensor2lidar_translation"])
            plan = imaging.plan_output(cam["cam_intrinsic"], (1080, 1920))
            depth = geometry.project_to_depth(geometry.transform_points(geometry.invert_se3(T), pts), plan.K_out,
                                              plan.out_hw)
            jobs.append((blobs / cam["data_path"], blobs / fr["lidar_path"], cam, plan, depth))
    maps = {}
    for _, _, cam, _, _ in jobs:  # remap tables built outside the timed loop (once per camera, as converters do)
        key = cam["data_path"].split("/")[1]
        if undistort and key not in maps:
            K = np.asarray(cam["cam_intrinsic"], np.float64)
            maps[key] = cv2.initUndistortRectifyMap(K, np.asarray(cam["distortion"], np.float64), None, K,
                                                    (1920, 1080), cv2.CV_16SC2)
    times = []
    for _ in range(passes):
        t, c = time.perf_counter(), time.process_time()
        for img_path, pcd_path, cam, plan, depth in jobs:
            data = img_path.read_bytes()
            img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
            if undistort:
                m1, m2 = maps[cam["data_path"].split("/")[1]]
                img = cv2.remap(img, m1, m2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
            clipfmt.encode_jpeg(imaging.resample_image(img, plan))
            clipfmt.encode_depth_png(depth)
            pcd.read_pcd_xyz(pcd_path)  # once per camera frame: a converter reads the cloud per camera stream
        times.append((time.perf_counter() - t, time.process_time() - c))
    return {**_best(times), "frames": len(jobs), "maxrss_mb": _maxrss_mb()}


def run_child(kind, root, cams, *extra) -> dict:
    out = subprocess.run([sys.executable, __file__, *extra, "--child", kind, root, cams], check=True,
                         stdout=subprocess.PIPE, text=True, cwd=REPO)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REPO / "bench_out" / "openscene_native"))
    ap.add_argument("--frames", type=int, default=16)
    ap.add_argument("--cameras", default="CAM_F0")
    ap.add_argument("--lidar-channels", type=int, default=64)
    ap.add_argument("--lidar-azimuth", type=int, default=2048)
    ap.add_argument("--repeat", type=int, default=5, help="passes of each row; the fastest is reported")
    ap.add_argument("--threads", type=int, default=1,
                    help="OpenCV threads per worker (1: a worker among parallel workers; 0: OpenCV's default)")
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        kind, root, cams = a.child[:3]
        if a.threads:
            import cv2
            cv2.setNumThreads(a.threads)
        if kind == "fixture":
            write_fixture(Path(root), a.frames, cams.split(","), a.lidar_channels, a.lidar_azimuth)
            print(json.dumps({}))
            return
        res = child_convert(root, cams, a.repeat) if kind == "convert" else \
            child_floor(root, cams, kind == "undistort", a.repeat)
        print(json.dumps(res))
        return
    root = Path(a.data)
    # every step runs in its own process, started from this small one: Linux keeps ru_maxrss across fork + exec,
    # so a child of a process that rendered the fixture would report the renderer's peak
    run_child("fixture", str(root), a.cameras, "--frames", str(a.frames), "--lidar-channels",
              str(a.lidar_channels), "--lidar-azimuth", str(a.lidar_azimuth))
    rows = {}
    for kind in ("convert", "floor", "undistort"):
        rows[kind] = run_child(kind, str(root), a.cameras, "--repeat", str(a.repeat), "--threads", str(a.threads))
    conv, floor, und = rows["convert"], rows["floor"], rows["undistort"]

    def fps(r):
        return r["frames"] / r["seconds"]

    def cfps(r):  # CPU time: stable when other processes share the cores (wall >> CPU then)
        return r["frames"] / r["cpu_seconds"]

    first_pcd = next((root / "sensor_blobs" / "mini" / LOG / "MergedPointCloud").glob("*.pcd"))
    n_pts = int(next(x for x in first_pcd.read_bytes()[:1000].split(b"\n") if x.startswith(b"POINTS")).split()[1])
    print(f"OpenScene converter, {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}; input 1920x1080 JPEG (q95, distorted) + binary PCD "
          f"({n_pts} points), output 518x294, camera(s) {a.cameras}, {conv['clips']} clips; best of {a.repeat} passes, "
          f"OpenCV threads {a.threads or 'default'}")
    print()
    print("| row | source frames | wall s | CPU s | frames/s per worker (wall) | frames/s per worker (CPU) | "
          "CPU ms/frame | peak RSS per worker (MB) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for name, r in (("convert (gwdata convert openscene, 1 worker)", conv),
                    ("floor: decode+resize+encode+depth PNG+read PCD", floor),
                    ("floor + undistort (cv2.remap)", und)):
        print(f"| {name} | {r['frames']} | {r['seconds']:.2f} | {r['cpu_seconds']:.2f} | {fps(r):.1f} | "
              f"{cfps(r):.1f} | {1000 / cfps(r):.1f} | {r['maxrss_mb']:.0f} |")
    print()
    print(f"ratio convert / floor (time per frame): wall {fps(floor) / fps(conv):.2f}x, CPU "
          f"{cfps(floor) / cfps(conv):.2f}x; convert / (floor + undistort): wall {fps(und) / fps(conv):.2f}x, CPU "
          f"{cfps(und) / cfps(conv):.2f}x")


if __name__ == "__main__":
    main()

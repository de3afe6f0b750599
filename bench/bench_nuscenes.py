#!/usr/bin/env python
"""Benchmark: `gwdata convert nuscenes` on a native 1600x900 synthetic nuScenes v1.0 dataset, next to the floor.

Rows, measured in one run on the same files (page cache warm: the fixture was just written or read):

- ``convert``: the real runner (``gwdata.convert.convert``, one worker, default clip options: 518 wide, CAM_FRONT,
  no extra sweeps), from the 13 JSON tables to packed shards + manifest. Source frames/s = frames processed /
  wall time of the whole call, which includes the once-per-run parent work (importing nuscenes-devkit, ~1.5 s,
  and loading its tables) that a real dataset amortises over thousands of frames.
- ``convert, worker``: the same run's per-scene worker time only (``convert_scene``: frame records -> decoded,
  projected, encoded clips -> part file), i.e. the steady-state cost per frame of a long conversion.
- ``floor``: per source frame, the work no converter can skip: read + decode the 1600x900 JPEG, crop/resize to
  the output size, encode the output JPEG (q95) and the 16-bit depth PNG, read the LIDAR_TOP ``.pcd.bin``
  (BGR throughout: no channel swap; the depth map is projected outside the timed loop).

Each row runs in a fresh Python process so its peak RSS (resource.getrusage maxrss) is that of one worker.

    python bench/bench_nuscenes.py                     # writes bench_out/nuscenes_native once (~1-2 min)
    python bench/bench_nuscenes.py --samples 40 --repeat 3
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


def _maxrss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: KiB


def child_convert(root: str) -> dict:
    import gwdata.convert as runner
    from gwdata.assembly import ClipOptions

    worker_s = []
    scene_job = runner.convert_scene

    def timed(job):  # the per-scene worker call (load_scene + assembly + part file), as the pool would run it
        t0 = time.perf_counter()
        rec = scene_job(job)
        worker_s.append(time.perf_counter() - t0)
        return rec

    runner.convert_scene = timed
    out = tempfile.mkdtemp(prefix="bench_ns_")
    try:
        t = time.perf_counter()
        s = runner.convert("nuscenes", root, out, ClipOptions(), {"split": None, "cameras": CAMERA,
                                                                 "version": VERSION, "can_bus": None,
                                                                 "lidar_sweeps": 0},
                           workers=1, progress=False, echo=lambda *_: None)
        dt = time.perf_counter() - t
    finally:
        shutil.rmtree(out, ignore_errors=True)
    return {"seconds": dt, "worker_seconds": sum(worker_s), "frames": s.frames, "clips": s.clips,
            "maxrss_mb": _maxrss_mb()}


def child_floor(root: str) -> dict:
    import cv2
    import numpy as np

    from gwdata import clip as clipfmt
    from gwdata import geometry, imaging

    tables = Path(root) / VERSION
    sd = json.loads((tables / "sample_data.json").read_text())
    cs = {r["token"]: r for r in json.loads((tables / "calibrated_sensor.json").read_text())}
    cam = [r for r in sd if r["is_key_frame"] and f"/{CAMERA}/" in r["filename"]]
    lidar = sorted((r for r in sd if r["is_key_frame"] and "/LIDAR_TOP/" in r["filename"]),
                   key=lambda r: r["timestamp"])
    cam.sort(key=lambda r: r["timestamp"])
    jobs = []
    for c, ld in zip(cam, lidar):
        # depth map to encode, made outside the timed loop (projection is converter work, not floor)
        K = np.asarray(cs[c["calibrated_sensor_token"]]["camera_intrinsic"], np.float64)
        T_cam = geometry.make_se3(geometry.quat_wxyz_to_matrix(cs[c["calibrated_sensor_token"]]["rotation"]),
                                  cs[c["calibrated_sensor_token"]]["translation"])
        T_lid = geometry.make_se3(geometry.quat_wxyz_to_matrix(cs[ld["calibrated_sensor_token"]]["rotation"]),
                                  cs[ld["calibrated_sensor_token"]]["translation"])
        pts = np.fromfile(Path(root) / ld["filename"], dtype="<f4").reshape(-1, 5)[:, :3]
        plan = imaging.plan_output(K, (c["height"], c["width"]))
        depth = geometry.project_to_depth(geometry.transform_points(geometry.invert_se3(T_cam) @ T_lid, pts),
                                          plan.K_out, plan.out_hw)
        jobs.append((Path(root) / c["filename"], Path(root) / ld["filename"], plan, depth))
    t = time.perf_counter()
    for img_path, pcd_path, plan, depth in jobs:
        data = img_path.read_bytes()
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)  # no RGB round trip in the floor
        ok, _ = cv2.imencode(".jpg", imaging.resample_image(bgr, plan), [cv2.IMWRITE_JPEG_QUALITY, clipfmt.JPEG_QUALITY])
        clipfmt.encode_depth_png(depth)
        np.frombuffer(pcd_path.read_bytes(), dtype="<f4").reshape(-1, 5)
    dt = time.perf_counter() - t
    return {"seconds": dt, "frames": len(jobs), "maxrss_mb": _maxrss_mb()}


def run_child(kind, root, *extra) -> dict:
    out = subprocess.run([sys.executable, __file__, *extra, "--child", kind, root], check=True,
                         stdout=subprocess.PIPE, text=True, cwd=REPO)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(REPO / "bench_out" / "nuscenes_native"))
    ap.add_argument("--samples", type=int, default=40, help="keyframes of the one scene (a real scene has ~40)")
    ap.add_argument("--lidar-azimuth", type=int, default=1084, help="32 rings x this (~34k points like nuScenes)")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each row; the fastest is reported")
    ap.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.child:
        kind, root = a.child[:2]
        if kind == "fixture":
            write_fixture(Path(root), a.samples, a.lidar_azimuth)
            print(json.dumps({}))
            return
        print(json.dumps(child_convert(root) if kind == "convert" else child_floor(root)))
        return
    root = Path(a.data)
    # every step runs in its own process, started from this small one: Linux keeps ru_maxrss across fork + exec,
    # so a child of a process that rendered the fixture would report the renderer's peak
    run_child("fixture", str(root), "--samples", str(a.samples), "--lidar-azimuth", str(a.lidar_azimuth))
    runs = {"convert": [], "floor": []}
    for _ in range(a.repeat):  # interleaved, so that a busy machine slows both rows alike
        for kind in runs:
            runs[kind].append(run_child(kind, str(root)))
    conv = min(runs["convert"], key=lambda r: r["worker_seconds"])
    floor = min(runs["floor"], key=lambda r: r["seconds"])

    def fps(r):
        return r["frames"] / r["seconds"]

    first = next((root / "samples" / "LIDAR_TOP").glob("*.pcd.bin"))
    n_pts = first.stat().st_size // 20
    print(f"nuScenes converter, {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}; input 1600x900 JPEG (q90, rendered) + LIDAR_TOP .pcd.bin "
          f"({n_pts} points), output 518x294, {CAMERA}, {conv['clips']} clips; best of {a.repeat}")
    print()
    print("| row | source frames | seconds | frames/s per worker | ms/frame | peak RSS per worker (MB) |")
    print("|---|---:|---:|---:|---:|---:|")
    work = dict(conv, seconds=conv["worker_seconds"])
    for name, r in (("convert (gwdata convert nuscenes, 1 worker, whole run)", conv),
                    ("convert, worker time only (per-scene conversion)", work),
                    ("floor: decode+resize+encode+depth PNG+read .pcd.bin", floor)):
        print(f"| {name} | {r['frames']} | {r['seconds']:.2f} | {fps(r):.1f} | {1000 / fps(r):.1f} | "
              f"{r['maxrss_mb']:.0f} |")
    print()
    print(f"ratio worker / floor: {fps(floor) / fps(work):.2f}x the floor's time per frame "
          f"(whole run incl. devkit import and table load: {fps(floor) / fps(conv):.2f}x)")


if __name__ == "__main__":
    main()

"""Benchmark: `gwdata convert paralleldomain` / `realdrivesim` source frames/s per worker vs the floor.

Writes the synthetic world at native size (PD 640x480, 3 scenes of 50 frames at 10 Hz like PD-4D; RDS
2048x1024, 3 scenes of 20 frames at 2 Hz, the 2nd and 3rd byte copies of the 1st), converts each with one
worker to the default output (518 wide, 0.5 s step, 4 + 4 frames) in a fresh process, and in that same process
times the unavoidable floor on the same source frames: decode the RGBA PNG, crop/resize to the output, encode
the output JPEG, read the depth npz, resize it (nearest) and encode the depth PNG. Peak memory is that
process's peak RSS (VmHWM; ru_maxrss where /proc is absent). Prints a markdown table.

    python bench/bench_dgp.py [--out bench_out/dgp] [--pd-frames 50] [--rds-frames 20] [--pd-scenes 3]
                              [--rds-scenes 3] [--repeat 2]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)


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


def worker(source, root, out):
    """One fresh process: convert with one worker, then the floor on the same frames. Prints JSON."""
    import cv2
    import numpy as np

    from gwdata import clip as clipfmt
    from gwdata import imaging
    from gwdata.assembly import ClipOptions, select_frames
    from gwdata.convert import convert
    from gwdata.sources import get_source

    opts = ClipOptions()
    t = time.perf_counter()
    summary = convert(source, root, out, opts, {"split": None, "cameras": None}, workers=1, overwrite=True,
                      progress=False, echo=lambda *_: None)
    conv_s = time.perf_counter() - t
    cls = get_source(source)
    src = cls(root, {"split": None, "cameras": None})
    frames = []
    for task in src.list_scenes():
        scene = cls.load_scene(task, {"split": None, "cameras": None})
        for stream in scene.streams.values():
            times = [f.timestamp_us for f in stream]
            for seg in select_frames(times, opts.step_s):
                if len(seg) >= opts.n_frames:
                    frames.extend(stream[j] for j in seg)
    t = time.perf_counter()
    plan = None
    for f in frames:
        img = cv2.imdecode(np.fromfile(f.image_path, np.uint8), cv2.IMREAD_UNCHANGED)
        rgb = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
        if plan is None:
            plan = imaging.plan_output(f.K, rgb.shape[:2], width=opts.width)
        jpeg = clipfmt.encode_jpeg(imaging.resample_image(rgb, plan))
        with np.load(f.depth_path) as z:
            depth = z["data"]
        x0, y0, wc, hc = plan.crop
        d = cv2.resize(depth[y0:y0 + hc, x0:x0 + wc], plan.out_hw[::-1], interpolation=cv2.INTER_NEAREST)
        png = clipfmt.encode_depth_png(np.where(d <= opts.max_depth, d, 0))
        assert jpeg and png
    floor_s = time.perf_counter() - t
    hw = None if plan is None else list(plan.out_hw)
    print(json.dumps({"frames": summary.frames, "clips": summary.clips, "convert_s": conv_s,
                      "floor_frames": len(frames), "floor_s": floor_s, "out_hw": hw,
                      "maxrss_mb": peak_rss_mb()}))


def peak_rss_mb() -> float:
    """This process's peak RSS. Linux carries ru_maxrss across fork+exec (a child started by a big parent reports
    the parent's peak), so prefer the per-address-space VmHWM; fall back to getrusage."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(REPO, "bench_out", "dgp"))
    ap.add_argument("--pd-frames", type=int, default=50)
    ap.add_argument("--rds-frames", type=int, default=20)
    ap.add_argument("--pd-scenes", type=int, default=3)
    ap.add_argument("--rds-scenes", type=int, default=3)
    ap.add_argument("--repeat", type=int, default=2, help="runs per source; the fastest is reported")
    ap.add_argument("--worker", nargs=3, metavar=("SOURCE", "ROOT", "OUT"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        worker(*a.worker)
        return
    pd_root, rds_root = write_fixtures(a.out, a.pd_frames, a.rds_frames, a.pd_scenes, a.rds_scenes)
    rows = []
    for source, root, native in (("paralleldomain", pd_root, "640x480 RGBA PNG + npz"),
                                 ("realdrivesim", rds_root, "2048x1024 RGBA PNG + npz")):
        best = None
        for _ in range(a.repeat):
            res = subprocess.run([sys.executable, __file__, "--worker", source, root,
                                  os.path.join(a.out, f"{source}_out")], capture_output=True, text=True, check=True)
            r = json.loads(res.stdout.strip().splitlines()[-1])
            if best is None or r["convert_s"] < best["convert_s"]:
                best = r
        conv = best["frames"] / best["convert_s"]
        floor = best["floor_frames"] / best["floor_s"]
        rows.append((source, native, f"{best['out_hw'][1]}x{best['out_hw'][0]}", best["frames"], best["clips"],
                     conv, floor, conv / floor, best["maxrss_mb"]))
    print("| source | native input | output | frames | clips | convert frames/s/worker | floor frames/s | "
          "convert/floor | peak RSS/worker MB |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]} | {r[5]:.1f} | {r[6]:.1f} | {r[7]:.2f} | {r[8]:.0f} |")


if __name__ == "__main__":
    main()

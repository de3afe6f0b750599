"""Converter benchmark harness shared by bench_nuscenes.py, bench_openscene.py and bench_dgp.py.

Each round runs, in fresh Python processes started from the small parent (so that peak RSS is one worker's and
no state carries over), first the real runner (``gwdata.convert.convert``, one worker) and then the floor
(bench/floor.py) on exactly the source frames that conversion processes. Each process first runs one untimed
warm-up conversion and floor (the cold conversion gives the start-up figures), then alternating pairs
(convert, floor, floor, convert, ...) so a busy shared machine slows both alike; the figure is the per-pair
ratio of CPU time per frame, reported as the median with its range over the pairs.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


def peak_rss_mb() -> float:
    """This process's peak RSS (VmHWM: ru_maxrss survives exec and would report a big parent's peak)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True, text=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "gwdata"], cwd=REPO, capture_output=True,
                               text=True).stdout.strip()
        return out.stdout.strip() + (" + uncommitted gwdata changes" if dirty else "") if out.returncode == 0 \
            else "(not a git checkout)"
    except OSError:
        return "(git not found)"


# ---------------------------------------------------------------------------------------------- child: convert

def child_convert(source: str, root: str, source_options: dict, preload=()) -> dict:
    """One conversion with one worker. Times (CPU and wall): the whole call, the per-scene worker calls, the
    final packing; start-up is the rest (source discovery, table loading). ``preload`` modules are imported
    first and timed on their own (e.g. the source module)."""
    import cv2

    cv2.setNumThreads(1)
    t_imp = time.process_time()
    for mod in preload:
        __import__(mod)
    import_cpu = time.process_time() - t_imp
    import gwdata.convert as runner
    from gwdata.assembly import ClipOptions

    acc = {"worker": [0.0, 0.0], "pack": [0.0, 0.0]}

    def timed(name, fn):
        def wrapper(*a, **k):
            c, t = time.process_time(), time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                acc[name][0] += time.process_time() - c
                acc[name][1] += time.perf_counter() - t
        return wrapper

    orig = runner.convert_scene, runner._pack
    runner.convert_scene, runner._pack = timed("worker", orig[0]), timed("pack", orig[1])
    out = tempfile.mkdtemp(prefix=f"bench_{source}_")
    try:
        c, t = time.process_time(), time.perf_counter()
        s = runner.convert(source, root, out, ClipOptions(), dict(source_options), workers=1, progress=False,
                           echo=lambda *_: None)
        cpu, wall = time.process_time() - c, time.perf_counter() - t
        out_bytes = sum(p.stat().st_size for p in Path(out).rglob("*.tar") if "parts" not in p.parts)
    finally:
        runner.convert_scene, runner._pack = orig
        shutil.rmtree(out, ignore_errors=True)
    return {"frames": s.frames, "clips": s.clips, "cpu": cpu, "wall": wall, "worker_cpu": acc["worker"][0],
            "worker_wall": acc["worker"][1], "pack_cpu": acc["pack"][0],
            "startup_cpu": cpu - acc["worker"][0] - acc["pack"][0], "import_cpu": import_cpu,
            "shard_bytes": out_bytes, "maxrss_mb": peak_rss_mb()}


# ---------------------------------------------------------------------------------------------- child: floor

def floor_frames(source: str, root: str, source_options: dict) -> list:
    """The source frames a default conversion processes (every frame of a chain long enough for a clip), as
    floor inputs. Uses the source's own parser; nothing here is timed."""
    import numpy as np

    from bench import floor
    from gwdata import geometry, imaging
    from gwdata.assembly import ClipOptions, select_frames
    from gwdata.sources import get_source

    opts = ClipOptions()
    cls = get_source(source)
    src = cls(root, dict(source_options))
    readers = {"nuscenes": floor.nuscenes_points, "openscene": floor.pcd_points}
    jobs = []
    for task in src.list_scenes():
        scene = cls.load_scene(task, dict(source_options))
        for stream in scene.streams.values():
            for seg in select_frames([f.timestamp_us for f in stream], opts.step_s):
                if len(seg) < opts.n_frames:
                    continue
                for j in seg:
                    f = stream[j]
                    hw = tuple(f.image_hw) if f.image_hw is not None else \
                        cls.read_image(f.image_path).shape[:2]
                    # the converter's own output rule (commits before the shared 16:9 size: native aspect)
                    size = getattr(opts, "output_size", None)
                    plan = imaging.plan_output(f.K, hw, width=opts.width, size=size, native=opts.native_res)
                    if f.depth_path is not None:
                        jobs.append(floor.FloorFrame(f.image_path, hw, plan, depth_path=f.depth_path,
                                                     read_depth=_npz_depth))
                        continue
                    T_world_cam = None if f.T_world_ego is None else f.T_world_ego @ f.T_ego_cam
                    Ts = []
                    for ref in f.lidar:
                        if ref.T_world_ego is not None and T_world_cam is not None:
                            Ts.append(geometry.invert_se3(T_world_cam) @ ref.T_world_ego @ ref.T_ego_sensor)
                        else:
                            Ts.append(geometry.invert_se3(f.T_ego_cam) @ ref.T_ego_sensor)
                    jobs.append(floor.FloorFrame(f.image_path, hw, plan, point_paths=tuple(r.path for r in f.lidar),
                                                 T_cam_sensor=tuple(np.asarray(T) for T in Ts),
                                                 read_points=readers[source]))
    return jobs


def _npz_depth(path):
    import numpy as np

    with np.load(path, allow_pickle=False) as z:
        return z["data"]


def child_floor(source: str, root: str, source_options: dict) -> dict:
    import cv2

    from bench import floor
    from gwdata.assembly import ClipOptions

    cv2.setNumThreads(1)
    opts = ClipOptions()
    frames = floor_frames(source, root, source_options)
    r = floor.time_floor(frames, passes=1, min_depth=opts.min_depth, max_depth=opts.max_depth)
    return dict(r, maxrss_mb=peak_rss_mb(), out_hw=list(frames[0].plan.out_hw) if frames else None)


# ---------------------------------------------------------------------------------------------- parent

def run_child(script: str, kind: str, source: str, root: str, source_options: dict, preload=(), passes=2) -> dict:
    arg = json.dumps({"kind": kind, "source": source, "root": root, "options": source_options,
                      "preload": list(preload), "passes": passes})
    out = subprocess.run([sys.executable, script, "--child", arg], check=True, stdout=subprocess.PIPE, text=True,
                         cwd=REPO)
    return json.loads(out.stdout.strip().splitlines()[-1])


def child_pair(source: str, root: str, source_options: dict, preload=(), passes: int = 2) -> dict:
    """``passes`` conversions and floors in one process, alternating (C F F C ...): load that drifts over seconds
    hits both alike, which separate processes minutes apart cannot give on a busy machine."""
    import cv2

    from bench import floor
    from gwdata.assembly import ClipOptions

    cv2.setNumThreads(1)
    opts = ClipOptions()
    t_imp = time.process_time()
    for mod in preload:  # before floor_frames, whose source parser would import it untimed
        __import__(mod)
    import_cpu = time.process_time() - t_imp
    frames = floor_frames(source, root, source_options)
    # one untimed conversion and floor first: the cold one gives start-up and the whole-run figure, and the pairs
    # then compare steady states (the first run in a process pays ~2 ms/frame of page faults and first calls,
    # which a long conversion pays once, and which would otherwise fall on whichever side runs first)
    first = dict(child_convert(source, root, source_options), first=True, import_cpu=import_cpu)
    floor.time_floor(frames, passes=1, min_depth=opts.min_depth, max_depth=opts.max_depth)
    convs, floors = [], []
    for k in range(passes):
        for kind in (("convert", "floor") if k % 2 == 0 else ("floor", "convert")):
            if kind == "convert":
                convs.append(dict(child_convert(source, root, source_options), first=False, import_cpu=0.0))
            else:
                r = floor.time_floor(frames, passes=1, min_depth=opts.min_depth, max_depth=opts.max_depth)
                floors.append(dict(r, out_hw=list(frames[0].plan.out_hw) if frames else None))
    return {"first": first, "convert": convs, "floor": floors, "maxrss_mb": peak_rss_mb()}


def child_main(arg: str) -> None:
    a = json.loads(arg)
    if a["kind"] == "convert":
        r = child_convert(a["source"], a["root"], a["options"], a["preload"])
    elif a["kind"] == "pair":
        r = child_pair(a["source"], a["root"], a["options"], a["preload"], a.get("passes", 2))
    else:
        r = child_floor(a["source"], a["root"], a["options"])
    print(json.dumps(r))


def rounds(script: str, cases: list, repeat: int, passes: int = 2) -> dict:
    """``cases``: [(label, source, root, source_options, preload)]. Every round is one fresh process per case
    running ``passes`` alternating (convert, floor) pairs (child_pair); the pairs are the samples.
    Returns {label: {"convert": [...], "floor": [...], "first": [...]}} (one entry per pair, in step; "first":
    each process's untimed cold-start conversion)."""
    res = {c[0]: {"convert": [], "floor": [], "first": []} for c in cases}
    for k in range(repeat):
        for label, source, root, opts, preload in cases:
            r = run_child(script, "pair", source, root, opts, preload, passes)
            for c in r["convert"] + [r["first"]]:
                c["maxrss_mb"] = r["maxrss_mb"]
            res[label]["first"].append(r["first"])
            res[label]["convert"] += r["convert"]
            res[label]["floor"] += r["floor"]
            pairs = ", ".join(f"{_ms(c, 'worker_cpu'):.1f}/{_ms(f, 'cpu_seconds'):.1f}"
                              for c, f in zip(r["convert"], r["floor"]))
            print(f"round {k + 1}/{repeat} {label}: convert/floor ms per frame {pairs}", file=sys.stderr)
    return res


def _ms(r: dict, key: str) -> float:
    return 1000 * r[key] / r["frames"]


def _spread(xs) -> str:
    return f"{statistics.median(xs):.2f} ({min(xs):.2f}–{max(xs):.2f})"


def report(res: dict, notes: dict, repeat: int) -> None:
    n = len(next(iter(res.values()))["convert"]) if res else 0
    print(f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, commit {commit()}; "
          f"{repeat} fresh processes x alternating (convert, floor) pairs = {n} pairs after one untimed warm-up "
          "conversion and floor each, OpenCV and BLAS single-threaded; CPU time per source frame, median "
          "(min–max) over the pairs; start-up and the whole run from each process's cold first conversion.")
    print()
    print("| source | input → output | frames | floor CPU ms/frame | worker CPU ms/frame | worker / floor | "
          "whole run CPU ms/frame | start-up CPU s | packing CPU ms/frame | peak RSS MB |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for label, r in res.items():
        conv, flo = r["convert"], r["floor"]
        n = conv[0]["frames"]
        if any(c["frames"] != f["frames"] for c, f in zip(conv, flo)):
            print(f"(warning: {label}: the converter processed {n} frames, the floor "
                  f"{flo[0]['frames']})", file=sys.stderr)
        ratio = [_ms(c, "worker_cpu") / _ms(f, "cpu_seconds") for c, f in zip(conv, flo)]
        first = r["first"]  # each process's first conversion (cold start)
        start = [c["startup_cpu"] + c["import_cpu"] for c in first]
        hw = flo[0].get("out_hw")
        io = notes.get(label, "") + (f" → {hw[1]}×{hw[0]}" if hw else "")
        print(f"| {label} | {io} | {n} | {_spread([_ms(f, 'cpu_seconds') for f in flo])} | "
              f"{_spread([_ms(c, 'worker_cpu') for c in conv])} | **{_spread(ratio)}** | "
              f"{_spread([_ms(c, 'cpu') + 1000 * c['import_cpu'] / c['frames'] for c in first])} | "
              f"{_spread(start)} | {_spread([_ms(c, 'pack_cpu') for c in conv])} | "
              f"{max(c['maxrss_mb'] for c in conv):.0f} |")
    print()
    for label, r in res.items():
        conv, first = r["convert"], r["first"]
        if any(c["import_cpu"] > 0 for c in first):
            print(f"- {label} start-up: module import {_spread([c['import_cpu'] for c in first])} s CPU, then "
                  f"discovery and table load {_spread([c['startup_cpu'] for c in first])} s CPU.")
        print(f"- {label}: {conv[0]['clips']} clips, {conv[0]['shard_bytes'] / 1e6:.1f} MB of shards; worker wall "
              f"{_spread([1000 * c['worker_wall'] / c['frames'] for c in conv])} ms/frame.")

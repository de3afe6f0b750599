"""Sweep each converter fault's size down to the smallest one `gwdata validate` still catches (not a test).

Faults, each made at its origin on the synthetic world:
- camera clock offset (nuScenes tables: camera timestamps and their ego poses moved; 518 wide, 20 keyframes);
- camera yaw error in the calibration (nuScenes calibrated_sensor rotation turned about the ego z axis);
- float32-rounded world poses (a converter keeping world translations in float32) with the world placed at a
  sweep of map offsets (float32 steps of 0.25 m at 4e6 m down to 4 mm at 6e4 m);
- dense depth in the wrong unit / scale (ParallelDomain depth multiplied by s in the source reader);
- camera yaw error in a dense source's extrinsic (ParallelDomain T_ego_cam turned about the ego z axis).

For every size it prints which checks failed and the headline figures, and at the end the smallest size caught
per fault. Usage: python bench/bench_validate_faults.py [--out bench_out/validate_faults] [--quick]

``--alignment``: instead, the alignment sweep on sparse scenes (tests/align_scenes.py: CAM_FRONT at 518, a
6-ring LiDAR): camera time offset 5-40 ms (the camera's ego pose taken that long after the image) and CAM_FRONT
calibration yaw 0.1-2 deg, on one 40-keyframe scene (World seed 8) and on a 10-scene dataset (World seed 0, ten
14-keyframe scenes); it prints the pooled time offset and the geometry.alignment status per size. The clean
false-alarm count over 10 seeds is bench/bench_validate_align.py's.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
from pathlib import Path

import numpy as np

NS_OPTS = {"split": None, "cameras": "CAM_FRONT", "version": "v1.0-mini", "can_bus": None, "lidar_sweeps": 0}


def _failed(run):
    return sorted(k for s in run.sources for k, c in s.result.checks.items() if c.status == "fail")


def _edited(src, dst, edit):
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, copy_function=os.link)
    folder = dst / "v1.0-mini"
    names = ("sample_data", "ego_pose", "calibrated_sensor", "sensor")
    tables = {n: json.loads((folder / f"{n}.json").read_text()) for n in names}
    edit(tables)
    for n in names:
        (folder / f"{n}.json").unlink()
        (folder / f"{n}.json").write_text(json.dumps(tables[n]))
    return dst


def _front(tables):
    sensor = {r["token"]: r["channel"] for r in tables["sensor"]}
    cs = [r for r in tables["calibrated_sensor"] if sensor[r["sensor_token"]] == "CAM_FRONT"]
    toks = {r["token"] for r in cs}
    return cs, [r for r in tables["sample_data"] if r["calibrated_sensor_token"] in toks]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench_out/validate_faults")
    ap.add_argument("--quick", action="store_true", help="fewer sizes per fault")
    ap.add_argument("--alignment", action="store_true", help="the sparse-scene alignment sweep only")
    args = ap.parse_args()
    if args.alignment:
        return alignment_sweep(Path(args.out))

    from gwdata import geometry
    from gwdata.assembly import ClipOptions, StreamAssembler
    from gwdata.convert import convert
    from gwdata.sources.paralleldomain import ParallelDomainSource
    from gwdata.synth import World
    from gwdata.synth.dgp_writer import write_paralleldomain
    from gwdata.synth.nuscenes_writer import SceneSpec, write_nuscenes
    from gwdata.validate import validate

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {}

    def conv(source, raw, dst, opts, width, workers=2):
        if dst.exists():
            shutil.rmtree(dst)
        s = convert(source, str(raw), dst, ClipOptions(n_obs=2, n_fut=2, width=width), dict(opts),
                    workers=workers, progress=False, echo=lambda *a: None)
        return s

    def record(fault, size, dst, summary, extra=None):
        if summary.manifest is None:
            row = {"size": size, "failed": ["converter refused: " + "; ".join(summary.errors)[:120]]}
        else:
            run = validate(dst, workers=2, progress=False)
            src = run.sources[0]
            row = {"size": size, "failed": _failed(run)}
            if extra:
                row.update(extra(src))
        results.setdefault(fault, []).append(row)
        print(fault, json.dumps(row), flush=True)

    # ---- nuScenes at 518: camera clock offset and calibration yaw
    world = World(seed=0, duration_s=40.0)
    raw = out / "ns_raw"
    if not raw.exists():
        info = write_nuscenes(raw, world, scenes=[SceneSpec("scene-0001", 3.0, 20)], scale=0.33,
                              cameras=["CAM_FRONT"], radar=False, lidar_sweeps=0, camera_sweeps=0, workers=2)
        (out / "ns_origin.json").write_text(json.dumps(info["time_origin_us"]))
    origin = json.loads((out / "ns_origin.json").read_text())

    def align_figs(src):
        e = next(iter(src.alignment.values()))
        return {"time_ms": round(1000 * e.time_offset, 1), "time_ci_ms": [round(1000 * v, 1) for v in e.time_ci],
                "shift_px": round(e.shift[0], 2), "zoom_pct": round(100 * e.zoom, 2), "edge_score": round(e.contrast, 2)}

    for ms in ([0, 25, 10] if args.quick else [0, 40, 25, 15, 10, 5]):
        def late(tables, ms=ms):
            _, rows = _front(tables)
            poses = {r["token"]: r for r in tables["ego_pose"]}
            for r in rows:
                r["timestamp"] += ms * 1000
                p = poses[r["ego_pose_token"]]
                p["timestamp"] = r["timestamp"]
                T = world.T_world_ego((r["timestamp"] - origin) * 1e-6)
                p["translation"] = [float(x) for x in T[:3, 3]]
                p["rotation"] = [float(x) for x in geometry.matrix_to_quat_wxyz(T[:3, :3])]
        r = _edited(raw, out / "ns_late", late)
        record("camera clock offset (ms)", ms, out / "ns_late_out", conv("nuscenes", r, out / "ns_late_out",
                                                                         NS_OPTS, 518), align_figs)

    for deg in ([2.0, 0.5] if args.quick else [4.0, 2.0, 1.0, 0.5, 0.25]):
        def yaw(tables, deg=deg):
            cs, _ = _front(tables)
            for c in cs:
                R = geometry.rotation_z(np.radians(deg)) @ geometry.quat_wxyz_to_matrix(c["rotation"])
                c["rotation"] = [float(x) for x in geometry.matrix_to_quat_wxyz(R)]
        r = _edited(raw, out / "ns_yaw", yaw)
        record("lidar camera calibration yaw error (deg)", deg, out / "ns_yaw_out",
               conv("nuscenes", r, out / "ns_yaw_out", NS_OPTS, 518), align_figs)

    # ---- float32 world poses against the map offset
    orig_pose = geometry.pose_from_quat_wxyz
    for x0 in ([4e6, 2.5e5] if args.quick else [4e6, 1e6, 2.5e5, 6.25e4]):
        w = World(seed=0, duration_s=40.0, start_xy=(x0 + 412.0, 1187.0))
        r = out / f"utm_raw_{int(x0)}"
        if not r.exists():
            write_nuscenes(r, w, scenes=[SceneSpec("scene-0001", 8.0, 8)], scale=0.14, cameras=["CAM_FRONT"],
                           radar=False, lidar_sweeps=0, camera_sweeps=0, workers=2)
        geometry.pose_from_quat_wxyz = lambda q, t: orig_pose(q, np.asarray(t, np.float64).astype(np.float32)
                                                               .astype(np.float64))
        try:
            s = conv("nuscenes", r, out / "f32_out", NS_OPTS, 224, workers=1)
        finally:
            geometry.pose_from_quat_wxyz = orig_pose
        step = float(np.spacing(np.float32(x0)))
        record("float32 world poses (map offset m)", f"{x0:.3g} (float32 step {step:g} m)", out / "f32_out", s,
               lambda src: {"heading_worst_deg": round(float(np.degrees(
                   src.result.checks["geometry.chain_heading"].worst or 0)), 3),
                   "velocity_worst_share": round(src.result.checks["geometry.chain_velocity"].worst or 0, 3)})

    # ---- dense: depth scale and extrinsic yaw
    pd_raw = out / "pd_raw"
    if not pd_raw.exists():
        write_paralleldomain(str(pd_raw), world, scenes=[{"t0": 2.0, "n_frames": 40}], scale=0.35)
    pd_opts = {"split": None, "cameras": None}
    orig_depth = ParallelDomainSource.read_depth.__func__
    for scale in ([1000.0, 1.1] if args.quick else [1000.0, 1.5, 1.2, 1.1, 1.05, 1.02]):
        ParallelDomainSource.read_depth = classmethod(lambda cls, p, s=scale: orig_depth(cls, p) * s)
        try:
            s = conv("paralleldomain", pd_raw, out / "pd_scale_out", pd_opts, 224, workers=1)
        finally:
            ParallelDomainSource.read_depth = classmethod(orig_depth)
        record("dense depth scale factor", scale, out / "pd_scale_out", s,
               lambda src: {"warp_median": round(src.result.checks["geometry.warp"].worst or 0, 4)})

    orig_product = StreamAssembler._product
    for deg in ([1.0, 0.25] if args.quick else [2.0, 1.0, 0.5, 0.25, 0.1]):
        def turned(self, j, deg=deg):
            f = self.frames[j]
            if not getattr(f, "_turned", False):
                f.T_ego_cam = geometry.make_se3(geometry.rotation_z(np.radians(deg)), np.zeros(3)) @ f.T_ego_cam
                f._turned = True
            return orig_product(self, j)
        StreamAssembler._product = turned
        try:
            s = conv("paralleldomain", pd_raw, out / "pd_yaw_out", pd_opts, 224, workers=1)
        finally:
            StreamAssembler._product = orig_product
        record("dense camera extrinsic yaw error (deg)", deg, out / "pd_yaw_out", s,
               lambda src: {"warp_median": round(src.result.checks["geometry.warp"].worst or 0, 4),
                            "warp_inliers": round(src.result.checks["geometry.warp_inliers"].worst or 0, 3)})

    print("\n| fault | sizes tried | smallest caught | by |")
    print("|---|---|---|---|")
    for fault, rows in results.items():
        caught = [r for r in rows if r["failed"] and r["size"] not in (0, "0")]
        tried = ", ".join(str(r["size"]) for r in rows)
        if caught:
            last = caught[-1]
            print(f"| {fault} | {tried} | {last['size']} | {', '.join(last['failed'])} |")
        else:
            print(f"| {fault} | {tried} | none | - |")


def alignment_sweep(out: Path):
    import sys
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    from gwdata.validate import validate
    from tests.align_scenes import convert_ns, late_camera_copy, write_scenes, yawed_camera_copy

    out.mkdir(parents=True, exist_ok=True)
    sets = {"one 40-keyframe scene": (out / "raw_s8", 8, [("scene-0001", 1.0, 40)]),
            "10 scenes of 14 keyframes": (out / "raw10", 0,
                                          [(f"scene-{k + 1:04d}", 1.0 + 6.5 * k, 14) for k in range(10)])}
    table = []
    for name, (raw, seed, scenes) in sets.items():
        write_scenes(raw, seed, scenes)
        faults = [("time offset (ms)", ms, lambda r, d, ms=ms: late_camera_copy(r, d, ms * 1000))
                  for ms in (0, 5, 10, 15, 20, 25, 30, 40)]
        faults += [("calibration yaw (deg)", deg, lambda r, d, deg=deg: yawed_camera_copy(r, d, deg))
                   for deg in (0.1, 0.25, 0.5, 1.0, 2.0)]
        for fault, size, edit in faults:
            conv = convert_ns(edit(raw, out / "al_edit") if size else raw, out / "al_out")
            run = validate(conv, workers=2, progress=False)
            src = run.sources[0]
            p = src.pooled["CAM_FRONT"]
            st = src.result.checks["geometry.alignment"].status
            row = (name, fault, size, st, 1000 * p.time_offset, [1000 * v for v in p.time_ci], p.time_beats_zero,
                   p.contrast, p.time_points)
            table.append(row)
            print(f"{name} | {fault} {size}: {st}, pooled {row[4]:+.1f} ms [{row[5][0]:+.1f}, {row[5][1]:+.1f}], "
                  f"beats 0 in {row[6]:.0%}, edge score {row[7]:.2f}, {row[8]} edge points", flush=True)
    print("\n| data | fault | smallest caught (fail) | sizes tried |")
    print("|---|---|---|---|")
    for name in sets:
        for fault in ("time offset (ms)", "calibration yaw (deg)"):
            rows = [r for r in table if r[0] == name and r[1] == fault and r[2]]
            caught = [r[2] for r in rows if r[3] == "fail"]
            print(f"| {name} | {fault} | {min(caught) if caught else 'none'} | "
                  + ", ".join(f"{r[2]}: {r[3]}" for r in rows) + " |")


if __name__ == "__main__":
    main()

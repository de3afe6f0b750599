"""Benchmark: score-target cost with the drivable-area map (DAC from polygons) against without (DAC := 1).

Writes a short synthetic OpenScene log with its nuPlan map, converts it with ``--maps`` at 112x56, and times
``gwmodel.score_targets.score_targets`` on batches of its clips with R noisy copies of the expert trajectory as
proposals: the same batch with its maps and with them removed, interleaved, best of ``--repeat`` rounds. Also
times reading the map for the log (``gwdata.sources.nuplan_maps.load_drivable``).

    python bench/bench_dac.py [--out bench_out/dac] [--batch 4] [--proposals 64] [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="bench_out/dac")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--proposals", type=int, default=64)
    ap.add_argument("--repeat", type=int, default=5)
    a = ap.parse_args()

    import gwdata
    from gwdata.assembly import ClipOptions
    from gwdata.convert import convert
    from gwdata.mix import collate
    from gwdata.sources import nuplan_maps
    from gwdata.synth import World
    from gwdata.synth.openscene_writer import LogSpec, write_openscene
    from gwmodel import score_targets as st

    shutil.rmtree(a.out, ignore_errors=True)
    raw, out = os.path.join(a.out, "raw"), os.path.join(a.out, "converted")
    world = World(seed=0, duration_s=40.0)
    write_openscene(raw, world, [LogSpec("2021.05.12.22.00.38_veh-35_01008_01518", t0=2.0, n_frames=20)],
                    scale=0.08, render_cameras=("CAM_F0",))
    maps = os.path.join(raw, "maps")
    convert("openscene", raw, out, ClipOptions(size=(112, 56)), {"split": None, "cameras": None, "maps": maps},
            workers=1, progress=False, echo=lambda *x, **k: None)
    ds = gwdata.open_dataset(out)
    batch = collate([ds[i] for i in range(a.batch)])
    traj = np.nan_to_num(st._np(batch["trajectory"]).astype(np.float64))
    rng = np.random.default_rng(0)
    props = traj[:, None] + rng.normal(size=(a.batch, a.proposals, 8, 3)) * [1.0, 1.0, 0.05]
    without = dict(batch, map=[None] * a.batch)
    best = {"map": np.inf, "no map": np.inf}
    for _ in range(a.repeat):
        for name, b in (("no map", without), ("map", batch)):
            t = time.perf_counter()
            st.score_targets(props, b)
            best[name] = min(best[name], time.perf_counter() - t)
    gpkg = nuplan_maps.NuplanMaps(maps).gpkg("us-nv-las-vegas-strip")
    xy = np.array([world.T_world_ego(2.0 + 0.5 * k)[:2, 3] for k in range(20)])
    t = time.perf_counter()
    area = nuplan_maps.load_drivable(gpkg, nuplan_maps.route_box(xy))
    load_s = time.perf_counter() - t
    verts = [len(m["vertices"]) for m in batch["map"]]
    print(f"score targets, B={a.batch} x R={a.proposals}, {min(verts)}-{max(verts)} map vertices per clip: "
          f"{best['no map'] * 1e3:.1f} ms without maps, {best['map'] * 1e3:.1f} ms with "
          f"(x{best['map'] / best['no map']:.1f}); map of the log ({len(area)} polygons) read in {load_s * 1e3:.0f} ms")


if __name__ == "__main__":
    main()

#!/usr/bin/env python
"""Benchmark: does `gwdata train` learn? The three stages on synthetic training scenes, measured by `gwdata
evaluate` on differently seeded held-out scenes beside the trivial baselines.

Everything goes through the public commands, as a user would run them:

1. ``gwdata synth`` writes the synthetic world's OpenScene and nuScenes layouts twice: training scenes from world
   seed ``--train-seed`` (0) and held-out scenes from seed ``--heldout-seed`` (1): another road, other agents, no
   held-out frame in any training clip;
2. ``gwdata convert`` (the real converters) at ``--size``; ``gwdata mix`` 1:1 for stage 1;
3. ``gwdata train`` at the tiny config: stage 1 on the OpenScene + nuScenes mix, 2-world and 2-plan from it on
   OpenScene (2-plan on CAM_F0 clips with a trajectory), stage 3 from both;
4. ``gwdata evaluate`` of every stage's final checkpoint on the held-out mix (planning stages on held-out
   OpenScene CAM_F0).

On top of `gwdata evaluate`'s baselines (scene-blind row-median depth, static camera, constant velocity) this
script adds the **constant-motion camera**: each frame repeats the true relative motion of the frame before it (the
first motion is unknown: identity), measured with the same RPE code.

Each phase leaves a record in ``OUT/.done/``; a rerun skips finished phases, and a training run that was stopped
continues with ``--resume``. The learning curves (``OUT/curves_*.png``) plot the plain training errors that
metrics.jsonl logs per step (``depth_l1``, ``traj_l1``, ``future_depth_l1``, metres; running median of 9 steps)
with the baselines' same plain error on the held-out scenes as horizontal lines, and the held-out evaluation of the
final checkpoint. ``OUT/results.md`` holds the tables and each target's status; ``OUT/results.json`` the numbers.

    python bench/bench_learn.py --out bench_out/learn            # the full benchmark
    python bench/bench_learn.py --out bench_out/learn_q --quick  # a few minutes: plumbing, not learning
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

SOURCES = ("openscene", "nuscenes")
# (steps per stage, training scenes per source, held-out scenes per source)
PROFILES = {
    "full": dict(steps={"1": 100, "2-world": 40, "2-plan": 200, "3": 16}, scenes=3, heldout=2),
    "quick": dict(steps={"1": 24, "2-world": 12, "2-plan": 16, "3": 6}, scenes=1, heldout=1),
}
STAGE_RUN = {"1": "stage1", "2-world": "stage2-world", "2-plan": "stage2-plan", "3": "stage3"}


def gw(args: list, log: Path) -> None:
    """Run one gwdata command (as the console script would), its output into ``log``; raise on failure."""
    log.parent.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "gwdata.commands", *map(str, args)]
    with open(log, "w") as f:
        f.write("$ gwdata " + " ".join(map(str, args)) + "\n")
        f.flush()
        code = subprocess.call(cmd, stdout=f, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    if code != 0:
        raise SystemExit(f"failed (exit {code}): gwdata {' '.join(map(str, args))}\n  see {log}")


def phase(out: Path, name: str, fn) -> None:
    """Run ``fn`` once: a finished phase has OUT/.done/<name>.json."""
    done = out / ".done" / f"{name}.json"
    if done.exists():
        print(f"[{name}] done already")
        return
    t0 = time.monotonic()
    print(f"[{name}] ...", flush=True)
    fn()
    done.parent.mkdir(parents=True, exist_ok=True)
    done.write_text(json.dumps({"seconds": round(time.monotonic() - t0, 1)}))
    print(f"[{name}] {time.monotonic() - t0:.0f} s", flush=True)


def train_args(args, stage: str, data, run: Path, init=(), cameras=None, sets=()) -> list:
    steps = args.steps[stage]
    lr = args.lr_stage3 if stage == "3" else args.lr
    a = ["train", "--config", "tiny", "--stage", stage, "--data", data, "--out", run, "--steps", steps,
         "--lr", lr, "--set", f"optim.warmup_steps={args.warmup}", "--workers", 0, "--seed", 0, "--no-progress",
         "--ckpt-every", max(1, steps // 4)]
    for p in init:
        a += ["--init", p]
    if cameras:
        a += ["--cameras", cameras]
    for x in sets:
        a += ["--set", x]
    if (run / "run.json").exists():
        a.append("--resume")
    return a


# ----------------------------------------------------------------------------------------------------------------
# the baselines' plain errors on held-out clips (the horizontal lines of the curves) and the constant-motion camera


def heldout_references(heldout: dict) -> dict:
    """Plain errors (metres) of the baselines on the held-out clips, as the trainer logs them for the model:
    depth_l1 / future_depth_l1 of the scene-blind row-median map (per source, from the held-out ground truth),
    traj_l1 (mean |x|, |y| error) of the constant-velocity plan; and the camera RPE of the static and the
    constant-motion camera over the 8 frames stage 1 sees."""
    import numpy as np

    from gwdata import open_dataset
    from gwmodel.evaluate.baselines import RowMedianDepth, static_camera
    from gwmodel.evaluate.planning import constant_velocity_plan
    from gwmodel.evaluate.pose import PosePool

    sums = {"depth_l1": [0.0, 0], "future_depth_l1": [0.0, 0], "traj_l1": [0.0, 0]}
    pose = PosePool()
    for name, path in heldout.items():
        ds = open_dataset(path)
        clips = [ds[i] for i in range(len(ds))]
        rows = RowMedianDepth()
        for c in clips:
            rows.add(name, c["depth"])
        ref = rows.maps()[name]
        for c in clips:
            d = np.asarray(c["depth"], np.float64)
            n_obs = int(c["meta"]["n_obs"])
            for key, frames in (("depth_l1", d[:n_obs]), ("future_depth_l1", d[n_obs:])):
                ok = np.isfinite(frames) & (frames > 0)
                sums[key][0] += float(np.abs(np.broadcast_to(ref, frames.shape) - frames)[ok].sum())
                sums[key][1] += int(ok.sum())
            rel = np.asarray(c["rel_pose"], np.float64)
            pose.add("static_camera", static_camera(len(rel)), rel)
            cm = static_camera(len(rel))
            cm[2:] = rel[1:-1]
            pose.add("constant_motion", cm, rel)
            traj = np.asarray(c["trajectory"], np.float64)
            if np.isfinite(traj).all():
                cv = constant_velocity_plan(np.asarray(c["ego_status"], np.float64)[None],
                                            np.asarray(c["ego_status_valid"])[None])[0]
                sums["traj_l1"][0] += float(np.abs(cv[:, :2] - traj[:, :2]).mean())
                sums["traj_l1"][1] += 1
    out = {k: (s / n if n else None) for k, (s, n) in sums.items()}
    out["pose"] = pose.result()
    return out


def assembly_losses(world_run: Path, plan_run: Path, batches: int = 8) -> dict:
    """Stage 3's losses at its first step under both assemblies (train.stage3_backbone "plan" / "world"),
    beside where the stage-2 runs ended (the 2-world and 2-plan models), all on the same first ``batches`` batches
    of stage 3's data (no step taken, eval mode, no gradient): every loss term and the plain errors (traj_l1:
    the best final proposal's L1 in metres, comparable across planners with and without the future stage, whose
    stage-summed traj term is not)."""
    import torch

    import gwmodel
    from gwdata.mix import MixDataset
    from gwmodel.losses import compute_losses
    from gwmodel.score_targets import score_targets
    from gwmodel.train import checkpoint as ckpt
    from gwmodel.train.initialise import load_stage3

    world, cfg = ckpt.load_model_from(world_run)
    plan, _ = ckpt.load_model_from(plan_run)
    models = {"2-world (end)": (world, "2-world"), "2-plan (end)": (plan, "2-plan")}
    for side in ("plan", "world"):
        m = gwmodel.build_model(cfg)
        load_stage3(m, world_run, plan_run, side)
        models[f"stage 3, backbone from {side}"] = (m, "3")
    # stage 3 filters its data as 2-plan does (OpenScene CAM_F0 clips with a trajectory): the 2-plan run's mix
    ds = MixDataset(plan_run / "data" / "train.mix.json", batch_size=2)
    out = {}
    for name, (m, stage) in models.items():
        m.eval()
        acc = {}
        for i in range(min(batches, len(ds))):
            b = ds.batch_at(i)
            with torch.no_grad():
                o = m(b, stage)
                t = None
                if "trajectory" in o:
                    t = torch.as_tensor(score_targets(o["trajectory"].cpu(), b)["score"], dtype=torch.float32)
                res = compute_losses(o, b, cfg, stage, score_targets=t)
            for k, v in list(res.terms.items()) + list(res.errors.items()):
                acc.setdefault(k, []).append(float(v))
        out[name] = {k: sum(v) / len(v) for k, v in acc.items()}
    return out


def assembly_gap(losses: dict, side: str) -> float:
    """How far above where the stage-2 runs ended stage 3 starts with ``side``'s backbone: the relative excess of
    its wm loss over 2-world's plus that of its planning (traj_l1 + score loss) over 2-plan's (a start below the
    end is no gap)."""
    v = losses[f"stage 3, backbone from {side}"]
    wm_end = losses["2-world (end)"]["wm"]
    plan_end = losses["2-plan (end)"]["traj_l1"] + losses["2-plan (end)"]["score"]
    return max(0.0, v["wm"] / wm_end - 1) + max(0.0, (v["traj_l1"] + v["score"]) / plan_end - 1)


def closer_assembly(losses: dict) -> str:
    """"plan" or "world": the assembly with the smaller :func:`assembly_gap` (ties: "plan", the default)."""
    return min(("plan", "world"), key=lambda side: assembly_gap(losses, side))


# ----------------------------------------------------------------------------------------------------------------
# tables and curves


def _get(d, *path):
    for p in path:
        if not isinstance(d, dict) or p not in d:
            return None
        d = d[p]
    return d


def results(out: Path) -> dict:
    ev = {st: json.loads((out / "eval" / st / "metrics.json").read_text()) for st in STAGE_RUN
          if (out / "eval" / st / "metrics.json").exists()}
    refs = json.loads((out / "references.json").read_text())
    r = {"eval": ev, "references": refs}
    s1 = _get(ev, "1", "all")
    s2w, s2p, s3 = _get(ev, "2-world", "all"), _get(ev, "2-plan", "all"), _get(ev, "3", "all")
    # stage 3 is evaluated on held-out OpenScene (the planner's data): compare 2-world on the same source
    s2w_os = _get(ev, "2-world", "sources", "openscene")
    vd = lambda s, m: _get(s, "video_depth", m, "scale", "abs_rel")  # noqa: E731
    fd = lambda s, m, h: _get(s, "future_depth", m, h, "abs_rel")  # noqa: E731
    pl = lambda s, m, k: _get(s, "planning", m, k)  # noqa: E731
    ps = lambda s, m, k: _get(s, "pose", m, k)  # noqa: E731
    rows = [
        # (target, required, model, reference, reference name)
        ("stage 1 video depth Abs Rel (scale-aligned)", True, vd(s1, "model"), vd(s1, "scene_blind_rows"),
         "scene-blind row median"),
        ("2-plan planning L2 avg (m)", True, pl(s2p, "model", "l2_avg"), pl(s2p, "constant_velocity", "l2_avg"),
         "constant velocity"),
        ("2-world future depth Abs Rel at 0.5 s (metric)", True, fd(s2w, "model", "0.5s"),
         fd(s2w, "scene_blind_rows", "0.5s"), "scene-blind row median"),
        ("stage 1 camera RPE trans (m)", False, ps(s1, "model", "rpe_trans"),
         _get(refs, "pose", "constant_motion", "rpe_trans"), "constant motion"),
        ("stage 1 camera RPE trans (m)", False, ps(s1, "model", "rpe_trans"),
         ps(s1, "static_camera", "rpe_trans"), "static camera"),
        ("stage 1 camera RPE rot (deg)", False, ps(s1, "model", "rpe_rot_deg"),
         _get(refs, "pose", "constant_motion", "rpe_rot_deg"), "constant motion"),
        ("2-plan planning L2 at 4 s (m)", False, pl(s2p, "model", "l2_4s"), pl(s2p, "constant_velocity", "l2_4s"),
         "constant velocity"),
        ("2-world future depth Abs Rel at 2 s (metric)", False, fd(s2w, "model", "2s"),
         fd(s2w, "scene_blind_rows", "2s"), "scene-blind row median"),
        ("stage 3 planning L2 avg (m)", False, pl(s3, "model", "l2_avg"), pl(s2p, "model", "l2_avg"),
         "2-plan (within 5 %)"),
        ("stage 3 future depth Abs Rel at 0.5 s (held-out OpenScene)", False, fd(s3, "model", "0.5s"),
         fd(s2w_os, "model", "0.5s"), "2-world (within 5 %)"),
    ]
    table = []
    for name, req, m, ref, rname in rows:
        if m is None or ref is None:
            status = "not measured"
        elif "within 5 %" in rname:
            status = "met" if m <= 1.05 * ref else "not met"
        else:
            status = "met" if m < ref else "not met"
        table.append({"target": name, "required": req, "model": m, "reference": ref, "reference_name": rname,
                      "status": status})
    r["targets"] = table
    return r


def _fmt(v):
    return "n/a" if v is None else f"{v:.4g}"


def results_md(r: dict, args, wall: dict) -> str:
    lines = [f"profile {args.profile}, size {args.size}, lr {args.lr:g} (stage 3 {args.lr_stage3:g}), warmup "
             f"{args.warmup}; steps {args.steps}", "",
             "| target | required | model | reference | | status |", "|---|---|---|---|---|---|"]
    for t in r["targets"]:
        lines.append(f"| {t['target']} | {'yes' if t['required'] else 'reported'} | {_fmt(t['model'])} | "
                     f"{_fmt(t['reference'])} | {t['reference_name']} | {t['status']} |")
    lines += ["", "phase wall times (s): " + ", ".join(f"{k} {v}" for k, v in wall.items())]
    return "\n".join(lines) + "\n"


def _metrics(run: Path) -> list:
    p = run / "metrics.jsonl"
    return [json.loads(x) for x in p.read_text().splitlines() if x.strip()] if p.exists() else []


def plot_curves(out: Path, refs: dict, r: dict) -> list:
    """One PNG per plain error: the training runs' logged error against step (running median of 9) and the
    baselines' held-out error as horizontal lines. The x axis is the pipeline's: both stage-2 runs start where
    stage 1 ended, stage 3 where the longer stage-2 run ended."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    made = []
    n = {st: len(_metrics(out / "runs" / STAGE_RUN[st])) for st in STAGE_RUN}
    offset = {"1": 0, "2-world": n["1"], "2-plan": n["1"], "3": n["1"] + max(n["2-world"], n["2-plan"])}
    panels = (("depth_l1", "video depth L1 (m), observed frames", ("1", "2-world", "2-plan", "3"),
               "scene-blind row median (held-out)"),
              ("traj_l1", "trajectory L1 of the best proposal (m)", ("2-plan", "3"), "constant velocity (held-out)"),
              ("future_depth_l1", "future depth L1 (m), 0.5-2 s", ("2-world", "3"), "scene-blind row median (held-out)"))
    for key, title, stages, ref_name in panels:
        fig, ax = plt.subplots(figsize=(7, 4))
        for st in stages:
            rows = [x for x in _metrics(out / "runs" / STAGE_RUN[st]) if isinstance(x.get(key), (int, float))]
            if not rows:
                continue
            steps = np.array([x["step"] + offset[st] for x in rows])
            vals = np.array([x[key] for x in rows])
            k = 9
            med = np.array([np.median(vals[max(0, i - k + 1):i + 1]) for i in range(len(vals))])
            color = {"1": "C0", "2-world": "C1", "2-plan": "C2", "3": "C3"}[st]
            ax.plot(steps, vals, alpha=0.25, lw=0.8, color=color)
            ax.plot(steps, med, lw=1.8, label=f"stage {st} (training batches, median of {k})", color=color)
        if refs.get(key) is not None:
            ax.axhline(refs[key], color="k", ls="--", lw=1.2, label=ref_name)
        ax.set_xlabel("step (stage 2 runs start at stage 1's end, stage 3 at theirs)")
        ax.set_ylabel("metres")
        ax.set_title(title)
        ax.set_yscale("log")
        ax.legend(fontsize=7)
        fig.tight_layout()
        p = out / f"curves_{key}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        made.append(p)
    return made


# ----------------------------------------------------------------------------------------------------------------


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="bench_out/learn", type=Path)
    ap.add_argument("--quick", action="store_true", help="few steps and one scene per source (plumbing only)")
    ap.add_argument("--size", default="112x56", help="converted clip size (multiples of 14)")
    ap.add_argument("--scale", default=0.125, type=float, help="native camera scale of the synthetic world")
    ap.add_argument("--lr", default=1e-3, type=float, help="peak learning rate of stages 1 and 2")
    ap.add_argument("--lr-stage3", default=1e-4, type=float)
    ap.add_argument("--warmup", default=10, type=int, help="warm-up steps of every stage")
    ap.add_argument("--train-seed", default=0, type=int)
    ap.add_argument("--heldout-seed", default=1, type=int)
    ap.add_argument("--workers", default=2, type=int, help="conversion workers")
    ap.add_argument("--steps", default="", help="override steps per stage, e.g. 1=200,2-plan=120")
    args = ap.parse_args()
    args.profile = "quick" if args.quick else "full"
    prof = PROFILES[args.profile]
    args.steps = dict(prof["steps"], **{k: int(v) for k, v in (x.split("=") for x in args.steps.split(",") if x)})
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    logs = out / "logs"
    data = {}
    for split, seed, scenes in (("train", args.train_seed, prof["scenes"]), ("heldout", args.heldout_seed,
                                                                           prof["heldout"])):
        for s in SOURCES:
            raw, conv = out / "raw" / split / s, out / "data" / split / s
            data[(split, s)] = conv
            phase(out, f"synth-{split}-{s}", lambda raw=raw, s=s, seed=seed, scenes=scenes: gw(
                ["synth", s, "--out", raw, "--scenes", scenes, "--seed", seed, "--scale", args.scale],
                logs / f"synth-{split}-{s}.log"))
            phase(out, f"convert-{split}-{s}", lambda raw=raw, conv=conv, s=s, split=split: gw(
                ["convert", s, "--root", raw, "--out", conv, "--size", args.size, "--workers", args.workers,
                 "--no-progress"], logs / f"convert-{split}-{s}.log"))
    mixes = {split: out / "manifests" / f"{split}.mix.json" for split in ("train", "heldout")}
    for split, mix in mixes.items():
        phase(out, f"mix-{split}", lambda split=split, mix=mix: gw(
            ["mix", "--ratio", "1:1", *(data[(split, s)] for s in SOURCES), "--out", mix], logs / f"mix-{split}.log"))
    runs = {st: out / "runs" / name for st, name in STAGE_RUN.items()}
    os_train = data[("train", "openscene")]
    plan = dict(
        [("1", (mixes["train"], (), None)), ("2-world", (os_train, (runs["1"],), None)),
         ("2-plan", (os_train, (runs["1"],), "CAM_F0")), ("3", (os_train, (runs["2-world"], runs["2-plan"]), "CAM_F0"))])
    for st, (d, init, cams) in plan.items():
        if st == "3":
            phase(out, "assembly", lambda: (out / "assembly.json").write_text(json.dumps(
                assembly_losses(runs["2-world"], runs["2-plan"]), indent=1)))
        sets = ()
        if st == "3":
            sets = (f"train.stage3_backbone={closer_assembly(json.loads((out / 'assembly.json').read_text()))}",)
        phase(out, f"train-{st}", lambda st=st, d=d, init=init, cams=cams, sets=sets: gw(
            train_args(args, st, d, runs[st], init, cams, sets), logs / f"train-{st}.log"))
        # held-out evaluation of the stage's final checkpoint (planning stages on the planner's camera)
        ev_data = data[("heldout", "openscene")] if st in ("2-plan", "3") else mixes["heldout"]
        phase(out, f"evaluate-{st}", lambda st=st, ev_data=ev_data: gw(
            ["evaluate", "--checkpoint", runs[st], "--data", ev_data, "--out", out / "eval" / st, "--no-progress"],
            logs / f"evaluate-{st}.log"))
    phase(out, "references", lambda: (out / "references.json").write_text(json.dumps(
        heldout_references({s: data[("heldout", s)] for s in SOURCES}), indent=1)))
    from gwmodel.train.spikes import run_spikes

    r = results(out)
    r["spikes"] = {st: run_spikes(runs[st], args.warmup) for st in STAGE_RUN}
    wall = {p.stem: json.loads(p.read_text())["seconds"] for p in sorted((out / ".done").glob("*.json"))}
    r["wall_s"] = wall
    r["assembly"] = json.loads((out / "assembly.json").read_text())
    r["assembly_chosen"] = closer_assembly(r["assembly"])
    (out / "results.json").write_text(json.dumps(r, indent=1))
    md = results_md(r, args, wall)
    md += "spikes (step, loss, median before) per stage: " + json.dumps(r["spikes"]) + "\n\n"
    md += "stage 3 at its first step (mean loss terms over its first 8 batches, no step taken):\n\n"
    terms = ("wm", "traj", "traj_l1", "score", "depth", "points", "camera", "future_depth_l1", "depth_l1")
    md += "| model | " + " | ".join(terms) + " |\n|---|" + "---|" * len(terms) + "\n"
    for name, v in r["assembly"].items():
        md += f"| {name} | " + " | ".join(_fmt(v.get(t)) for t in terms) + " |\n"
    md += (f"\ngap (relative excess over the stage-2 ends): plan {assembly_gap(r['assembly'], 'plan'):.3f}, world "
           f"{assembly_gap(r['assembly'], 'world'):.3f}; stage 3 trained with train.stage3_backbone="
           f"{r['assembly_chosen']}\n")
    (out / "results.md").write_text(md)
    for p in plot_curves(out, r["references"], r):
        print(f"wrote {p}")
    print(md)


if __name__ == "__main__":
    main()

"""``gwdata demo``: the whole product end to end on the synthetic world, as a sequence of public commands.

Each step is an ordinary ``gwdata ...`` command line, printed before it runs, so that a user can copy any step and
run it on their own data. Steps run as child processes of this interpreter (``python -m gwdata.commands``), exactly
as the console script would run them. A finished step leaves a record in ``DIR/.demo/``; a rerun skips it, and an
interrupted conversion or training resumes through the commands' own resume support.
"""

from __future__ import annotations

import json
import os
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import click

from ..atomic import write_json_atomic
from ..errors import GwdataError

# openscene first: the 10:10:1:1 recipe is OpenScene : nuScenes : ParallelDomain : RealDriveSim
SOURCES = ("openscene", "nuscenes", "paralleldomain", "realdrivesim")


@dataclass(frozen=True)
class Profile:
    """How big the demo is. ``size`` is the converted clip size; real data is converted at 518 wide. Stages 1
    and 2 train at ``lr`` after ``warmup_steps`` of linear warm-up (the tiny preset's optimiser: a fresh AdamW's
    first steps move every weight by about the rate, and the depth/point heads' exp activations turn a 2-step
    warm-up to 2e-3 into loss spikes; docs/training.md); stage 2 at ``lr_stage2`` (None: ``lr``); stage 3
    fine-tunes at ``lr_stage3``, lower as in the paper (higher rates undo the stage-2 planner in a few steps)."""
    size: str
    scenes: int
    synth_scale: float
    steps: dict = field(default_factory=dict)
    # per-source raw scale where the default would leave the native frames smaller than ``size``: ParallelDomain's
    # 640 x 480 rig at 0.25 is 160 x 120, which the converter would upscale to 224 x 126; its depth resampling then
    # falls back to the nearest native pixel on steep ground, a +-2-4 % staircase the warp check counts as
    # outliers (inlier share 0.78-0.83, a warning on clean data). Native frames at least as large as the output,
    # as real data always are, keep it at 0.9+ (docs/validation.md)
    source_scale: dict = field(default_factory=dict)
    lr: float = 1e-3
    lr_stage2: Optional[float] = None
    lr_stage3: float = 1e-4
    warmup_steps: int = 10


FULL = Profile(size="224x126", scenes=2, synth_scale=0.25,
               steps={"1": 30, "2-world": 40, "2-plan": 30, "3": 16}, source_scale={"paralleldomain": 0.5})
# measured at these clips (docs/training.md): with 10 warm-up steps stage 1's first full-rate step (11 of 24) threw
# its depth into a blow-up; with 5, stage 2's fresh optimiser at 1e-3 did (step 7), and at 5e-4 it does not
QUICK = Profile(size="112x56", scenes=1, synth_scale=0.125,
                steps={"1": 24, "2-world": 16, "2-plan": 16, "3": 8}, warmup_steps=5, lr_stage2=5e-4,
                source_scale={"paralleldomain": 0.1875})


@dataclass
class Step:
    name: str
    args: list
    what: str
    run_dir: Path = None  # a training run folder: a rerun after an interruption continues it with --resume

    def argv(self) -> list:
        """The arguments to run now: a started training run is continued, never refused or restarted."""
        if self.run_dir is not None and (Path(self.run_dir) / "run.json").exists():
            return [*self.args, "--resume"]
        return list(self.args)

    @property
    def command(self) -> str:
        return "gwdata " + " ".join(shlex.quote(str(a)) for a in self.argv())


def plan_steps(out: Path, profile: Profile, workers: int) -> list:
    """The demo as an ordered list of public command lines (paths under ``out``)."""
    raw, data, runs = out / "raw", out / "data", out / "runs"
    mix = out / "manifests" / "demo.mix.json"
    steps = []
    for s in SOURCES:
        steps.append(Step(f"synth-{s}", ["synth", s, "--out", raw / s, "--scenes", profile.scenes,
                                         "--scale", profile.source_scale.get(s, profile.synth_scale)],
                          f"write the synthetic world in {s}'s native layout"))
    for s in SOURCES:
        # OpenScene with the synthetic nuPlan map written beside its logs: DAC in score targets and evaluation
        maps = ["--maps", raw / s / "maps"] if s == "openscene" else []
        steps.append(Step(f"convert-{s}", ["convert", s, "--root", raw / s, "--out", data / s, "--size", profile.size,
                                           *maps, "--workers", workers, "--no-progress"],
                          f"convert {s} with the real converter" + (" and its drivable-area map" if maps else "")))
    steps.append(Step("mix", ["mix", "--ratio", "10:10:1:1", *(data / s for s in SOURCES), "--out", mix],
                      "mix the four datasets 10:10:1:1"))
    steps.append(Step("validate", ["validate", mix, "--report", out / "validate", "--workers", workers],
                      "validate the converted geometry"))
    train = ["train", "--config", "tiny", "--workers", 0, "--seed", 0]
    warm = ["--set", f"optim.warmup_steps={profile.warmup_steps}"]
    fast = ["--lr", profile.lr, *warm]
    fast2 = ["--lr", profile.lr if profile.lr_stage2 is None else profile.lr_stage2, *warm]
    stage_runs = {"1": runs / "stage1", "2-world": runs / "stage2-world", "2-plan": runs / "stage2-plan",
                  "3": runs / "stage3"}
    steps.append(Step("train-1", [*train, "--stage", "1", "--data", mix, "--out", stage_runs["1"],
                                  "--steps", profile.steps["1"], *fast], "stage 1: 4-D reconstruction on the mix",
                      stage_runs["1"]))
    steps.append(Step("train-2-world", [*train, "--stage", "2-world", "--data", data / "openscene",
                                        "--init", stage_runs["1"], "--out", stage_runs["2-world"],
                                        "--steps", profile.steps["2-world"], *fast2],
                      "stage 2: the geometry world model on OpenScene", stage_runs["2-world"]))
    steps.append(Step("train-2-plan", [*train, "--stage", "2-plan", "--data", data / "openscene", "--cameras",
                                       "CAM_F0", "--init", stage_runs["1"], "--out", stage_runs["2-plan"],
                                       "--steps", profile.steps["2-plan"], *fast2],
                      "stage 2: GeoAD, the present-geometry planner, on OpenScene clips with trajectories",
                      stage_runs["2-plan"]))
    steps.append(Step("train-3", [*train, "--stage", "3", "--data", data / "openscene", "--cameras", "CAM_F0",
                                  "--init", stage_runs["2-world"], "--init", stage_runs["2-plan"],
                                  "--out", stage_runs["3"], "--steps", profile.steps["3"], "--lr", profile.lr_stage3,
                                  "--set", f"optim.warmup_steps={profile.warmup_steps}"],
                      "stage 3: GeoWorldAD, joining the world model and the planner", stage_runs["3"]))
    steps.append(Step("evaluate", ["evaluate", "--checkpoint", stage_runs["3"], "--data", mix,
                                   "--out", out / "eval"], "evaluate depth, pose and planning beside baselines"))
    for st in steps:
        st.args = [str(a) for a in st.args]
    return steps


def _record(out: Path, step: Step) -> Path:
    return out / ".demo" / f"{step.name}.json"


def _is_done(out: Path, step: Step) -> bool:
    try:
        return json.loads(_record(out, step).read_text()).get("args") == step.args
    except (OSError, ValueError):
        return False


def _error_line(log_text: str) -> str:
    lines = [ln.strip() for ln in log_text.splitlines() if ln.strip()]
    for marker in ("error:", "FAIL"):  # a command's own one-line error, else validate's failed checks
        hits = [ln for ln in lines if ln.startswith(marker)]
        if hits:
            return hits[-1] if marker == "error:" else "; ".join(hits[:3])
    return lines[-1] if lines else "(no output)"


def run_step(out: Path, step: Step, echo=click.echo) -> float:
    """Run one step as a child process, streaming its output and keeping it in ``DIR/logs/<step>.log``."""
    log_path = out / "logs" / f"{step.name}.log"
    log_path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(log_path, "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "gwdata.commands", *step.argv()], stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True, env=env)
        try:
            for line in proc.stdout:
                log.write(line)
                echo("    " + line.rstrip("\n"))
            code = proc.wait()
        except KeyboardInterrupt:
            proc.terminate()
            proc.wait()
            raise
    if code != 0:
        raise GwdataError(f"step {step.name} failed (exit {code}): {_error_line(log_path.read_text())}\n"
                          f"  reproduce with: {step.command}\n  full output: {log_path}")
    seconds = time.monotonic() - t0
    write_json_atomic(_record(out, step), {"args": step.args, "seconds": round(seconds, 1)})
    return seconds


# ------------------------------------------------------------------------------------------------ summary


def quarter_medians(values: list) -> tuple:
    """(median of the first quarter, median of the last quarter) of a logged series: single training batches
    differ too much (sources, sparse vs dense depth) for the first and last step alone to show a trend."""
    import numpy as np

    k = max(1, len(values) // 4)
    return float(np.median(values[:k])), float(np.median(values[-k:]))


def _stage_losses(run: Path) -> dict:
    rows = []
    try:
        for line in (run / "metrics.jsonl").read_text().splitlines():
            if line.strip():
                rows.append(json.loads(line))
    except (OSError, ValueError):
        return {}
    if not rows:
        return {}
    out = {"steps": rows[-1].get("step")}
    for key in ("loss", "depth_l1", "future_depth_l1", "traj_l1"):
        vals = [r[key] for r in rows if isinstance(r.get(key), (int, float))]
        if vals:
            out[key] = quarter_medians(vals)
    return out


def summary_lines(out: Path, profile: Profile) -> list:
    lines = ["", "== gwdata demo: summary =="]
    lines.append(f"clips converted at {profile.size} so that the tiny model trains on 2 CPU cores "
                 "(real data is converted at 518 wide: 518x294)")
    for s in SOURCES:
        try:
            m = json.loads((out / "data" / s / "manifest.json").read_text())
            lines.append(f"  {s:15s} {m['totals']['clips']:5d} clips in {m['totals']['scenes']} scenes")
        except (OSError, ValueError, KeyError):
            lines.append(f"  {s:15s} (no manifest)")
    try:
        v = json.loads((out / "validate" / "summary.json").read_text())
        lines.append(f"validation: {v['status']} (report: {out / 'validate' / 'report.html'})")
    except (OSError, ValueError, KeyError):
        lines.append("validation: no summary found")
    lines.append("training (median of the first -> the last quarter of the steps; depth_l1 in metres):")
    for name in ("stage1", "stage2-world", "stage2-plan", "stage3"):
        losses = _stage_losses(out / "runs" / name)
        if not losses:
            lines.append(f"  {name:13s} (no metrics)")
            continue
        parts = [f"{k} {v[0]:.4g} -> {v[1]:.4g}" for k, v in losses.items() if k != "steps"]
        lines.append(f"  {name:13s} {losses['steps']} steps: " + ", ".join(parts))
    md = out / "eval" / "metrics.md"
    if md.exists():  # the pooled table here; metrics.md has one per source too
        text = md.read_text()
        pooled = text[text.find("## all sources"):] if "## all sources" in text else text
        lines.append("metrics (model beside the baselines; per source in metrics.md):")
        lines.extend("  " + ln for ln in pooled.splitlines()[1:] if ln.strip())
    lines.append("paths:")
    lines.append(f"  mix manifest   {out / 'manifests' / 'demo.mix.json'}")
    lines.append(f"  report         {out / 'validate' / 'report.html'}")
    lines.append(f"  runs           {out / 'runs'}")
    lines.append(f"  metrics        {out / 'eval' / 'metrics.json'}")
    return lines


def view_lines(out: Path) -> list:
    """How to look at the demo's mix, and the stage-3 model's predictions for it, in 3-D (gwdata view)."""
    mix = out / "manifests" / "demo.mix.json"
    return ["3-D view (Rerun; pip install -r requirements-view.txt first), each printing the rerun command to open it:",
            f"  gwdata view {mix}",
            f"  gwdata view {mix} --checkpoint {out / 'runs' / 'stage3'} --out view-demo-model.rrd"]


@click.command()
@click.option("--out", default="demo_out", show_default=True, type=click.Path(file_okay=False),
              help="Folder for everything the demo writes (raw data, datasets, mix, report, runs, metrics).")
@click.option("--quick", is_flag=True, help="Smaller clips (112x56), one scene per source and fewer steps.")
@click.option("--workers", default=2, show_default=True, type=click.IntRange(1),
              help="Worker processes for conversion and validation.")
def demo(out, quick, workers):
    """Run the whole pipeline on the synthetic world: synth, convert, mix, validate, train, evaluate.

    Every step is a public gwdata command, printed before it runs; rerunning skips finished steps.
    """
    out = Path(out)
    profile = QUICK if quick else FULL
    steps = plan_steps(out, profile, workers)
    t_start = time.monotonic()
    for k, step in enumerate(steps, 1):
        head = f"[{k}/{len(steps)}] {step.what}"
        if _is_done(out, step):
            click.echo(f"{head}: done already, skipped")
            continue
        click.echo(f"{head}\n  $ {step.command}")
        seconds = run_step(out, step)
        click.echo(f"  done in {seconds:.0f} s")
    for line in summary_lines(out, profile) + view_lines(out):
        click.echo(line)
    click.echo(f"demo finished in {time.monotonic() - t_start:.0f} s")

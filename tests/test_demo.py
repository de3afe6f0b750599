"""The README's first command, with --quick appended, runs the whole product end to end and leaves checked
artefacts: verified manifests, a passing validation, falling losses per stage and the metrics files."""

import json
import re
import subprocess
from pathlib import Path

from click.testing import CliRunner

from gwdata.commands import cli
from gwdata.commands.demo import SOURCES, quarter_medians

REPO = Path(__file__).resolve().parents[1]


def first_readme_command() -> str:
    block = re.search(r"```(?:bash|sh)?\n(.*?)```", (REPO / "README.md").read_text(), flags=re.S).group(1)
    line = next(ln for ln in block.splitlines() if ln.strip() and not ln.startswith("#"))
    assert line.rstrip().endswith("gwdata demo"), "the README's first command must end with `gwdata demo`"
    return line.strip()


def _metrics(run: Path) -> list:
    return [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines() if ln.strip()]


def test_quick_demo_end_to_end(tmp_path):
    out = tmp_path / "demo"
    cmd = f"{first_readme_command()} --quick --out {out}"
    r = subprocess.run(["bash", "-c", cmd], cwd=REPO, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, (r.stdout[-4000:], r.stderr[-4000:])
    assert "== gwdata demo: summary ==" in r.stdout
    for s in SOURCES:
        v = CliRunner().invoke(cli, ["manifest", "verify", str(out / "data" / s)])
        assert v.exit_code == 0, v.output
    summary = json.loads((out / "validate" / "summary.json").read_text())
    assert (out / "validate" / "report.html").stat().st_size > 10_000
    assert summary["exit_code"] == 0 and summary["status"] in ("pass", "warn"), summary
    for run, key in (("stage1", "depth_l1"), ("stage2-world", "depth_l1"), ("stage2-plan", "traj_l1"),
                     ("stage3", "traj_l1")):
        first, last = quarter_medians([r[key] for r in _metrics(out / "runs" / run)])
        assert last < first, (run, key, first, last)
    metrics = json.loads((out / "eval" / "metrics.json").read_text())
    assert metrics and (out / "eval" / "metrics.md").read_text().strip()
    # what the README says the table shows
    pooled = metrics["all"]
    assert pooled["pose"]["model"]["ate"] < pooled["pose"]["static_camera"]["ate"]
    assert pooled["video_depth"]["scene_blind_rows"]["scale"]["abs_rel"] < \
        pooled["video_depth"]["model"]["scale"]["abs_rel"]
    assert pooled["planning"]["constant_velocity"]["l2_avg"] < pooled["planning"]["model"]["l2_avg"]
    assert "beats the static camera on ATE" in (REPO / "README.md").read_text()

    # a rerun skips every finished step
    r2 = subprocess.run(["bash", "-c", cmd], cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r2.returncode == 0, r2.stderr[-2000:]
    assert r2.stdout.count("done already, skipped") >= 15


def test_a_failed_step_stops_the_demo_with_its_error_and_command(tmp_path, monkeypatch):
    from gwdata.commands import demo as demo_mod

    missing = tmp_path / "no-such-raw"
    monkeypatch.setattr(demo_mod, "plan_steps", lambda out, profile, workers: [
        demo_mod.Step("mix", ["manifest", "verify", str(missing)], "a step that cannot work"),
        demo_mod.Step("never", ["--help"], "must not run")])
    r = CliRunner().invoke(cli, ["demo", "--quick", "--out", str(tmp_path / "d")])
    assert r.exit_code == 2
    assert "step mix failed" in r.stderr and f"reproduce with: gwdata manifest verify {missing}" in r.stderr
    assert "must not run" not in r.output

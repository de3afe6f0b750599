"""``gwdata evaluate``: depth, pose and planning metrics of a trained checkpoint beside trivial baselines.

Registered in pyproject.toml under the ``gwdata.commands`` entry-point group (gwdata never imports gwmodel).
"""

from __future__ import annotations

from pathlib import Path

import click

STAGE_CHOICES = ("1", "2-world", "2-plan", "3")


@click.command("evaluate")
@click.option("--checkpoint", "checkpoint", required=True, type=click.Path(),
              help="A ckpt-<step> folder, or a run folder (its 'latest' checkpoint).")
@click.option("--data", "data", required=True, type=click.Path(),
              help="A mix manifest (gwdata mix) or a converted dataset folder / manifest.json.")
@click.option("--out", "out", required=True, type=click.Path(file_okay=False),
              help="Folder for metrics.json and metrics.md.")
@click.option("--clips", "clips", default=None, type=click.IntRange(1),
              help="At most N clips per source, evenly spaced through its index (default: all).")
@click.option("--stage", "stage", default=None, type=click.Choice(STAGE_CHOICES),
              help="Forward stage (default: the stage the checkpoint was trained for).")
@click.option("--batch-size", "batch_size", default=4, show_default=True, type=click.IntRange(1),
              help="Clips per forward pass.")
@click.option("--device", "device", default=None,
              help="torch device (default: cuda when available, else cpu).")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def evaluate(checkpoint, data, out, clips, stage, batch_size, device, no_progress):
    """Measure a checkpoint: video depth, camera pose, future depth and planning, per source.

    Writes OUT/metrics.json and OUT/metrics.md. Baselines run in the same pass: a constant-velocity planner, a
    static camera and a scene-blind per-row median depth map (references, see docs/evaluation.md).
    """
    import torch
    from tqdm import tqdm

    from gwdata.errors import GwdataError

    from ..train.checkpoint import load_model_from, load_state, resolve_checkpoint
    from . import report, runner

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise GwdataError("--out exists and is not a folder", out)
    sources = runner.resolve_sources(data)  # bad data fails before the model is built
    ck = resolve_checkpoint(checkpoint)
    state = load_state(ck)
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    try:
        torch_device = torch.device(device)
    except RuntimeError as e:
        raise GwdataError(f"--device {device!r}: {e}") from None
    if torch_device.type == "cuda" and not torch.cuda.is_available():
        raise GwdataError(f"--device {device!r}: CUDA is not available on this machine")
    model, cfg = load_model_from(ck, device=torch_device)
    stage = stage or str(state.get("stage", "1"))
    if stage in runner.WORLD_STAGES and not cfg.world.enabled:
        raise GwdataError(f"stage {stage} needs the world model, which this checkpoint's config disables", ck)
    if stage in runner.PLAN_STAGES and not cfg.action.enabled:
        raise GwdataError(f"stage {stage} needs the planner, which this checkpoint's config disables", ck)
    from gwdata import open_dataset

    for s in sources:
        s.indices = runner.choose(len(open_dataset(s.path, fields=["meta"])), clips)
    click.echo(f"evaluate {ck} (step {state.get('step')}, stage {stage} forward) on {device}: "
               + ", ".join(f"{s.name} {len(s.indices)} clips" for s in sources))

    def bar(n, label):
        return tqdm(total=n, unit="clip", desc=label, disable=no_progress, dynamic_ncols=True)

    res = runner.evaluate(model, cfg, stage, sources, device=torch_device, batch_size=batch_size, progress=bar,
                          on_skip=click.echo)
    doc = {"format": report.FORMAT, "checkpoint": str(ck), "step": state.get("step"), "stage": stage,
           "data": str(data), **res}
    out.mkdir(parents=True, exist_ok=True)
    report.write_json(out / "metrics.json", doc)
    report.write_markdown(out / "metrics.md", doc)
    skipped = res.get("skipped", [])
    click.echo(f"wrote {out / 'metrics.json'} and {out / 'metrics.md'}"
               + (f"; {len(skipped)} corrupt clip{'s' if len(skipped) != 1 else ''} skipped (listed under "
                  "\"skipped\" in metrics.json)" if skipped else ""))

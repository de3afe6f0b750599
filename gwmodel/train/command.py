"""``gwdata train``: the click command (registered under the ``gwdata.commands`` entry-point group)."""

from __future__ import annotations

import sys

import click

STAGE_CHOICES = ("1", "2-world", "2-plan", "3")


def preset_defaults(values) -> str:
    """The presets' defaults of one setting for a help text: ``values(cfg)`` gives a number, or a tuple of one
    per stage (1, 2-world, 2-plan, 3), e.g. "tiny 40; paper 23000 / 47000 / 32000 / 64000 for stages 1 / ... / 3"."""
    from gwmodel.config import PRESETS, preset

    def num(x):
        if isinstance(x, float) and 0 < abs(x) < 0.01:  # 1e-4, not 0.0001
            m, e = f"{x:e}".split("e")
            return f"{m.rstrip('0').rstrip('.')}e{int(e)}"
        return f"{x:g}"

    parts, staged = [], False
    for name in PRESETS:
        v = values(preset(name))
        v = tuple(v) if isinstance(v, (tuple, list)) else (v,)
        staged |= len(set(v)) > 1
        parts.append(f"{name} {' / '.join(num(x) for x in v) if len(set(v)) > 1 else num(v[0])}")
    if staged:
        return "; ".join(parts) + f" for stages {' / '.join(STAGE_CHOICES)}"
    return ", ".join(parts)


def _stage_steps(cfg):
    t = cfg.train
    return t.steps_stage1, t.steps_world, t.steps_plan, t.steps_stage3


def _stage_lrs(cfg):
    o = cfg.optim
    return o.lr_stage1, o.lr_stage2, o.lr_stage2, o.lr_stage3


def resolve_config(config: str, stage: str, steps=None, batch_size=None, grad_accum=None, lr=None, ckpt_every=None,
                   log_every=None, sets=()):
    """The run's config: preset or file, then the CLI options, then ``--set`` (all validated, one-line errors)."""
    from gwdata.errors import GwdataError
    from gwmodel.config import apply_overrides, load_config

    from .optim import STAGE_STEPS

    cfg = load_config(config)
    cli = []
    for name, value in (("train." + STAGE_STEPS[stage], steps), ("train.batch_size", batch_size),
                        ("train.grad_accum", grad_accum), ("optim.lr", lr), ("train.ckpt_every", ckpt_every),
                        ("train.log_every", log_every)):
        if value is not None:
            cli.append(f"{name}={value}")
    try:
        return apply_overrides(cfg, cli + list(sets))
    except ValueError as e:
        raise GwdataError(f"config: {e}") from None


@click.command("train")
@click.option("--data", required=True, type=click.Path(), help="Mix manifest (gwdata mix) or a dataset folder.")
@click.option("--stage", required=True, type=click.Choice(STAGE_CHOICES),
              help="1: 4-D reconstruction; 2-world: world model; 2-plan: GeoAD planner; 3: GeoWorldAD.")
@click.option("--config", "config", default="tiny", show_default=True,
              help="Preset (tiny, small, paper) or a JSON/YAML file with the presets' fields.")
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Run folder, e.g. runs/stage1.")
@click.option("--steps", type=click.IntRange(1), default=None,
              help="Total optimiser steps of the run (also under --resume); default: the config's, "
                   f"{preset_defaults(_stage_steps)}.")
@click.option("--batch-size", type=click.IntRange(1), default=None,
              help="Clips per rank and step (the paper's global 64 on 32 GPUs is 2); default: the config's, "
                   f"{preset_defaults(lambda c: c.train.batch_size)}.")
@click.option("--grad-accum", type=click.IntRange(1), default=None,
              help=f"Micro-batches per optimiser step; default: the config's, "
                   f"{preset_defaults(lambda c: c.train.grad_accum)}.")
@click.option("--lr", type=float, default=None,
              help=f"Peak learning rate; default: the config's for the stage, {preset_defaults(_stage_lrs)}.")
@click.option("--ckpt-every", type=click.IntRange(1), default=None,
              help=f"Checkpoint every K steps (and at the last); default: the config's, "
                   f"{preset_defaults(lambda c: c.train.ckpt_every)}.")
@click.option("--log-every", type=click.IntRange(1), default=None,
              help=f"Log metrics every L steps; default: the config's, {preset_defaults(lambda c: c.train.log_every)}.")
@click.option("--init", "init", multiple=True, type=click.Path(),
              help="Checkpoint or run folder to start from (stage 2: the stage-1 run; stage 3: WORLD then PLAN); "
                   "default: none (random weights, or --pretrained for stage 1).")
@click.option("--pretrained", type=click.Path(), default=None,
              help="Official StreamVGGT/VGGT checkpoint to start stage 1 from (default: none).")
@click.option("--cameras", default=None,
              help="Train only on clips of these cameras (comma-separated, e.g. CAM_F0; default: every camera).")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its latest checkpoint.")
@click.option("--workers", type=click.IntRange(0), default=2, show_default=True, help="DataLoader worker processes.")
@click.option("--max-bad-clips", type=click.IntRange(0), default=None,
              help="Corrupt clips the run may skip (each weighted 0 and listed in RUN/skipped_clips.jsonl) before it "
                   "stops with exit code 1; default: the larger of 10 and 0.1 % of the clips read so far.")
@click.option("--seed", type=click.IntRange(0), default=0, show_default=True,
              help="Seed of the initial weights (and of a single dataset folder's clip order).")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Override a config field by its dotted path, e.g. --set optim.warmup_steps=500 (repeatable; "
                   "default: none).")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def train(data, stage, config, out, steps, batch_size, grad_accum, lr, ckpt_every, log_every, init, pretrained,
          cameras, resume, workers, max_bad_clips, seed, sets, no_progress):
    """Train one GeoWorldAD stage (--stage) from shard manifests: one process, or DDP under torchrun.

    Under torchrun: torchrun --nproc-per-node N --no-python gwdata train ... . Exit codes: 0 done (corrupt clips
    skipped within --max-bad-clips), 1 stopped by errors, non-finite steps or too many corrupt clips, 2 bad input,
    130 interrupted (after writing a checkpoint).
    """
    from .data import parse_cameras
    from .trainer import TrainSpec
    from .trainer import train as run_train

    cfg = resolve_config(config, stage, steps, batch_size, grad_accum, lr, ckpt_every, log_every, sets)
    spec = TrainSpec(data=data, stage=stage, cfg=cfg, out=out, config_name=config, init=tuple(init),
                     pretrained=pretrained, cameras=parse_cameras(cameras), resume=resume, workers=workers,
                     seed=seed, progress=not no_progress, max_bad_clips=max_bad_clips)
    code = run_train(spec, echo=click.echo)
    if code:
        sys.exit(code)

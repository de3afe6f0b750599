"""``gwdata train``: the click command (registered under the ``gwdata.commands`` entry-point group)."""

from __future__ import annotations

import sys

import click

STAGE_CHOICES = ("1", "2-world", "2-plan", "3")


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
              help="Total optimiser steps of the run (also under --resume); default: the config's stage steps.")
@click.option("--batch-size", type=click.IntRange(1), default=None,
              help="Clips per rank and step (the paper's global 64 on 32 GPUs is 2).")
@click.option("--grad-accum", type=click.IntRange(1), default=None, help="Micro-batches per optimiser step.")
@click.option("--lr", type=float, default=None, help="Peak learning rate (default: the stage's, 1e-4 / 1e-5).")
@click.option("--ckpt-every", type=click.IntRange(1), default=None, help="Checkpoint every K steps.")
@click.option("--log-every", type=click.IntRange(1), default=None, help="Log metrics every L steps.")
@click.option("--init", "init", multiple=True, type=click.Path(),
              help="Checkpoint or run folder to start from (stage 2: the stage-1 run; stage 3: WORLD then PLAN).")
@click.option("--pretrained", type=click.Path(), default=None,
              help="Official StreamVGGT/VGGT checkpoint to start stage 1 from.")
@click.option("--cameras", default=None, help="Train only on clips of these cameras (comma-separated, e.g. CAM_F0).")
@click.option("--resume", is_flag=True, help="Continue the run in --out from its latest checkpoint.")
@click.option("--workers", type=click.IntRange(0), default=2, show_default=True, help="DataLoader worker processes.")
@click.option("--seed", type=click.IntRange(0), default=0, show_default=True,
              help="Seed of the initial weights (and of a single dataset folder's clip order).")
@click.option("--set", "sets", multiple=True, metavar="KEY=VALUE",
              help="Override a config field by its dotted path, e.g. --set optim.warmup_steps=500 (repeatable).")
@click.option("--no-progress", is_flag=True, help="No progress bar.")
def train(data, stage, config, out, steps, batch_size, grad_accum, lr, ckpt_every, log_every, init, pretrained,
          cameras, resume, workers, seed, sets, no_progress):
    """Train one GeoWorldAD stage (--stage) from shard manifests: one process, or DDP under torchrun.

    Under torchrun: torchrun --nproc-per-node N --no-python gwdata train ... . Exit codes: 0 done, 1 stopped by
    errors or non-finite steps, 2 bad input, 130 interrupted (after writing a checkpoint).
    """
    from .data import parse_cameras
    from .trainer import TrainSpec
    from .trainer import train as run_train

    cfg = resolve_config(config, stage, steps, batch_size, grad_accum, lr, ckpt_every, log_every, sets)
    spec = TrainSpec(data=data, stage=stage, cfg=cfg, out=out, config_name=config, init=tuple(init),
                     pretrained=pretrained, cameras=parse_cameras(cameras), resume=resume, workers=workers,
                     seed=seed, progress=not no_progress)
    code = run_train(spec, echo=click.echo)
    if code:
        sys.exit(code)

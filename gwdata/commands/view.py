"""``gwdata view``: converted clips, and optionally a checkpoint's predictions for them, as a Rerun recording."""

from __future__ import annotations

from pathlib import Path

import click


@click.command("view")
@click.argument("path", type=click.Path())
@click.option("--clips", "per_source", default=4, show_default=True, type=click.IntRange(1),
              help="Clips per source, evenly spaced through its index.")
@click.option("--clip", "keys", multiple=True, metavar="KEY",
              help="Show the clip with this key (repeatable; overrides --clips). gwdata inspect PATH --clip N "
                   "prints clip N's key. Default: none, --clips picks them.")
@click.option("--source", "only_sources", multiple=True, metavar="NAME",
              help="Only this source of a mix manifest (repeatable; default: every source).")
@click.option("--out", "out", default=None, type=click.Path(dir_okay=False),
              help="The recording to write (default ./view-<name>.rrd, name = the dataset folder or mix).")
@click.option("--checkpoint", "checkpoint", default=None, type=click.Path(),
              help="Also log this gwdata train checkpoint's predictions (a ckpt-<step> folder or a run folder; default: none, the truth only).")
@click.option("--device", "device", default="cpu", show_default=True,
              help="torch device for --checkpoint.")
def view(path, per_source, keys, only_sources, out, checkpoint, device):
    """Write PATH's clips into a Rerun recording (.rrd) and print the command that opens it.

    PATH is a converted dataset folder or a mix manifest. Each clip gets its own subtree /clips/<key> in its
    current ego frame: every frame's image, depth (back-projected by the viewer into the fused point maps) and
    camera, the ego path, future trajectory, footprint and status, the agent boxes, and a line for everything
    flagged unavailable. --checkpoint adds the model's depth, point maps, chained camera poses, future depth and
    planned trajectories under /clips/<key>/model. Needs no display or network; needs the optional Rerun SDK
    (pip install -r requirements-view.txt).
    """
    from ..view import require_rerun
    from ..view.clips import choose, resolve_sources, view_name

    require_rerun()  # before any work: one line saying how to install it
    sources = choose(resolve_sources(path), per_source, keys, only_sources)
    out = Path(out) if out else Path(f"view-{view_name(path)}.rrd")
    predictor = None
    if checkpoint:
        from ..view.predictor import load_predictor

        predictor = load_predictor(checkpoint, device)
        click.echo(predictor.description)
    from ..view.record import write_recording

    total = sum(len(s.indices) for s in sources)
    click.echo(f"view {path}: " + ", ".join(f"{s.name} {len(s.indices)} clips" for s in sources))
    res = write_recording(sources, out, predictor=predictor)
    for s in sources:
        click.echo(f"  {s.name}: " + " ".join(s.dataset.keys[i] for i in s.indices))
    click.echo(f"wrote {out} ({res['clips']} of {total} clips, {res['bytes'] / 1e6:.1f} MB); open it with:")
    click.echo(f"  rerun {out}")

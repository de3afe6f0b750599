"""``gwdata mix``: write a mix manifest and print its plan (registered in gwdata.commands)."""

from __future__ import annotations

from pathlib import Path

import click


@click.command("mix")
@click.argument("manifests", nargs=-1, required=True, type=click.Path())
@click.option("--ratio", required=True,
              help="Weights: positional '10:10:1:1' (manifest order) or named 'openscene=10,nuscenes=10,...' "
                   "(names are the manifests' source fields). Each a positive number: integer, decimal (1.5, "
                   "2e-3, 1e400) or fraction (3/2); 0 is refused (leave the source out). The weights are reduced "
                   "to the smallest integer ratio; one needing a period over 1,000,000 clips is approximated, "
                   "and the plan prints how far.")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False),
              help="Mix manifest to write, e.g. manifests/stage1.mix.json.")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(0, (1 << 63) - 1),
              help="Seed of the per-pass clip permutations.")
@click.option("--epoch-clips", type=click.IntRange(min=1), default=None,
              help="Epoch length in clips (default: the total clips of all sources).")
@click.option("--epoch-source", default=None, metavar="NAME",
              help="Make one epoch one pass over this source (the shortest epoch holding each of its clips once; "
                   "default: none, see --epoch-clips).")
@click.option("--split", default=None,
              help="Require every source to have this one split name (a source folder holding SPLIT/manifest.json "
                   "selects it). Datasets name splits differently, so by default (none) differing names are a note.")
def mix(manifests, ratio, out, seed, epoch_clips, epoch_source, split):
    """Mix converted datasets at an exact ratio: write a mix manifest for gwdata.mix.MixDataset.

    MANIFESTS are dataset folders or their manifest.json files, each a different dataset: sources sharing clip
    keys (one dataset converted twice) are refused. Every prefix of every epoch holds each source within one clip
    of its weight; small sources repeat with a fresh order per pass. `gwdata inspect OUT` shows the plan again.
    """
    from .. import mix as mixlib

    # build_mix checks the options (e.g. --epoch-clips with --epoch-source); its MixError (a GwdataError) reaches
    # the cli group, which prints it as one line with exit code 2
    m = mixlib.write_mix(list(manifests), ratio, out, seed=seed, epoch_clips=epoch_clips,
                         epoch_source=epoch_source, split=split)
    click.echo(f"wrote {Path(out)} ({len(m.names)} sources, split {m.doc.get('split')})")
    for line in m.plan_lines():
        click.echo(line)

"""``gwdata synth SOURCE``: write the synthetic ground-truth world in a dataset's native layout."""

from __future__ import annotations

import click

@click.command()
@click.argument("source", type=click.Choice(["nuscenes", "openscene", "paralleldomain", "realdrivesim"]))
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Dataset root to write.")
@click.option("--scenes", default=2, show_default=True, type=click.IntRange(1), help="Scenes (logs) to write.")
@click.option("--seed", default=0, show_default=True, help="Synthetic world seed.")
@click.option("--scale", default=None, type=click.FloatRange(min=0.02, max=4.0),
              help="Image scale of the native camera, 0.02 to 4 (default: nuscenes 0.5, openscene 0.5, "
                   "paralleldomain 0.5, realdrivesim 0.25).")
def synth(source, out, scenes, seed, scale):
    """Write the synthetic ground-truth world in SOURCE's native on-disk layout (no download needed)."""
    from gwdata.synth.native import write_native

    info = write_native(source, out, scenes=scenes, seed=seed, scale=scale)
    click.echo(f"wrote {info['scenes']} synthetic {source} scenes (world seed {seed}) to {out}; "
               f"next: gwdata convert {source} --root {out} --out OUT")

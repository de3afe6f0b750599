"""`gwdata`: the command-line entry point (one click group; installed as the console script ``gwdata``).

Errors print as one line (which file, what is wrong) with a non-zero exit code; ``--debug`` shows tracebacks.
"""

from __future__ import annotations

import functools
import json
import sys

import click
import numpy as np

from gwdata.errors import GwdataError
from gwdata.mix_command import mix


class _Group(click.Group):
    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except GwdataError as e:
            if ctx.obj and ctx.obj.get("debug"):
                raise
            click.echo(f"error: {e}", err=True)
            sys.exit(2)
        except BrokenPipeError:
            raise
        except (ValueError, OSError) as e:
            if ctx.obj and ctx.obj.get("debug"):
                raise
            click.echo(f"error: {e}" if isinstance(e, ValueError) else f"error: {type(e).__name__}: {e}", err=True)
            sys.exit(2)


@click.group(cls=_Group)
@click.option("--debug", is_flag=True, help="Show full tracebacks on errors.")
@click.version_option(package_name="gwdata")
@click.pass_context
def cli(ctx, debug):
    """gwdata: convert driving datasets into geometry-checked webdataset clips, mix them, train on them."""
    ctx.ensure_object(dict)["debug"] = debug


# ------------------------------------------------------------------------------------------------ convert


def _size(ctx, param, value):
    if value is None:
        return None
    try:
        w, h = (int(x) for x in value.lower().split("x"))
    except ValueError:
        raise click.BadParameter("want WxH, e.g. 518x294") from None
    if w < 14 or h < 14:
        raise click.BadParameter("width and height must be at least 14 (one ViT patch)")
    return (w, h)


COMMON_CONVERT_OPTIONS = [
    click.Option(["--root"], required=True, type=click.Path(exists=True, file_okay=False),
                 help="Raw dataset root."),
    click.Option(["--out"], required=True, type=click.Path(file_okay=False), help="Output dataset folder."),
    click.Option(["--split"], default=None, help="Split / version to convert (source-specific default)."),
    click.Option(["--cameras"], default=None, help="Camera name, comma-separated list, or 'all'."),
    click.Option(["--obs-frames"], default=4, show_default=True, type=click.IntRange(1), help="Observed frames."),
    click.Option(["--future-frames"], default=4, show_default=True, type=click.IntRange(0),
                 help="Future-depth target frames."),
    click.Option(["--step"], default=0.5, show_default=True, type=float, help="Seconds between clip frames."),
    click.Option(["--stride"], default=1, show_default=True, type=click.IntRange(1),
                 help="Frames between clip starts."),
    click.Option(["--width"], default=518, show_default=True, type=click.IntRange(14),
                 help="Output width; height is the multiple of 14 nearest the source aspect."),
    click.Option(["--size"], default=None, callback=_size,
                 help="One fixed output size WxH for every source (crop about the principal point, resize)."),
    click.Option(["--native-res"], is_flag=True, help="Keep native resolution (only the centring crop)."),
    click.Option(["--max-depth"], default=150.0, show_default=True, type=float, help="Far depth cap, metres."),
    click.Option(["--min-depth"], default=1.0, show_default=True, type=float, help="Near LiDAR cut, metres."),
    click.Option(["--require-trajectory"], is_flag=True, help="Drop clips without a full future trajectory."),
    click.Option(["--limit-scenes"], default=None, type=click.IntRange(1), help="Convert only N scenes."),
    click.Option(["--workers"], default=None, type=click.IntRange(1), help="Worker processes (default: all cores)."),
    click.Option(["--overwrite"], is_flag=True, help="Redo every scene, ignoring done records."),
    click.Option(["--retry-failed"], is_flag=True, help="Redo only the scenes that failed last time."),
    click.Option(["--partition"], default=None, help="Convert the deterministic share i/n of the scenes."),
    click.Option(["--shard-clips"], default=1000, show_default=True, type=click.IntRange(1),
                 help="Clips per shard at most."),
    click.Option(["--shard-bytes"], default=1 << 30, show_default=True, type=click.IntRange(1),
                 help="Bytes per shard, about."),
    click.Option(["--no-progress"], is_flag=True, help="No progress bar."),
]
_COMMON_NAMES = {o.name for o in COMMON_CONVERT_OPTIONS}


def _run_convert(source_name, **kw):
    from gwdata.assembly import ClipOptions
    from gwdata.convert import convert

    clip_options = ClipOptions(n_obs=kw["obs_frames"], n_fut=kw["future_frames"], step_s=kw["step"],
                               stride=kw["stride"], width=kw["width"], size=kw["size"], native_res=kw["native_res"],
                               min_depth=kw["min_depth"], max_depth=kw["max_depth"],
                               require_trajectory=kw["require_trajectory"])
    source_options = {"split": kw["split"], "cameras": kw["cameras"]}
    source_options.update({k: v for k, v in kw.items() if k not in _COMMON_NAMES})
    summary = convert(source_name, kw["root"], kw["out"], clip_options, source_options, workers=kw["workers"],
                      overwrite=kw["overwrite"], retry_failed=kw["retry_failed"], partition=kw["partition"],
                      limit_scenes=kw["limit_scenes"], max_shard_clips=kw["shard_clips"],
                      max_shard_bytes=kw["shard_bytes"], progress=not kw["no_progress"], echo=click.echo)
    for line in summary.lines():
        click.echo(line)
    if summary.manifest is not None:
        click.echo(f"dataset: {kw['out']}/manifest.json")
    else:
        click.echo(f"no dataset written: no scene produced a clip; see {kw['out']}/failures.jsonl")
    if summary.errors or summary.manifest is None:
        sys.exit(1)


class _ConvertGroup(click.Group):
    """`gwdata convert SOURCE`: one subcommand per registered source, built from the registry."""

    def list_commands(self, ctx):
        from gwdata.sources import source_names
        return source_names()

    def get_command(self, ctx, name):
        from gwdata.sources import get_source
        try:
            cls = get_source(name)
        except GwdataError:
            return None
        cmd = click.Command(name, callback=functools.partial(_run_convert, name),
                            params=list(COMMON_CONVERT_OPTIONS) + list(cls.cli_options),
                            help=f"Convert {cls.info.description or name} into gwdata clips.")
        return cmd


@cli.group(cls=_ConvertGroup)
def convert():
    """Convert a raw dataset (read in its native layout) into sharded clips with a manifest."""


# ------------------------------------------------------------------------------------------------ inspect


def _describe(name, v) -> str:
    if isinstance(v, np.ndarray):
        if v.size and np.issubdtype(v.dtype, np.number):
            f = v[np.isfinite(v)] if np.issubdtype(v.dtype, np.floating) else v
            rng = f"[{f.min():.4g}, {f.max():.4g}]" if f.size else "[all NaN]"
            return f"{name:18s} {str(v.dtype):8s} {str(v.shape):22s} {rng}"
        return f"{name:18s} {str(v.dtype):8s} {str(v.shape):22s}"
    return f"{name:18s} {type(v).__name__}"


@cli.command()
@click.argument("path", type=click.Path(exists=True))
@click.option("--clip", "clip_index", default=0, show_default=True, help="Which clip to show.")
def inspect(path, clip_index):
    """Print a converted dataset's manifest summary and one clip's keys, shapes and value ranges."""
    import gwdata

    ds = gwdata.open_dataset(path)
    m = ds.manifest
    click.echo(f"{m['source']} / {m['split']}: {m['totals']['clips']} clips in {m['totals']['shards']} shards, "
               f"{m['totals']['bytes'] / 1e6:.1f} MB, {m['totals']['scenes']} scenes")
    click.echo(f"converter {m['converter']['name']} {m['converter']['version']}, options {m['options_hash']}")
    click.echo("format: " + json.dumps(m["clip_format"], sort_keys=True))
    if m.get("failed_scenes"):
        click.echo(f"failed scenes: {len(m['failed_scenes'])} (see failures.jsonl)")
    if len(ds) == 0:
        return
    if not -len(ds) <= clip_index < len(ds):
        raise GwdataError(f"--clip {clip_index} is out of range: the dataset has {len(ds)} clips", m["_path"])
    c = ds[clip_index]
    meta = c["meta"]
    click.echo(f"clip {clip_index}: {meta['key']} (scene {meta['scene']}, camera {meta['camera']})")
    click.echo("available: " + json.dumps(meta["available"]))
    for k, v in c.items():
        if k == "meta":
            continue
        if isinstance(v, dict):
            for kk, vv in v.items():
                click.echo(_describe(f"{k}.{kk}", vv))
        else:
            click.echo(_describe(k, v))


# ------------------------------------------------------------------------------------------------ synth


@cli.command()
@click.argument("source", type=click.Choice(["nuscenes", "openscene", "paralleldomain", "realdrivesim"]))
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Dataset root to write.")
@click.option("--scenes", default=2, show_default=True, type=click.IntRange(1), help="Scenes (logs) to write.")
@click.option("--seed", default=0, show_default=True, help="Synthetic world seed.")
@click.option("--scale", default=None, type=float, help="Image scale of the native camera (default: small).")
def synth(source, out, scenes, seed, scale):
    """Write the synthetic ground-truth world in SOURCE's native on-disk layout (no download needed)."""
    from gwdata.synth.native import write_native

    info = write_native(source, out, scenes=scenes, seed=seed, scale=scale)
    click.echo(f"wrote {info['scenes']} synthetic {source} scenes (world seed {seed}) to {out}; "
               f"next: gwdata convert {source} --root {out} --out OUT")


# ------------------------------------------------------------------------------------------------ manifest


@cli.group()
def manifest():
    """Manifest tools."""


@manifest.command("merge")
@click.argument("parts", nargs=-1, required=True, type=click.Path(exists=True))
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Folder of the merged manifest.")
def manifest_merge(parts, out):
    """Join dataset folders (e.g. --partition outputs) into one manifest, checking every checksum."""
    from gwdata.manifest import merge_manifests

    m = merge_manifests(parts, out)
    click.echo(f"merged {len(parts)} parts: {m['totals']['clips']} clips in {m['totals']['shards']} shards "
               f"-> {out}/manifest.json")


@manifest.command("verify")
@click.argument("path", type=click.Path(exists=True))
def manifest_verify(path):
    """Check every shard's and the index's sha256 against the manifest."""
    from gwdata.manifest import load_manifest, verify_checksums

    problems = verify_checksums(load_manifest(path))
    for p in problems:
        click.echo(p, err=True)
    if problems:
        sys.exit(1)
    click.echo("all checksums match")


cli.add_command(mix)


def main():
    try:
        cli(obj={})
    except BrokenPipeError:  # e.g. `gwdata inspect DIR | head`: the reader left, nothing to report
        sys.stderr.close()
        sys.exit(0)


if __name__ == "__main__":
    main()

"""``gwdata convert SOURCE``: one subcommand per registered source, sharing one set of clip options."""

from __future__ import annotations

import functools
import sys

import click

from ..errors import GwdataError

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
    # --split and --cameras: one per source (see _per_source_options), so each help names that source's default
    click.Option(["--split"], default=None, help="Split to convert."),
    click.Option(["--cameras"], default=None, help="Camera name, comma-separated list, or 'all'."),
    click.Option(["--obs-frames"], default=4, show_default=True, type=click.IntRange(1), help="Observed frames."),
    click.Option(["--future-frames"], default=4, show_default=True, type=click.IntRange(0),
                 help="Future-depth target frames."),
    click.Option(["--step"], default=0.5, show_default=True, type=float, help="Seconds between clip frames."),
    click.Option(["--stride"], default=1, show_default=True, type=click.IntRange(1),
                 help="Frames between clip starts."),
    click.Option(["--width"], default=518, show_default=True, type=click.IntRange(14),
                 help="Output width; the height is the multiple of 14 nearest width x 9/16 (518 -> 294), the "
                      "same for every source, so default conversions mix."),
    click.Option(["--size"], default=None, callback=_size,
                 help="Output size WxH instead of --width (crop about the principal point to that aspect, "
                      "then resize; default: none, --width sets the size)."),
    click.Option(["--native-aspect"], is_flag=True,
                 help="Height from the camera's native aspect instead of 16:9 (sources then differ in size)."),
    click.Option(["--native-res"], is_flag=True, help="Keep native resolution (only the centring crop)."),
    click.Option(["--max-depth"], default=150.0, show_default=True, type=float, help="Far depth cap, metres."),
    click.Option(["--min-depth"], default=1.0, show_default=True, type=float, help="Near LiDAR cut, metres."),
    click.Option(["--require-trajectory"], is_flag=True, help="Drop clips without a full future trajectory."),
    click.Option(["--limit-scenes"], default=None, type=click.IntRange(1),
                 help="Convert only the first N scenes (default: every scene)."),
    click.Option(["--workers"], default=None, type=click.IntRange(1), help="Worker processes (default: all cores)."),
    click.Option(["--overwrite"], is_flag=True, help="Redo every scene, ignoring done records."),
    click.Option(["--retry-failed"], is_flag=True, help="Redo only the scenes that failed last time."),
    click.Option(["--partition"], default=None,
                 help="Convert the deterministic share i/n of the scenes (default: all of them, no partition)."),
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

    if kw["overwrite"] and kw["retry_failed"]:  # the first clears the failure records the second would retry
        raise GwdataError("--overwrite (redo every scene) and --retry-failed (redo only failed scenes) "
                          "exclude each other")
    clip_options = ClipOptions(n_obs=kw["obs_frames"], n_fut=kw["future_frames"], step_s=kw["step"],
                               stride=kw["stride"], width=kw["width"], size=kw["size"], native_res=kw["native_res"],
                               native_aspect=kw["native_aspect"],
                               min_depth=kw["min_depth"], max_depth=kw["max_depth"],
                               require_trajectory=kw["require_trajectory"])
    source_options = {"split": kw["split"], "cameras": kw["cameras"]}
    source_options.update({k: v for k, v in kw.items() if k not in _COMMON_NAMES})
    try:
        summary = convert(source_name, kw["root"], kw["out"], clip_options, source_options, workers=kw["workers"],
                          overwrite=kw["overwrite"], retry_failed=kw["retry_failed"], partition=kw["partition"],
                          limit_scenes=kw["limit_scenes"], max_shard_clips=kw["shard_clips"],
                          max_shard_bytes=kw["shard_bytes"], progress=not kw["no_progress"], echo=click.echo)
    except KeyboardInterrupt:  # the workers are stopped; every finished scene is kept for the rerun
        from gwdata.convert import INTERRUPTED
        click.echo(INTERRUPTED, err=True)
        sys.exit(130)
    for line in summary.lines():
        click.echo(line)
    if summary.manifest is not None:
        click.echo(f"dataset: {kw['out']}/manifest.json")
    else:
        click.echo(f"no dataset written: no scene produced a clip; see {kw['out']}/failures.jsonl")
    if summary.errors or summary.manifest is None:
        sys.exit(1)


def _per_source_options(cls) -> list:
    """The common options, with --split and --cameras carrying the source's own help (and default)."""
    cameras = cls.cameras_help or (f"Camera name, comma-separated list, or 'all' "
                                   f"(default: {cls.info.default_camera}).")
    own = {"split": click.Option(["--split"], default=None, help=cls.split_help),
           "cameras": click.Option(["--cameras"], default=None, help=cameras)}
    return [own.get(o.name, o) for o in COMMON_CONVERT_OPTIONS]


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
                            params=_per_source_options(cls) + list(cls.cli_options),
                            help=f"Convert {cls.info.description or name} into gwdata clips.")
        return cmd


@click.group(cls=_ConvertGroup)
def convert():
    """Convert a raw dataset (read in its native layout) into sharded clips with a manifest."""

"""``gwdata inspect PATH``: a dataset's manifest summary and one clip's keys, shapes and value ranges, or a mix
manifest's sources, weights, clips per epoch, repeats and plan."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import click
import numpy as np

from ..errors import CorruptClip, GwdataError

MIX_SCHEMA_PREFIX = "gwdata.mix/"

def _describe(name, v) -> str:
    if isinstance(v, np.ndarray):
        if v.size and np.issubdtype(v.dtype, np.number):
            f = v[np.isfinite(v)] if np.issubdtype(v.dtype, np.floating) else v
            rng = f"[{f.min():.4g}, {f.max():.4g}]" if f.size else "[all NaN]"
            return f"{name:18s} {str(v.dtype):8s} {str(v.shape):22s} {rng}"
        return f"{name:18s} {str(v.dtype):8s} {str(v.shape):22s}"
    return f"{name:18s} {type(v).__name__}"


def _mix_doc(path: Path):
    """The parsed JSON of ``path`` when it is a mix manifest (by its schema_version), else None."""
    if not path.is_file() or path.name == "manifest.json":
        return None
    try:
        doc = json.loads(path.read_bytes())
    except (OSError, ValueError, UnicodeDecodeError):
        return None
    ok = isinstance(doc, dict) and str(doc.get("schema_version", "")).startswith(MIX_SCHEMA_PREFIX)
    return doc if ok else None


def _inspect_mix(path: Path, world_size, batch_size) -> bool:
    """Print a mix manifest's sources and plan; True when every source manifest is there and unchanged."""
    from ..mix import load_mix
    from ..shards import file_sha256

    m = load_mix(path)
    d = m.doc
    click.echo(f"mix {path}: {m.k} source{'s' if m.k != 1 else ''}, split {d.get('split', '?')}, seed {m.seed}, "
               f"epoch {m.epoch_clips} clips")
    if d.get("clip_format"):
        click.echo("format: " + json.dumps(d["clip_format"], sort_keys=True))
    click.echo("sources (manifest paths relative to the mix file):")
    w = max(len(n) for n in m.names)
    intact = True
    for src, p in zip(m.sources, m.source_paths()):
        try:
            same = file_sha256(p) == src.get("sha256")
            state = "unchanged" if same else "CHANGED since the mix was written: rerun gwdata mix"
        except GwdataError:
            same, state = False, "MISSING"
        intact &= same
        click.echo(f"  {src['name']:<{w}}  {src['manifest']}  ({state})")
    for line in m.plan_lines(world_size, batch_size):
        click.echo(line)
    return intact


@click.command()
@click.argument("path", type=click.Path(exists=True))
@click.option("--clip", "clip_index", default=0, show_default=True, help="Which clip to show (datasets).")
@click.option("--world-size", type=click.IntRange(min=1), default=None,
              help="Mix manifests: also show how an epoch splits into batches over this many ranks (default: "
                   "not shown).")
@click.option("--batch-size", type=click.IntRange(min=1), default=None,
              help="Mix manifests: the per-rank batch size for --world-size (no default: give both).")
def inspect(path, clip_index, world_size, batch_size):
    """Print a converted dataset's manifest summary and one clip's keys, shapes and value ranges.

    PATH is a dataset folder (or its manifest.json) or a mix manifest written by gwdata mix: then the sources
    (with whether each manifest is unchanged), weights, clips per epoch, repeats and the loader plan. Exit code 1
    when a mix source is missing or changed, or when the clip is corrupt (fails its CRC32 check or decode).
    """
    import gwdata

    if (world_size is None) != (batch_size is None):
        raise click.UsageError("give --world-size and --batch-size together")
    p = Path(path)
    if _mix_doc(p) is not None:
        if not _inspect_mix(p, world_size, batch_size):
            sys.exit(1)
        return
    if world_size is not None:
        raise click.UsageError("--world-size and --batch-size apply to mix manifests only")
    ds = gwdata.open_dataset(path)
    m = ds.manifest
    # totals and converter are informative: a hand-made or older manifest without them still inspects
    t = m.get("totals") if isinstance(m.get("totals"), dict) else {}
    conv = m.get("converter") if isinstance(m.get("converter"), dict) else {}
    size = f"{t['bytes'] / 1e6:.1f} MB" if isinstance(t.get("bytes"), (int, float)) else "? MB"
    click.echo(f"{m['source']} / {m['split']}: {t.get('clips', len(ds))} clips in {t.get('shards', len(m['shards']))} "
               f"shards, {size}, {t.get('scenes', '?')} scenes")
    click.echo(f"converter {conv.get('name', '?')} {conv.get('version', '?')}, options {m.get('options_hash', '?')}")
    click.echo("format: " + json.dumps(m["clip_format"], sort_keys=True))
    if m.get("failed_scenes"):
        click.echo(f"failed scenes: {len(m['failed_scenes'])} (see failures.jsonl)")
    if len(ds) == 0:
        return
    if not -len(ds) <= clip_index < len(ds):
        raise GwdataError(f"--clip {clip_index} is out of range: the dataset has {len(ds)} clips", m["_path"])
    try:
        c = ds[clip_index]
    except CorruptClip as e:  # the command ran and found damaged data: a failure (1), as validate and verify say
        click.echo(f"error: {e}", err=True)
        sys.exit(1)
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

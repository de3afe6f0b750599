"""``gwdata inspect PATH``: a dataset's manifest summary and one clip's keys, shapes and value ranges."""

from __future__ import annotations

import json

import click
import numpy as np

from ..errors import GwdataError

def _describe(name, v) -> str:
    if isinstance(v, np.ndarray):
        if v.size and np.issubdtype(v.dtype, np.number):
            f = v[np.isfinite(v)] if np.issubdtype(v.dtype, np.floating) else v
            rng = f"[{f.min():.4g}, {f.max():.4g}]" if f.size else "[all NaN]"
            return f"{name:18s} {str(v.dtype):8s} {str(v.shape):22s} {rng}"
        return f"{name:18s} {str(v.dtype):8s} {str(v.shape):22s}"
    return f"{name:18s} {type(v).__name__}"


@click.command()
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

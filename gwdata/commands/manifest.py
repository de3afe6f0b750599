"""``gwdata manifest merge|verify``: join partition outputs, check checksums."""

from __future__ import annotations

import sys

import click

@click.group()
def manifest():
    """Manifest tools."""


@manifest.command("merge")
@click.argument("parts", nargs=-1, required=True, type=click.Path(exists=True))
@click.option("--out", required=True, type=click.Path(file_okay=False), help="Folder of the merged manifest.")
def manifest_merge(parts, out):
    """Join dataset folders, such as --partition outputs, into one manifest, checking every checksum."""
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

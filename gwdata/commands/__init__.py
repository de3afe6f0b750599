"""The ``gwdata`` command line: one click group, one module per command (installed as the console script).

Errors print as one line (which file, what is wrong) with a non-zero exit code; ``--debug`` shows tracebacks.

A command lives in its own module here and is listed in :data:`BUILTIN`. Commands implemented outside the data
package (the model's ``train`` and ``evaluate``, in gwmodel) are registered under the ``gwdata.commands``
entry-point group in pyproject.toml, so that gwdata itself never imports gwmodel. Both kinds are imported only
when used, so ``gwdata --help`` and the data commands stay fast and free of torch.
"""

from __future__ import annotations

import importlib
import sys
from importlib.metadata import entry_points

import click

from ..errors import GwdataError

# command name -> "module:attribute" inside this package
BUILTIN = {
    "convert": "convert:convert",
    "inspect": "inspect:inspect",
    "synth": "synth:synth",
    "manifest": "manifest:manifest",
    "mix": "mix:mix",
}
ENTRY_POINT_GROUP = "gwdata.commands"


def _plugins() -> dict:
    return {ep.name: ep for ep in entry_points(group=ENTRY_POINT_GROUP)}


class _Group(click.Group):
    def list_commands(self, ctx):
        return sorted(set(BUILTIN) | set(_plugins()))

    def get_command(self, ctx, name):
        if name in BUILTIN:
            module, attr = BUILTIN[name].split(":")
            return getattr(importlib.import_module(f"{__name__}.{module}"), attr)
        ep = _plugins().get(name)
        return ep.load() if ep is not None else None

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
    """gwdata: convert driving datasets into geometry-checked webdataset clips and mix them for training."""
    ctx.ensure_object(dict)["debug"] = debug


def main():
    try:
        cli(obj={})
    except BrokenPipeError:  # e.g. `gwdata inspect DIR | head`: the reader left, nothing to report
        sys.stderr.close()
        sys.exit(0)

"""The ``gwdata`` command line: one click group, one module per command (installed as the console script).

Exit codes: 0 success; 1 the command ran and reports a failure (failed scenes, checksum mismatches); 2 a user
error, printed as one line naming the file and what is wrong (gwdata's own errors, missing or unreadable files,
a full disk, bad option values); 3 a bug in gwdata: the traceback and a line asking for a report. ``--debug``
shows the traceback for every error.

A command lives in its own module here and is listed in :data:`BUILTIN`. Commands implemented outside the data
package (the model's, in gwmodel) are registered under the ``gwdata.commands``
entry-point group in pyproject.toml, so that gwdata itself never imports gwmodel. Both kinds are imported only
when used, so ``gwdata --help`` and the data commands stay fast and free of torch.
"""

from __future__ import annotations

import errno
import importlib
import sys
import traceback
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
    "demo": "demo:demo",
    "validate": "validate:validate",
    "view": "view:view",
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
        except (click.exceptions.ClickException, click.exceptions.Exit, click.exceptions.Abort, BrokenPipeError):
            raise  # click reports usage errors itself; main() handles a closed pipe
        except Exception as e:
            debug = bool(ctx.obj and ctx.obj.get("debug"))
            code, line = _classify(e)
            if debug or code == EXIT_BUG:
                traceback.print_exc(file=sys.stderr)
            click.echo(line, err=True)
            sys.exit(code)


#: exit codes: 1 the command ran and reports a failure (e.g. scenes failed, checksums differ); 2 a user error
#: (bad input, missing file, bad option value; one line); 3 a bug in gwdata (traceback and a line asking for a
#: report). click's own usage errors also exit 2.
EXIT_USER, EXIT_BUG = 2, 3

# OSErrors that come from the user's files or machine, not from the code: the file's name and the reason suffice.
# (EXDEV, EBADF, EINVAL and the like are left out: they come from how gwdata uses the file system.)
_USER_ERRNOS = {getattr(errno, n) for n in ("ENOENT", "EACCES", "EPERM", "ENOSPC", "EDQUOT", "EROFS", "EISDIR",
                                            "ENOTDIR", "EEXIST", "ENAMETOOLONG", "EIO") if hasattr(errno, n)}


def _classify(e: Exception) -> tuple:
    """(exit code, the one line to print) for an exception that reached the command line."""
    if isinstance(e, GwdataError):
        return EXIT_USER, f"error: {e}"
    if isinstance(e, OSError) and e.errno in _USER_ERRNOS:
        names = " -> ".join(str(f) for f in (e.filename, e.filename2) if f is not None)
        return EXIT_USER, f"error: {names + ': ' if names else ''}{e.strerror or e}"
    return EXIT_BUG, (f"error: {type(e).__name__}: {e}\n"
                      f"This is a bug in gwdata, not a problem with your data or options: please report it with "
                      f"the traceback above and the command you ran.")


@click.group(cls=_Group)
@click.option("--debug", is_flag=True, help="Show the full traceback of every error.")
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

"""``gwdata validate PATH``: prove converted geometry is right and draw a report (registered in gwdata.commands).

Exit codes: 0 every check passed (warnings allowed unless --strict); 1 a check failed (the summary names the
clips and the check; a corrupted byte is a failed integrity check); 2 PATH cannot be read at all (no manifest,
an unknown schema); 3 an internal error (a bug in the validator), printed with its traceback.
"""

from __future__ import annotations

import json
import sys
import traceback
from pathlib import Path

import click


@click.command("validate")
@click.argument("path", type=click.Path())
@click.option("--report", "report_dir", type=click.Path(file_okay=False), default=None,
              help="Folder for summary.json and report.html [default: ./validate-<dataset name>/].")
@click.option("--clips", type=click.IntRange(min=1), default=None,
              help="Quick check: N clips per source, sampled with --seed; only the shards holding them are hashed "
                   "(their members' CRC32s are checked on read). Default: every shard and every clip.")
@click.option("--seed", default=0, show_default=True, type=click.IntRange(min=0), help="Seed of --clips sampling.")
@click.option("--workers", type=click.IntRange(min=1), default=None,
              help="Processes checking clips in parallel [default: all CPUs].")
@click.option("--strict", is_flag=True, help="Warnings fail too (a figure near its threshold, data flagged "
                                             "unavailable, too little signal for a verdict, a scene whose "
                                             "alignment disagrees with its camera's pool); a check that cannot "
                                             "judge at the image size ('not judged') still passes.")
@click.option("--json", "as_json", is_flag=True,
              help="Also print summary.json to stdout (the text summary then goes to stderr).")
@click.option("--progress/--no-progress", default=True, show_default=True, help="Progress bars on stderr.")
def validate(path, report_dir, clips, seed, workers, strict, as_json, progress):
    """Validate converted datasets from the clips alone: integrity, schema, values and geometry across frames.

    PATH is a dataset folder or its manifest.json, a mix manifest (each source is validated and the sources must
    agree on the clip format), or a folder holding several datasets. Thresholds per depth kind (sparse LiDAR,
    dense) are listed in docs/validation.md and in report.html.
    """
    from ..errors import GwdataError
    from ..validate import report, runner

    try:
        run = runner.validate(path, clips=clips, seed=seed, workers=workers, strict=strict, progress=progress)
        folder = Path(report_dir) if report_dir else Path(f"validate-{run.name}")
        summary = report.write_report(run, folder)
    except GwdataError as e:
        click.echo(f"error: {e}", err=True)
        sys.exit(2)
    except Exception:  # anything else is a bug in the validator, not a verdict on the data
        click.echo("internal error in gwdata validate (please report it):\n" + traceback.format_exc(), err=True)
        sys.exit(3)
    click.echo(report.text_summary(summary), err=as_json)
    click.echo(f"report: {folder / 'report.html'} (summary: {folder / 'summary.json'})", err=as_json)
    if as_json:
        click.echo(json.dumps(summary, sort_keys=False))
    sys.exit(summary["exit_code"])

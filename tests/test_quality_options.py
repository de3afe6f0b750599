"""Contradictory or impossible conversion options are refused at start-up with one line (issue 11, item 1).

Before, ``--min-depth 200 --max-depth 150`` was accepted and every depth and point array came out zero while
``available.depth`` said true.
"""

import math

import pytest
from click.testing import CliRunner

from cli import cli
from gwdata.assembly import ClipOptions
from gwdata.errors import GwdataError


@pytest.mark.parametrize("kw, words", [
    (dict(min_depth=200.0, max_depth=150.0), "--min-depth 200 m is not below --max-depth 150 m"),
    (dict(min_depth=5.0, max_depth=5.0), "is not below --max-depth"),
    (dict(min_depth=0.0), "--min-depth must be a positive"),
    (dict(min_depth=-1.0), "--min-depth must be a positive"),
    (dict(min_depth=math.nan), "--min-depth must be a positive"),
    (dict(max_depth=math.nan), "--max-depth must be in"),
    (dict(max_depth=300.0), "16-bit depth storage"),
    (dict(step_s=math.nan), "--step must be a positive"),
    (dict(step_s=0.0), "--step must be a positive"),
    (dict(size=(518, 294), native_res=True), "--size and --native-res exclude each other"),
    (dict(width=10), "at least 14"),
    (dict(size=(518, 8)), "at least 14"),
    (dict(stride=0), "--stride >= 1"),
])
def test_contradictory_clip_options_are_refused(kw, words):
    with pytest.raises(GwdataError) as e:
        ClipOptions(**kw)
    assert words in str(e.value) and len(str(e.value).splitlines()) == 1


def test_sensible_options_pass():
    o = ClipOptions(min_depth=0.5, max_depth=80.0, size=(224, 126))
    assert (o.min_depth, o.max_depth, o.size) == (0.5, 80.0, (224, 126))


@pytest.mark.parametrize("args, words", [
    (["--min-depth", "200"], "--min-depth 200 m is not below --max-depth 150 m"),
    (["--min-depth", "20", "--max-depth", "10"], "--min-depth 20 m is not below --max-depth 10 m"),
    (["--overwrite", "--retry-failed"], "exclude each other"),
])
def test_cli_refuses_before_touching_anything(tmp_path, args, words):
    out = tmp_path / "out"
    res = CliRunner().invoke(cli, ["convert", "paralleldomain", "--root", str(tmp_path), "--out", str(out),
                                   "--no-progress", *args], obj={})
    assert res.exit_code == 2, res.output
    lines = [x for x in res.output.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and words in lines[0], res.output
    assert not out.exists()  # refused at start-up: no output folder, no scene read

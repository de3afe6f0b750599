"""The README cannot drift from the CLI: every `gwdata ...` command it shows exists and its options parse.

Commands that cannot run here (real --root paths, torchrun on 8 GPUs, SLURM) are only parsed, not run; the demo
command is run for real in tests/test_demo.py.
"""

import re
import shlex
from pathlib import Path

import click
import pytest

from gwdata.commands import cli

README = Path(__file__).resolve().parents[1] / "README.md"


def readme_blocks() -> list:
    """The README's fenced shell blocks, as text."""
    # each fence pair is matched whole, so the closing fence of a python block never opens a "shell" block
    blocks = re.findall(r"^```(\w*)\n(.*?)^```", README.read_text(), flags=re.S | re.M)
    return [text for lang, text in blocks if lang in ("", "bash", "sh", "shell", "console")]


def readme_commands() -> list:
    """Every `gwdata ...` invocation in the README's shell blocks, as argument lists (after `gwdata`)."""
    found = []
    for block in readme_blocks():
        text = re.sub(r"\\\n", " ", block)  # continuation lines
        for line in text.splitlines():
            line = line.split(" #", 1)[0].strip()
            if line.startswith("#"):
                continue
            for part in re.split(r"&&|\|\||;|\|", line):
                words = shlex.split(part.strip())
                if "gwdata" in words:
                    found.append(words[words.index("gwdata") + 1:])
    return found


def parse_against_cli(args: list) -> click.Command:
    """Walk the click tree along ``args`` and parse the leaf's options without running it or checking paths."""
    cmd, ctx = cli, cli.make_context("gwdata", [], resilient_parsing=True)
    rest = list(args)
    while isinstance(cmd, click.Group):
        assert rest, f"`gwdata {' '.join(args)}` names no subcommand"
        name = rest.pop(0)
        sub = cmd.get_command(ctx, name)
        assert sub is not None, f"README names `gwdata {' '.join(args[:len(args) - len(rest)])}`, which does not exist"
        ctx = sub.make_context(name, [], parent=ctx, resilient_parsing=True)
        cmd = sub
    ctx.resilient_parsing = False  # unknown options must fail now
    parser = cmd.make_parser(ctx)
    try:
        opts, positional, _ = parser.parse_args(list(rest))
    except click.UsageError as e:
        pytest.fail(f"`gwdata {' '.join(args)}`: {e.format_message()}")
    n_args = [p for p in cmd.params if isinstance(p, click.Argument)]
    if not any(p.nargs == -1 for p in n_args):
        assert len(positional) <= sum(p.nargs for p in n_args), f"`gwdata {' '.join(args)}`: extra arguments"
    # the parser leaves an unset marker (not a string or tuple of strings) for what the line does not give
    missing = [p.name for p in cmd.params if p.required and not (isinstance(opts.get(p.name), (str, tuple, list))
                                                                  and opts.get(p.name) != ())]
    assert not missing, f"`gwdata {' '.join(args)}` lacks required {missing}"
    return cmd


def test_readme_shows_commands():
    cmds = readme_commands()
    names = {c[0] for c in cmds if c}
    for required in ("demo", "convert", "mix", "validate", "train", "evaluate", "manifest"):
        assert required in names, f"the README shows no `gwdata {required}`"


@pytest.mark.parametrize("args", readme_commands(), ids=lambda a: " ".join(a)[:60])
def test_readme_command_parses(args):
    parse_against_cli(args)


def test_the_checker_refuses_drift():
    with pytest.raises(AssertionError):
        parse_against_cli(["no-such-command"])
    with pytest.raises(pytest.fail.Exception):
        parse_against_cli(["mix", "--no-such-option", "x"])
    with pytest.raises(AssertionError):
        parse_against_cli(["manifest", "verify"])  # PATH missing

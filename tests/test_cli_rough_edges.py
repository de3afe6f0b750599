"""What a new user meets first: help texts that name every default, command lists with whole summaries, and the
small CLI rules (exit codes, paths, the order of messages)."""

import re

import click
import pytest
from click.testing import CliRunner

from gwdata.commands import cli


def _commands(cmd=cli, path=()):
    """(path, command) of every leaf command and group, plugins included."""
    yield path, cmd
    if isinstance(cmd, click.Group):
        ctx = click.Context(cmd)
        for name in cmd.list_commands(ctx):
            yield from _commands(cmd.get_command(ctx, name), path + (name,))


def test_every_option_help_names_its_default():
    missing = []
    for path, cmd in _commands():
        for p in cmd.params:
            if isinstance(p, click.Option) and not p.is_flag and not p.required and not p.show_default \
                    and "default" not in (p.help or "").lower():
                missing.append(f"gwdata {' '.join(path)} {p.opts[0]}")
    assert not missing, missing
    assert {"train", "evaluate", "convert", "synth"} <= {p[0] for p, _ in _commands() if p}


def test_train_help_gives_the_presets_real_figures():
    from gwmodel.config import PRESETS, preset

    text = " ".join(CliRunner().invoke(cli, ["train", "--help"], terminal_width=10000).output.split())
    for name in PRESETS:
        t, o = preset(name).train, preset(name).optim
        steps = {t.steps_stage1, t.steps_world, t.steps_plan, t.steps_stage3}
        want = f"{name} {t.steps_stage1}" if len(steps) == 1 else \
            f"{name} {t.steps_stage1} / {t.steps_world} / {t.steps_plan} / {t.steps_stage3}"
        assert want in text, want
        for opt, v in (("--batch-size", t.batch_size), ("--ckpt-every", t.ckpt_every), ("--log-every", t.log_every),
                       ("--grad-accum", t.grad_accum)):
            seg = text.split(f"{opt} INTEGER RANGE", 1)[1].split("--", 1)[0]
            assert f"{name} {v}" in seg, (opt, name)
    assert "paper 23000 / 47000 / 32000 / 64000 for stages 1 / 2-world / 2-plan / 3" in text
    assert "paper 1e-4 / 1e-4 / 1e-4 / 1e-5 for stages 1 / 2-world / 2-plan / 3" in text


def test_synth_scale_help_matches_the_writer_defaults():
    from gwdata.synth.native import DEFAULT_SCALES

    text = " ".join(CliRunner().invoke(cli, ["synth", "--help"], terminal_width=10000).output.split())
    assert "default: " + ", ".join(f"{s} {v:g}" for s, v in DEFAULT_SCALES.items()) in text


def test_no_command_summary_is_cut_inside_a_sentence():
    for path, cmd in _commands():
        if not path:
            continue
        short = cmd.get_short_help_str(limit=10000)
        assert short.count("(") == short.count(")"), (path, short)
        assert not re.search(r"\b(e\.g|i\.e|etc|vs)\.$", short), (path, short)


def test_inspect_exits_1_on_a_corrupt_clip(tmp_path):
    import gwdata
    from tests.clipfactory import write_toy_dataset

    write_toy_dataset(tmp_path, n_clips=2, max_clips=2)
    row = gwdata.open_dataset(tmp_path).index.slice(1, 1).to_pylist()[0]
    shard = tmp_path / row["shard"]
    data = bytearray(shard.read_bytes())
    data[row["member_offsets"][row["member_names"].index("f3.jpg")] + 10] ^= 1
    shard.write_bytes(bytes(data))
    assert CliRunner().invoke(cli, ["inspect", str(tmp_path), "--clip", "0"]).exit_code == 0
    r = CliRunner().invoke(cli, ["inspect", str(tmp_path), "--clip", "1"])
    assert r.exit_code == 1, r.output
    assert r.output.strip().splitlines()[-1].startswith("error: ") and "frame 3: tar member" in r.output


@pytest.mark.parametrize("source", ["paralleldomain", "realdrivesim"])
def test_an_empty_root_is_refused_before_any_startup_note(source, tmp_path):
    (tmp_path / "raw").mkdir()
    r = CliRunner().invoke(cli, ["convert", source, "--root", str(tmp_path / "raw"), "--out", str(tmp_path / "out"),
                                 "--no-progress"])
    assert r.exit_code == 2
    assert r.output.splitlines() == [f"error: {tmp_path / 'raw'}: no scenes to convert (check --root, --split and "
                                     "filters)"]


def test_overwriting_another_sources_dataset_says_first_what_it_replaces(tiny_mix, tmp_path):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(tiny_mix.datasets["openscene"], out)
    args = ["convert", "nuscenes", "--root", str(tiny_mix.raw["nuscenes"]), "--out", str(out), "--size", "112x56",
            "--workers", "1", "--no-progress"]
    r = CliRunner().invoke(cli, args)
    # an occupied --out is refused before the source's start-up line (its table summary)
    assert r.exit_code == 2 and len(r.output.splitlines()) == 1, r.output
    assert "already holds a conversion of openscene/mini" in r.output
    r = CliRunner().invoke(cli, args + ["--overwrite"])
    assert r.exit_code == 0, r.output
    first = r.output.splitlines()[0]
    assert first.startswith(f"--overwrite: {out} holds a conversion of openscene/mini, all scenes (no partition); "
                            "replacing its 13 clips in 1 shards (") and " MiB: " in first
    assert r.output.splitlines()[1].startswith("nuScenes ")  # then the source's start-up line

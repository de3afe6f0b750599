"""CLI skeleton: help, inspect, manifest tools, one-line errors."""

import errno

from click.testing import CliRunner

from cli import cli
from gwdata.errors import GwdataError
from tests.clipfactory import write_toy_dataset


def test_help_lists_commands_and_sources():
    r = CliRunner().invoke(cli, ["--help"])
    assert r.exit_code == 0
    for cmd in ("convert", "inspect", "manifest"):
        assert cmd in r.output
    r = CliRunner().invoke(cli, ["convert", "--help"])
    assert r.exit_code == 0
    for source in ("openscene", "nuscenes", "paralleldomain", "realdrivesim"):
        assert source in r.output


def test_inspect_prints_summary_and_clip(tmp_path):
    write_toy_dataset(tmp_path, n_clips=3)
    r = CliRunner().invoke(cli, ["inspect", str(tmp_path)])
    assert r.exit_code == 0, r.output
    assert "toy / train: 3 clips" in r.output
    for key in ("images", "depth", "points", "rel_pose", "pose_enc", "agents.boxes", "ego_status"):
        assert key in r.output
    assert "(8, 28, 42, 3)" in r.output


def test_manifest_verify(tmp_path):
    write_toy_dataset(tmp_path, n_clips=3)
    r = CliRunner().invoke(cli, ["manifest", "verify", str(tmp_path)])
    assert r.exit_code == 0 and "all checksums match" in r.output
    shard = next((tmp_path / "shards").iterdir())
    shard.write_bytes(shard.read_bytes()[:-1024])
    r = CliRunner().invoke(cli, ["manifest", "verify", str(tmp_path)])
    assert r.exit_code == 1 and shard.name in r.output


def test_errors_are_one_line(tmp_path):
    r = CliRunner().invoke(cli, ["inspect", str(tmp_path)])
    assert r.exit_code == 2
    assert r.stderr.strip().startswith("error:") and "manifest.json" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_synth_then_convert_as_the_readme_says(tmp_path):
    runner = CliRunner()
    r = runner.invoke(cli, ["synth", "realdrivesim", "--out", str(tmp_path / "raw"), "--scenes", "1",
                            "--scale", "0.0625"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(cli, ["convert", "realdrivesim", "--root", str(tmp_path / "raw"), "--out", str(tmp_path / "out"),
                            "--width", "112", "--workers", "1", "--no-progress"])
    assert r.exit_code == 0, r.output
    r = runner.invoke(cli, ["inspect", str(tmp_path / "out")])
    assert r.exit_code == 0 and "realdrivesim / all" in r.output and "(8, 56, 112, 3)" in r.output


# --------------------------------------------------------------------------------------------------------------
# Which errors are the user's (one line, exit 2) and which are bugs (traceback, exit 3)


def _raise_from_open_dataset(monkeypatch, exc):
    import gwdata

    def boom(*a, **k):
        raise exc
    monkeypatch.setattr(gwdata, "open_dataset", boom)


def test_a_programming_error_is_reported_as_a_bug(tmp_path, monkeypatch):
    write_toy_dataset(tmp_path, n_clips=1)
    for exc in (ValueError("bad shape"), KeyError("images"), OSError(errno.EBADF, "Bad file descriptor")):
        _raise_from_open_dataset(monkeypatch, exc)
        r = CliRunner().invoke(cli, ["inspect", str(tmp_path)])
        assert r.exit_code == 3, (exc, r.output)
        assert "Traceback (most recent call last)" in r.stderr and type(exc).__name__ in r.stderr
        assert "bug in gwdata" in r.stderr.strip().splitlines()[-1]


def test_user_errors_are_one_line_and_debug_shows_the_traceback(tmp_path, monkeypatch):
    write_toy_dataset(tmp_path, n_clips=1)
    missing = tmp_path / "shards" / "gone.tar"
    cases = [(GwdataError("clip index has 3 rows", tmp_path / "index.parquet"), "index.parquet: clip index"),
             (FileNotFoundError(errno.ENOENT, "No such file or directory", str(missing)), str(missing)),
             (OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "x.tar")), "No space left")]
    for exc, needle in cases:
        _raise_from_open_dataset(monkeypatch, exc)
        r = CliRunner().invoke(cli, ["inspect", str(tmp_path)])
        assert r.exit_code == 2, r.output
        assert r.stderr.strip().splitlines() == [r.stderr.strip()] and needle in r.stderr
        assert r.stderr.startswith("error: ")
        r = CliRunner().invoke(cli, ["--debug", "inspect", str(tmp_path)])
        assert r.exit_code == 2 and "Traceback (most recent call last)" in r.stderr and needle in r.stderr
        assert "bug" not in r.stderr


def test_exit_codes_are_documented():
    import gwdata.commands as commands
    doc = commands.__doc__
    assert commands.EXIT_USER == 2 and commands.EXIT_BUG == 3
    assert "2 a user" in " ".join(doc.split()) and "3 a bug" in " ".join(doc.split())


# --------------------------------------------------------------------------------------------------------------
# inspect of a mix manifest


def test_inspect_shows_a_mix_manifest(tmp_path):
    from gwdata import mix as M
    write_toy_dataset(tmp_path / "a", n_clips=6, source="a")
    write_toy_dataset(tmp_path / "b", n_clips=2, source="b")
    out = tmp_path / "recipes" / "ab.mix.json"
    M.write_mix([tmp_path / "a", tmp_path / "b"], "3:1", out, seed=5)
    r = CliRunner().invoke(cli, ["inspect", str(out)])
    assert r.exit_code == 0, r.output
    text = r.output
    assert "2 sources" in text and "seed 5" in text and "epoch 8 clips" in text
    assert "../a/manifest.json  (unchanged)" in text and "../b/manifest.json  (unchanged)" in text
    lines = {ln.split()[0]: ln.split() for ln in text.splitlines() if ln.startswith("  a ") or ln.startswith("  b ")}
    # source, clips, weight, exact weight, clips per epoch, use per epoch (the plan's columns)
    assert lines["a"][1:5] == ["6", "0.75", "3/4", "6"] and "exactly one pass" in " ".join(lines["a"])
    assert lines["b"][1:5] == ["2", "0.25", "1/4", "2"]
    assert "ratio 3:1 (period 4)" in text and "loader:" in text
    r = CliRunner().invoke(cli, ["inspect", str(out), "--world-size", "3", "--batch-size", "2"])
    assert r.exit_code == 0 and "world size 3 x batch 2 = 6: 2 batches per rank" in r.output
    M.write_mix([tmp_path / "a", tmp_path / "b"], "1:1", out, epoch_clips=8)  # b repeats twice per epoch
    assert "repeats 2.00x" in CliRunner().invoke(cli, ["inspect", str(out)]).output
    write_toy_dataset(tmp_path / "b", n_clips=3, source="b")  # a source changed since the mix was written
    r = CliRunner().invoke(cli, ["inspect", str(out)])
    assert r.exit_code == 1 and "../b/manifest.json  (CHANGED since the mix was written" in r.output


# --------------------------------------------------------------------------------------------------------------
# Per-source help of --split and --cameras


def _option_help(source, option):
    from gwdata.commands.convert import convert as convert_group
    cmd = convert_group.get_command(None, source)
    return " ".join(next(p for p in cmd.params if p.name == option).help.split())


def test_split_and_cameras_help_name_each_sources_default():
    from gwdata.sources import get_source
    from gwdata.sources.nuscenes import _parse_cameras as nuscenes_cameras
    from gwdata.sources.openscene import parse_cameras as openscene_cameras
    picked = {"openscene": openscene_cameras(None)[0], "nuscenes": nuscenes_cameras(None)[0],
              "paralleldomain": "yaw-0", "realdrivesim": "CS_FRONT"}
    for source, camera in picked.items():
        assert get_source(source).info.default_camera == camera
        cams, split = _option_help(source, "cameras"), _option_help(source, "split")
        assert "default" in cams and camera in cams.split("default", 1)[1], (source, cams)
        assert "(default: " in split and "source-specific" not in split, (source, split)
    assert "the only split there" in _option_help("openscene", "split")
    assert "every scene of the --version" in _option_help("nuscenes", "split")
    assert "default: all" in _option_help("paralleldomain", "split")
    assert "every batch" in _option_help("realdrivesim", "split")


def test_hand_edited_manifests_are_user_errors_not_bugs(tmp_path):
    import json
    write_toy_dataset(tmp_path, n_clips=2)
    mf = tmp_path / "manifest.json"
    doc = json.loads(mf.read_text())
    for k in ("totals", "converter", "options_hash"):  # informative fields: inspect still works
        doc.pop(k)
    mf.write_text(json.dumps(doc))
    r = CliRunner().invoke(cli, ["inspect", str(tmp_path)])
    assert r.exit_code == 0 and "toy / train: 2 clips" in r.output, r.output
    del doc["shards"][0]["sha256"]
    mf.write_text(json.dumps(doc))
    for args in (["inspect", str(tmp_path)], ["manifest", "verify", str(tmp_path)]):
        r = CliRunner().invoke(cli, args)
        assert r.exit_code == 2 and "shard entry 0" in r.stderr and len(r.stderr.strip().splitlines()) == 1

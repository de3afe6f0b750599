"""CLI skeleton: help, inspect, manifest tools, one-line errors."""

from click.testing import CliRunner

from cli import cli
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

"""`gwdata validate`: clean synthetic conversions pass; each converter fault, made at its real origin (the raw
tables, the world, or a patched converter), is flagged by the check meant to catch it; the CLI's exit codes,
report files, sampling and mix handling.

Fixtures: nuScenes CAM_FRONT at 518 wide from the world placed at UTM-like coordinates (20 keyframes: the clean
pass, the 25 ms camera clock fault, float32 world poses), at 224 wide (8 keyframes, the other faults), and small
dense ParallelDomain scenes (clean; millimetre depth). Faults in the raw tables edit a hard-linked
copy of the clean raw dataset (tables are rewritten, never written through a link).
"""

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from gwdata import geometry
from gwdata.assembly import ClipOptions, StreamAssembler
from gwdata.commands import cli
from gwdata.convert import convert
from gwdata.synth import World
from gwdata.synth.world import UTM_START_XY
from gwdata.validate import validate
from gwdata.validate.report import summary_dict, text_summary, write_report

pytest.importorskip("nuscenes")

NS_OPTS = {"split": None, "cameras": "CAM_FRONT", "version": "v1.0-mini", "can_bus": None, "lidar_sweeps": 0}
CAMERA_OFFSET_US = 25_000  # nuScenes-typical camera/LiDAR clock offset


def _write_ns(root, world, t0, n, scale, cameras=("CAM_FRONT",)):
    from gwdata.synth.nuscenes_writer import SceneSpec, write_nuscenes
    return write_nuscenes(root, world, scenes=[SceneSpec("scene-0001", t0, n)], scale=scale, cameras=list(cameras),
                          radar=False, lidar_sweeps=0, camera_sweeps=0, workers=2)


def _convert(raw, out, width, workers=2, camera="CAM_FRONT", refused=False):
    s = convert("nuscenes", str(raw), out, ClipOptions(n_obs=2, n_fut=2, width=width),
                dict(NS_OPTS, cameras=camera), workers=workers, progress=False, echo=lambda *a: None)
    if refused:
        return s
    assert s.manifest is not None and not s.errors, s.lines()
    return out


def _edited_copy(src, dst, edit):
    """A copy of raw nuScenes ``src`` (blobs hard-linked) whose tables ``edit(tables)`` changes in place."""
    shutil.copytree(src, dst, copy_function=os.link)
    folder = Path(dst) / "v1.0-mini"
    names = ("sample_data", "ego_pose", "calibrated_sensor", "sensor")
    tables = {n: json.loads((folder / f"{n}.json").read_text()) for n in names}
    edit(tables)
    for n in names:
        p = folder / f"{n}.json"
        p.unlink()  # never write through a hard link into the clean copy
        p.write_text(json.dumps(tables[n]))
    return dst


def _camera_rows(tables, channel="CAM_FRONT"):
    sensor = {r["token"]: r["channel"] for r in tables["sensor"]}
    cs = [r for r in tables["calibrated_sensor"] if sensor[r["sensor_token"]] == channel]
    cs_tokens = {r["token"] for r in cs}
    return cs, [r for r in tables["sample_data"] if r["calibrated_sensor_token"] in cs_tokens]


def _run(path, **kw):
    kw.setdefault("workers", 2)
    return validate(path, progress=False, **kw)


def _status(run, check, source=0):
    return run.sources[source].result.checks[check].status


def _failed(run):
    return {k for s in run.sources for k, c in s.result.checks.items() if c.status == "fail"}


# ------------------------------------------------------------------------------------------------ fixtures


@pytest.fixture(scope="module")
def ns518(tmp_path_factory):
    """The world at UTM-like coordinates (~4e6 m) written at 518 wide: its clean conversion, and the same raw data
    with the camera clock 25 ms late (its ego poses follow the wrong time)."""
    base = tmp_path_factory.mktemp("validate518")
    world = World(seed=0, duration_s=40.0, start_xy=UTM_START_XY)
    info = _write_ns(base / "raw", world, 3.0, 20, 0.33)
    origin = info["time_origin_us"]

    def late_camera(tables):
        _, rows = _camera_rows(tables)
        poses = {r["token"]: r for r in tables["ego_pose"]}
        for r in rows:  # the image was taken at the old time; the tables now say 25 ms later
            r["timestamp"] += CAMERA_OFFSET_US
            p = poses[r["ego_pose_token"]]
            p["timestamp"] = r["timestamp"]
            T = world.T_world_ego((r["timestamp"] - origin) * 1e-6)
            p["translation"] = [float(x) for x in T[:3, 3]]
            p["rotation"] = [float(x) for x in geometry.matrix_to_quat_wxyz(T[:3, :3])]

    late = _edited_copy(base / "raw", base / "raw_late", late_camera)
    return {"raw": base / "raw", "base": base, "clean": _convert(base / "raw", base / "clean", 518),
            "late": _convert(late, base / "late", 518)}


@pytest.fixture(scope="module")
def ns224(tmp_path_factory, world):
    base = tmp_path_factory.mktemp("validate224")
    _write_ns(base / "raw", world, 8.0, 8, 0.14, cameras=("CAM_FRONT", "CAM_FRONT_LEFT"))
    return {"raw": base / "raw", "base": base, "clean": _convert(base / "raw", base / "clean", 224)}


@pytest.fixture(scope="module")
def clean518(ns518):
    return _run(ns518["clean"])


# ------------------------------------------------------------------------------------------------ clean data


def test_clean_lidar_passes_with_margin(clean518):
    run = clean518
    src = run.sources[0]
    assert src.depth_kind == "lidar" and src.result.clips == 17
    assert not _failed(run), text_summary(write_report(run, src.manifest_path + ".report"))
    for name, c in src.result.checks.items():
        if c.threshold is not None and c.worst is not None and name != "geometry.alignment":
            assert c.margin() > 1.0, (name, c.worst, c.threshold)
    est = src.alignment["scene-0001/CAM_FRONT"]
    # the correct clip peaks near zero time offset, well inside the 15 ms threshold
    assert abs(est.time_offset) < 0.012 and est.contrast > 2.0  # under the 0.8 warning line
    assert run.exit_code == 0


def test_camera_clock_25ms_late_is_caught_by_alignment(ns518, clean518):
    run = _run(ns518["late"])
    assert _failed(run) == {"geometry.alignment"}, text_summary(write_report(run, str(ns518["late"]) + ".rep"))
    late = run.sources[0].alignment["scene-0001/CAM_FRONT"]
    clean = clean518.sources[0].alignment["scene-0001/CAM_FRONT"]
    # the depth now belongs to a camera ~25 ms later than its image: the estimate moves by about that much
    assert late.time_ci[0] > 0.01 and late.time_beats_zero >= 0.95
    assert 0.015 < late.time_offset - clean.time_offset < 0.04
    assert run.exit_code == 1


def test_clean_dense_passes(tmp_path, world):
    from gwdata.synth.dgp_writer import write_paralleldomain
    write_paralleldomain(str(tmp_path / "raw"), world, scenes=[{"t0": 2.0, "n_frames": 20}], scale=0.35)
    s = convert("paralleldomain", str(tmp_path / "raw"), tmp_path / "pd", ClipOptions(n_obs=2, n_fut=2, width=224),
                {"split": None, "cameras": None}, workers=1, progress=False, echo=lambda *a: None)
    assert s.manifest is not None
    run = _run(tmp_path / "pd")
    src = run.sources[0]
    assert src.depth_kind == "dense" and run.status == "pass", text_summary(write_report(run, tmp_path / "r"))
    est = next(iter(src.alignment.values()))
    assert abs(est.zoom) < 0.002 and max(abs(v) for v in est.shift) < 0.25


# ------------------------------------------------------------------------------------------------ raw faults


def _quat_xyzw(q):
    return [q[1], q[2], q[3], q[0]]


def _calibration_fault(ns224, fault, camera):
    def edit(tables):
        cs, _ = _camera_rows(tables, camera)
        for r in cs:
            q = r["rotation"]
            r["rotation"] = _quat_xyzw(q) if fault == "quaternion_order" else [q[0], -q[1], -q[2], -q[3]]

    return _edited_copy(ns224["raw"], ns224["base"] / f"raw_{fault}_{camera}", edit)


def test_transposed_extrinsic_fails_camera_mounting(ns224):
    raw = _calibration_fault(ns224, "transposed", "CAM_FRONT")
    run = _run(_convert(raw, ns224["base"] / "transposed", 224))
    assert "values.camera_mounting" in _failed(run)
    assert run.exit_code == 1


def test_calibration_quaternion_order_is_refused_by_the_converter(ns224):
    # An exactly axis-aligned front camera's quaternion (0.5, -0.5, 0.5, -0.5) read in the wrong order is -q, the
    # same rotation: nothing to catch there. On the 55-degree front-left camera the swapped order tilts the camera
    # 55 degrees and no LiDAR return lands in the image: the converter refuses the scene and names the likely cause
    raw = _calibration_fault(ns224, "quaternion_order", "CAM_FRONT_LEFT")
    s = _convert(raw, ns224["base"] / "quat_order", 224, camera="CAM_FRONT_LEFT", refused=True)
    assert s.manifest is None and any("calibration" in e for e in s.errors), s.lines()


def test_ego_pose_quaternion_order_fails_heading(ns224):
    def edit(tables):
        for r in tables["ego_pose"]:
            r["rotation"] = _quat_xyzw(r["rotation"])

    raw = _edited_copy(ns224["raw"], ns224["base"] / "raw_egoquat", edit)
    run = _run(_convert(raw, ns224["base"] / "egoquat", 224))
    assert "geometry.chain_heading" in _failed(run), text_summary(write_report(run, ns224["base"] / "egoquat_r"))


# ------------------------------------------------------------------------------------------------ converter bugs


def test_inverted_rel_pose_fails_chain_and_warp(ns224):
    orig = geometry.relative_poses
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(geometry, "relative_poses", lambda T: geometry.invert_se3(orig(T)))
        out = _convert(ns224["raw"], ns224["base"] / "inverted", 224, workers=1)
    failed = _failed(_run(out))
    assert {"geometry.chain_rel_pose", "geometry.warp"} <= failed


def test_swapped_frames_fail_warp(ns224):
    orig = StreamAssembler._product
    swap = {3: 4, 4: 3}  # the sensor data of two adjacent keyframes trade places
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(StreamAssembler, "_product", lambda self, j: orig(self, swap.get(j, j)))
        out = _convert(ns224["raw"], ns224["base"] / "swapped", 224, workers=1)
    run = _run(out)
    assert "geometry.warp" in _failed(run)
    bad = {o[1] for o in run.sources[0].result.checks["geometry.warp"].offenders if o[0] == "fail"}
    assert bad and all(k.startswith("scene-0001_CAM_FRONT_") for k in bad)


def test_float32_world_poses_fail_heading(ns518, clean518):
    # the clean conversion of the same UTM-placed world passes the heading check (test_clean_lidar_passes...)
    assert clean518.sources[0].result.checks["geometry.chain_heading"].status == "pass"
    orig = geometry.pose_from_quat_wxyz
    with pytest.MonkeyPatch.context() as mp:  # a converter that keeps world poses in float32
        mp.setattr(geometry, "pose_from_quat_wxyz",
                   lambda q, t: orig(q, np.asarray(t, np.float64).astype(np.float32).astype(np.float64)))
        out = _convert(ns518["raw"], ns518["base"] / "f32", 518, workers=1)
    run = _run(out)
    assert "geometry.chain_heading" in _failed(run)
    assert run.sources[0].result.checks["geometry.chain_heading"].worst > np.radians(1.0)


def test_millimetre_depth_is_flagged_by_the_converter_and_reported(tmp_path, world):
    from gwdata.synth.dgp_writer import write_paralleldomain
    # scene A: one frame in millimetres (a future frame of one clip); scene B: every frame in millimetres
    write_paralleldomain(str(tmp_path / "raw"), world, scale=0.2, scenes=[
        {"name": "scene_000000", "t0": 2.0, "n_frames": 20, "depth_scale": 1000.0, "depth_scale_frames": [15]},
        {"name": "scene_000001", "t0": 9.0, "n_frames": 20, "depth_scale": 1000.0}])
    s = convert("paralleldomain", str(tmp_path / "raw"), tmp_path / "pd", ClipOptions(n_obs=2, n_fut=2, size=(112, 84)),
                {"split": None, "cameras": None}, workers=1, progress=False, echo=lambda *a: None)
    assert any("millimetres" in e for e in s.errors)  # the all-millimetre scene is refused with the likely cause
    run = _run(tmp_path / "pd")
    chk = run.sources[0].result.checks["schema.availability"]
    assert chk.status == "warn" and run.exit_code == 0
    assert any("depth[" in o[2] for o in chk.offenders) and any("failed" in o[2] for o in chk.offenders)
    assert _run(tmp_path / "pd", strict=True).exit_code == 1


# ------------------------------------------------------------------------------------------------ integrity, CLI


def test_corrupted_byte_fails_integrity_and_exits_1(ns224, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(ns224["clean"], ds)
    shard = sorted((ds / "shards").glob("*.tar"))[0]
    data = bytearray(shard.read_bytes())
    data[len(data) // 3] ^= 0x40
    shard.write_bytes(bytes(data))
    res = CliRunner().invoke(cli, ["validate", str(ds), "--report", str(tmp_path / "rep"), "--no-progress",
                                   "--workers", "1"])
    assert res.exit_code == 1, res.output
    summary = json.loads((tmp_path / "rep" / "summary.json").read_text())
    checks = summary["sources"][0]["checks"]
    assert checks["integrity.shards"]["status"] == "fail" and checks["integrity.members"]["status"] == "fail"
    assert "integrity.shards" in res.output


def test_cli_report_json_and_sampling(ns224, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    res = CliRunner().invoke(cli, ["validate", str(ns224["clean"]), "--json", "--clips", "2", "--seed", "3",
                                   "--no-progress"])
    assert res.exit_code in (0, 1), res.output
    summary = json.loads(res.stdout)
    src = summary["sources"][0]
    assert src["clips_checked"] == 2 and src["shards_hashed"] <= src["shards_total"]
    folder = tmp_path / "validate-nuscenes"
    html = (folder / "report.html").read_text()
    assert (folder / "summary.json").exists() and html.count("data:image/png;base64,") >= 4
    assert "http://" not in html and "https://" not in html and "<script" not in html  # opens offline


def test_exit_codes_2_and_3(tmp_path, ns224, monkeypatch):
    res = CliRunner().invoke(cli, ["validate", str(tmp_path), "--no-progress"])
    assert res.exit_code == 2 and "no manifest.json" in res.output
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "manifest.json").write_text(json.dumps({"schema_version": "gwdata.manifest/9"}))
    assert CliRunner().invoke(cli, ["validate", str(bad), "--no-progress"]).exit_code == 2

    import gwdata.validate.chain as chain

    def boom(*a, **k):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(chain, "check_clips", boom)
    res = CliRunner().invoke(cli, ["validate", str(ns224["clean"]), "--no-progress", "--workers", "1",
                                   "--report", str(tmp_path / "r")])
    assert res.exit_code == 3 and "Traceback" in res.output and "ZeroDivisionError" in res.output


def test_mix_manifest_validates_each_source(tiny_mix):
    run = _run(tiny_mix.mix, clips=3)
    assert len(run.sources) == 4 and {s.manifest["source"] for s in run.sources} == set(tiny_mix.datasets)
    summary = summary_dict(run)
    assert not _failed(run), text_summary(summary)
    assert run.mix["checks"]["mix.format"].status == "pass" and run.mix["checks"]["mix.sources"].status == "pass"
    assert summary["mix"]["checks"]["mix.format"]["notes"]  # depth kinds and ego origins differ between sources
    assert all(s["clips_checked"] == 3 for s in summary["sources"])

"""`gwdata convert realdrivesim` on the synthetic world written as a RealDriveSim tree (modality first).

Truth: depth re-rendered from the World at the output camera, ego poses at PD's box-bottom origin. Covers the
scene-JSON pose path and the pose-less paths (no scene JSON; a scene JSON without poses), both timing paths, a
10 Hz scene at 0.5 s steps, the far-depth cap (sky), tolerant nesting and batch prefixes, and bad inputs.
"""

import json
import os
import shutil

import numpy as np
import pytest
from click.testing import CliRunner

import gwdata
from cli import cli
from gwdata import clip as clipfmt
from tests.dgp_checks import assert_half_second_chains
from gwdata.assembly import SKIP_OBSERVED_MISSING, ClipOptions
from gwdata.convert import convert
from gwdata.sources.realdrivesim import RealDriveSimSource, discover
from gwdata.synth import World
from gwdata.synth.dgp_writer import (T_egoRA_egoBox, T_world_egobox, box_origin_motion, camera_from_clip,
                                     write_realdrivesim)
from tests.world_truth import cur_ego_truth, rel_pose_truth, rot_angle, trajectory_truth

SCALE = 0.125  # 2048x1024 -> 256x128
DEPTH_TOL = clipfmt.DEPTH_TOLERANCE_M + 1e-4  # 16-bit storage + float32 raw npz; achieved 0.0019989 m
ROUND_OFF = 1e-14  # floor for errors at float64 round-off (achieved ~2e-15), where 2x the achieved figure is noise
POSED, NO_JSON, NO_POSE, TEN_HZ = "scene_000001", "scene_000002", "scene_000003", "scene_000004"
MISSING_DEPTH, NO_CAMERA, CORRUPT = "scene_000005", "scene_000006", "scene_000007"


@pytest.fixture(scope="module")
def world():
    return World(seed=1, duration_s=40.0)


@pytest.fixture(scope="module")
def raw(tmp_path_factory, world):
    root = str(tmp_path_factory.mktemp("rds_raw"))
    info = write_realdrivesim(root, world, scale=SCALE, scenes=[
        {"name": POSED, "t0": 2.0, "poses": "scene_json", "timing": "timestamp"},   # 20 frames at 2 Hz
        {"name": NO_JSON, "t0": 12.0, "poses": "none"},
        {"name": NO_POSE, "t0": 22.0, "poses": "scene_json_no_pose", "timing": "stem", "n_frames": 8},
        {"name": TEN_HZ, "t0": 14.0, "poses": "scene_json", "timing": "stem", "n_frames": 40, "rate_hz": 10.0},
    ], first_stem_s=0.25)
    info = {s["name"]: s for s in info}
    # bad inputs: copies of the posed scene, each broken in one way
    for name in (MISSING_DEPTH, NO_CAMERA, CORRUPT):
        for mod in ("rgb/rgb", "depth", "calibration"):
            shutil.copytree(os.path.join(root, mod, POSED), os.path.join(root, mod, name))
        shutil.copytree(os.path.join(root, POSED), os.path.join(root, name))
    stems = info[POSED]["stems"]
    os.remove(os.path.join(root, "depth", MISSING_DEPTH, "CS_FRONT", f"{stems[0]}.npz"))
    (cal_path,) = [os.path.join(root, "calibration", NO_CAMERA, n)
                   for n in os.listdir(os.path.join(root, "calibration", NO_CAMERA))]
    cal = json.load(open(cal_path))
    for key in ("names", "intrinsics", "extrinsics"):
        del cal[key][0]  # CS_FRONT
    json.dump(cal, open(cal_path, "w"))
    corrupt = os.path.join(root, "depth", CORRUPT, "CS_FRONT", f"{stems[2]}.npz")
    open(corrupt, "wb").write(b"PK\x03\x04 not really a zip")
    return root, info, cal_path, corrupt


@pytest.fixture(scope="module")
def converted(raw, tmp_path_factory):
    root = raw[0]
    out = str(tmp_path_factory.mktemp("rds_out"))
    res = CliRunner().invoke(cli, ["convert", "realdrivesim", "--root", root, "--out", out, "--native-res",
                                   "--workers", "2", "--no-progress"], obj={})
    assert res.exit_code == 1, res.output  # two scenes fail on purpose
    return out, res.output


def _by_scene(out):
    ds = gwdata.open_dataset(out)
    d = {}
    for i in range(len(ds)):
        c = ds[i]
        d.setdefault(c["meta"]["scene"], []).append(c)
    return d


def _t_world(info, stems):
    return np.array([info["t_world"][info["stems"].index(s)] for s in stems])


def _worst(err, name, T_out, T_true):
    """Track the largest rotation (rad) and translation (m) errors of pose stacks in err[name + '_r' / '_t']."""
    T_out, T_true = np.asarray(T_out, np.float64), np.asarray(T_true, np.float64)
    err[name + "_r"] = max(err[name + "_r"], float(rot_angle(T_out[..., :3, :3], T_true[..., :3, :3]).max()))
    err[name + "_t"] = max(err[name + "_t"], float(np.abs(T_out[..., :3, 3] - T_true[..., :3, 3]).max()))


def test_startup_says_which_pose_case_it_found(raw, converted):
    out, output = converted
    assert "realdrivesim: 7 scenes with CS_FRONT images" in output
    assert "6 of 7 scenes have a DGP scene JSON (poses)" in output  # NO_JSON is the one without
    assert "its datums carry poses" in output


def test_scenes_convert_and_bad_inputs_are_clear_per_scene_entries(raw, converted):
    root, info, cal_path, corrupt = raw
    out, _ = converted
    by_scene = _by_scene(out)
    assert sorted(by_scene) == [POSED, NO_JSON, NO_POSE, TEN_HZ, MISSING_DEPTH, CORRUPT]  # corrupt: a frame record
    assert len(by_scene[POSED]) == 13 and len(by_scene[NO_JSON]) == 13 and len(by_scene[NO_POSE]) == 1
    assert len(by_scene[TEN_HZ]) == 5  # 40 frames at 10 Hz, 0.5 s steps: one 8-frame clip per phase
    fails = {f["scene"]: f for f in map(json.loads, open(os.path.join(out, "failures.jsonl")))}
    assert set(fails) == {NO_CAMERA, CORRUPT}
    # files are named relative to --root, as by every source
    cal_path, corrupt = os.path.relpath(cal_path, root), os.path.relpath(corrupt, root)
    assert fails[NO_CAMERA]["error"] == f"{cal_path}: calibration has no CS_FRONT entry (has: HDL_32E, HDL_64E)"
    assert fails[CORRUPT]["error"].startswith(f"{corrupt}: depth npz is corrupt")
    assert fails[CORRUPT]["kind"] == "frame" and fails[CORRUPT]["clips"]
    rec = json.load(open(os.path.join(out, ".gwdata", "done", f"{MISSING_DEPTH}.json")))
    lost = os.path.join(root, "depth", MISSING_DEPTH, "CS_FRONT", f"{info[POSED]['stems'][0]}.npz")
    assert rec["clip_skips"] == {SKIP_OBSERVED_MISSING: 1}
    assert lost in rec["skip_examples"][SKIP_OBSERVED_MISSING]
    assert any("1 of 20 frames have no depth file" in n and lost in n for n in rec["notes"])
    assert len(by_scene[MISSING_DEPTH]) == 12


def test_timing_from_timestamps_and_from_stems(raw, converted):
    info = raw[1]
    by_scene = _by_scene(converted[0])
    for name, source, step in ((POSED, "timestamp", 1), (NO_JSON, "stem", 1), (NO_POSE, "stem", 1),
                               (TEN_HZ, "stem", 5)):
        assert info[name]["time_source"] == source
        assert_half_second_chains(by_scene[name], info[name], source, step=step)
    assert by_scene[NO_JSON][0]["meta"]["timestamps_us"][0] == 250_000  # stem 025 = 0.25 s
    assert by_scene[TEN_HZ][0]["meta"]["frame_tokens"][:2] == ["000000000000000025", "000000000000000075"]


def test_depth_equals_the_world_and_sky_is_zero(raw, converted, world):
    info = raw[1]
    by_scene = _by_scene(converted[0])
    err_d = err_p = 0.0
    for name in (POSED, NO_JSON, TEN_HZ):
        c = by_scene[name][0]
        H, W = c["meta"]["image_hw"]
        K = c["intrinsics"][0]
        assert abs(K[0, 2] - (W - 1) / 2) <= 0.5 and abs(K[1, 2] - (H - 1) / 2) <= 0.5  # centred about (cx, cy)
        assert W < 256  # CS_FRONT's principal point sits right of centre: the centring crop removes columns
        t = _t_world(info[name], c["meta"]["frame_tokens"])
        for i in (0, 5):
            cam = camera_from_clip(c, i, world)
            _, truth = world.render(cam, float(t[i]))
            d = c["depth"][i]
            valid = d > 0
            assert np.array_equal(valid, np.isfinite(truth) & (truth <= 150.0))
            err_d = max(err_d, float(np.abs(d[valid] - truth[valid]).max()))
            assert (~np.isfinite(truth)).any()  # sky present, written as 1e4 m, stored as 0
            # the point map is the depth unprojected with the stored K, at hand-picked pixels (corners, centre)
            p = c["points"][i]
            Ki = np.asarray(c["intrinsics"][i], np.float64)
            fx, fy, cx, cy = Ki[0, 0], Ki[1, 1], Ki[0, 2], Ki[1, 2]
            assert Ki[0, 1] == 0
            picked = [(v, u) for v in (0, H // 3, H // 2, H - 1) for u in (0, W // 4, W // 2, W - 1)
                      if d[v, u] > 0]
            assert len(picked) >= 8
            for v, u in picked:
                z = float(d[v, u])
                expect = [(u - cx) * z / fx, (v - cy) * z / fy, z]
                err_p = max(err_p, float(np.abs(p[v, u] - expect).max() / max(z, 1.0)))
    assert err_d <= DEPTH_TOL and err_p < 4.2e-8  # points relative to max(1, z): achieved 2.1e-8 (float32)


def test_poses_and_trajectory_from_the_scene_json(raw, converted, world):
    info = raw[1]
    by_scene = _by_scene(converted[0])
    n_traj = 0
    err = dict.fromkeys(("cur_r", "cur_t", "rel_r", "rel_t", "ego_cam", "traj_xy", "traj_h"), 0.0)
    for name in (POSED, TEN_HZ):
        s = info[name]
        for c in by_scene[name]:
            m = c["meta"]
            assert m["ego_origin"] == "box_bottom_centre" and all(m["available"]["pose"])
            t = _t_world(s, m["frame_tokens"])
            T = T_world_egobox(world, t)
            _worst(err, "cur", c["T_cur_ego"], cur_ego_truth(T, 3))
            err["ego_cam"] = max(err["ego_cam"], np.abs(c["T_ego_cam"] - s["T_ego_cam_box"]).max())
            _worst(err, "rel", c["rel_pose"], rel_pose_truth(T @ s["T_ego_cam_box"]))
            t_fut = t[3] + 0.5 * np.arange(1, 9)
            if t_fut[-1] <= s["t_world"][-1] + 1e-9:
                n_traj += 1
                truth = trajectory_truth(world, t[3], t_fut, T_egoRA_egoBox(world))
                assert m["available"]["trajectory"]
                err["traj_xy"] = max(err["traj_xy"], np.abs(c["trajectory"][:, :2] - truth[:, :2]).max())
                err["traj_h"] = max(err["traj_h"], np.abs(c["trajectory"][:, 2] - truth[:, 2]).max())
            else:
                assert not m["available"]["trajectory"]
    assert n_traj == 9  # 2 Hz scene: current frames 3..11 have 4 s of future
    # achieved: rotations 2.2e-15 rad, translations 1.5e-12 m (km-scale map poses), T_ego_cam exact,
    # trajectory 1.8e-6 m and 1.3e-8 rad (float32 storage)
    assert err["cur_r"] < ROUND_OFF and err["rel_r"] < ROUND_OFF and err["ego_cam"] < ROUND_OFF
    assert err["cur_t"] < 2.9e-12 and err["rel_t"] < 2.3e-12
    assert err["traj_xy"] < 3.6e-6 and err["traj_h"] < 2.6e-8
    # ego motion by finite differences of the poses (2 Hz and 10 Hz stencils) against the closed-form motion
    # achieved (vx, vy, ax, ay, yaw rate): 2 Hz 0.0104, 0.0515, 0.0170, 0.0349, 0.00547; 10 Hz 6.9e-4, 1.53e-3,
    # 3.6e-4, 4.6e-3, 2.7e-4 (2 Hz stencils are coarse)
    for name, tol in ((POSED, [0.021, 0.1, 0.034, 0.07, 0.011]), (TEN_HZ, [1.4e-3, 3.1e-3, 7.2e-4, 9.2e-3, 5.5e-4])):
        s = info[name]
        e = np.zeros(5)
        for c in by_scene[name]:
            k = s["stems"].index(c["meta"]["current_token"])
            st = c["ego_status"]
            exact = box_origin_motion(world, float(s["t_world"][k]))
            e = np.maximum(e, np.abs(st[[0, 1, 2, 3, 5]] - [exact[x] for x in ("vx", "vy", "ax", "ay", "yaw_rate")]))
            assert np.isnan(st[4])
        assert (e < tol).all(), (name, e)


def test_without_poses_the_clip_keeps_geometry_and_flags_the_rest(raw, converted):
    by_scene = _by_scene(converted[0])
    for name in (NO_JSON, NO_POSE):
        for c in by_scene[name]:
            m = c["meta"]
            a = m["available"]
            assert a["pose"] == [False] * 8 and not a["trajectory"] and not a["ego_status"]
            for key in ("rel_pose", "T_cur_ego", "trajectory"):
                assert np.isnan(c[key][1:] if key == "rel_pose" else c[key]).all()
            assert np.isnan(c["pose_enc"][1:]).all()  # frame 0's relative pose is the identity by definition
            assert not c["ego_status_valid"][:6].any() and c["ego_status"][9] == 1  # command unknown
            assert all(a["depth"]) and all(a["image"]) and np.isfinite(c["intrinsics"]).all()
            assert np.isfinite(c["T_ego_cam"]).all() and (c["depth"] > 0).mean() > 0.5
    rec = json.load(open(os.path.join(converted[0], ".gwdata", "done", f"{NO_POSE}.json")))
    assert any("carry no pose" in n for n in rec["notes"])


def test_tolerant_nesting_batches_and_calibration_layouts(tmp_path, world):
    root = str(tmp_path / "raw")
    write_realdrivesim(root, world, scale=SCALE, batch="normal", rgb_nesting="rgb", depth_nesting="depth/depth",
                       calibration_layout="shared", scenes=[{"name": "scene_000010", "n_frames": 3, "poses": "none"}])
    write_realdrivesim(root, world, scale=SCALE, batch="adverse_1", calibration_layout="scene_file",
                       scenes=[{"name": "scene_000010", "n_frames": 3, "t0": 9.0}])
    f = discover(root)
    assert set(f["rgb"]) == {("normal", "scene_000010"), ("adverse_1", "scene_000010")}
    src = RealDriveSimSource(root, {"cameras": None, "split": None})
    notes = src.startup_notes()
    assert any("1 of 2 scenes have a DGP scene JSON" in n for n in notes)
    only_normal = RealDriveSimSource(root, {"cameras": None, "split": "normal"})
    assert [t.scene for t in only_normal.list_scenes()] == ["normal/scene_000010"]
    assert any("no DGP scene JSON found" in n and "never guessed" in n for n in only_normal.startup_notes())
    out = tmp_path / "out"
    summary = convert("realdrivesim", root, out, ClipOptions(n_obs=2, n_fut=1, width=112), {"cameras": None},
                      workers=1, progress=False, echo=lambda *_: None)
    assert summary.failed == 0 and summary.clips == 2
    by_scene = _by_scene(out)
    assert sorted(by_scene) == ["adverse_1/scene_000010", "normal/scene_000010"]
    assert by_scene["adverse_1/scene_000010"][0]["meta"]["available"]["pose"] == [True] * 3
    assert by_scene["normal/scene_000010"][0]["meta"]["available"]["pose"] == [False] * 3
    assert by_scene["normal/scene_000010"][0]["meta"]["split"] == "normal"
    with pytest.raises(gwdata.errors.BadInput):
        RealDriveSimSource(root, {"cameras": "CAM_FRONT"}).list_scenes()

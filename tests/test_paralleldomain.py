"""`gwdata convert paralleldomain` on the synthetic world written as a PD-4D style DGP scene dataset.

Truth: the World's exact geometry (depth re-rendered at the output camera, ego poses at PD's box-bottom origin),
plus the DGP quirks (q/-q, omitted zero fields, string ints, v0 ids), both timing paths, the 10 Hz -> 0.5 s frame
choice, the far-depth cap, camera choice and the bad-input cases.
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
from gwdata import geometry
from gwdata.assembly import SKIP_OBSERVED_MISSING, ClipOptions
from gwdata.convert import convert
from gwdata.sources import dgp
from gwdata.sources.base import SceneTask
from gwdata.sources.paralleldomain import ParallelDomainSource
from tests.dgp_checks import assert_half_second_chains
from gwdata.synth.dgp_writer import (SKY_DEPTH, T_egoRA_egoBox, T_world_egobox, box_origin_motion, camera_from_clip,
                                     write_paralleldomain)
from tests.world_truth import cur_ego_truth, rel_pose_truth, rot_angle, trajectory_truth

SCALE = 0.25           # 640x480 -> 160x120
FIRST_STEM_S = 0.05    # PD-4D stems 005, 015, ...
DEPTH_TOL = clipfmt.DEPTH_TOLERANCE_M + 1e-4  # 16-bit storage + float32 rounding of the raw npz; achieved 1/512 m
ROUND_OFF = 1e-14  # floor for errors at float64 round-off (achieved ~1e-15), where 2x the achieved figure is noise
A, B, C = "scene_000000", "scene_000001", "scene_000002"
MISSING_DEPTH, NO_CAMERA, CORRUPT = "scene_000003", "scene_000004", "scene_000005"
LOST_STEMS = ("000000000000000155", "000000000000000455")  # observed in clips 0-3 / future in clips 2-4


@pytest.fixture(scope="module")
def raw(tmp_path_factory, world):
    root = str(tmp_path_factory.mktemp("pd_raw"))
    info = write_paralleldomain(root, world, scale=SCALE, scenes=[
        # 56 frames at 10 Hz: a 12-frame segment at 0.5 s (5 clips), the first with a full 4 s trajectory
        {"name": A, "t0": 2.0, "n_frames": 56, "timing": "timestamp", "lidar": True},
        {"name": B, "t0": 13.0, "n_frames": 36, "timing": "stem", "cameras": ("yaw-0", "yaw-60")},
        # no camera named yaw-0: the forward camera is found from the extrinsics; PD-4D extrinsic key variant
        {"name": C, "t0": 20.0, "n_frames": 36, "cameras": ("yaw-60", "yaw-0"), "camera_names": {"yaw-0": "front"},
         "extrinsic_style": "pd4d", "split": "1"},
    ])
    info = {s["name"]: s for s in info}
    # bad inputs: copies of A, each broken in one way
    for name in (MISSING_DEPTH, NO_CAMERA, CORRUPT):
        shutil.copytree(os.path.join(root, A), os.path.join(root, name))
    for stem in LOST_STEMS:
        os.remove(os.path.join(root, MISSING_DEPTH, "depth", "yaw-0", f"{stem}.npz"))
    cal_path = os.path.join(root, NO_CAMERA, "calibration", os.path.basename(info[A]["calibration"]))
    cal = json.load(open(cal_path))
    k = cal["names"].index("yaw-0")
    for key in ("names", "intrinsics", "extrinsics"):
        del cal[key][k]
    json.dump(cal, open(cal_path, "w"))
    corrupt = os.path.join(root, CORRUPT, "depth", "yaw-0", "000000000000000005.npz")
    data = open(corrupt, "rb").read()
    open(corrupt, "wb").write(data[: len(data) // 2])
    ds_path = os.path.join(root, "scene_dataset.json")
    ds = json.load(open(ds_path))
    for name in (MISSING_DEPTH, NO_CAMERA, CORRUPT):
        ds["scene_splits"]["0"]["filenames"].append(
            f"{name}/{os.path.basename(info[A]['scene_json'])}")
    ds["scene_splits"]["0"]["filenames"].append("scene_000009/scene_0000000000000000000000000000000000000000.json")
    json.dump(ds, open(ds_path, "w"))
    return root, info


@pytest.fixture(scope="module")
def converted(raw, tmp_path_factory):
    """Every scene at native resolution (centring crop only), default clip options, 2 workers."""
    root, _ = raw
    out = tmp_path_factory.mktemp("pd_out")
    summary = convert("paralleldomain", root, out, ClipOptions(native_res=True), {"split": None, "cameras": None},
                      workers=2, progress=False, echo=lambda *_: None)
    return out, summary


@pytest.fixture(scope="module")
def resized(raw, tmp_path_factory):
    """Scenes A and B through the CLI: default output width, --cameras all, --max-depth 30."""
    root, _ = raw
    out = str(tmp_path_factory.mktemp("pd_resized"))
    res = CliRunner().invoke(cli, ["convert", "paralleldomain", "--root", root, "--out", out, "--cameras", "all",
                                   "--max-depth", "30", "--limit-scenes", "2", "--workers", "1", "--no-progress"],
                             obj={})
    assert res.exit_code == 0, res.output
    return out, res.output


def _clips(out):
    ds = gwdata.open_dataset(out)
    return [ds[i] for i in range(len(ds))]


def _by_scene(out):
    d = {}
    for c in _clips(out):
        d.setdefault(c["meta"]["scene"], []).append(c)
    return d


def _t_world(info, stems):
    """World time of frames given their stems (stem = first_stem + k / rate, world t = t0 + k / rate)."""
    return np.array([info["t_world"][info["stems"].index(s)] for s in stems])


def _worst(err, name, T_out, T_true):
    """Track the largest rotation (rad) and translation (m) errors of pose stacks in err[name + '_r' / '_t']."""
    T_out, T_true = np.asarray(T_out, np.float64), np.asarray(T_true, np.float64)
    err[name + "_r"] = max(err[name + "_r"], float(rot_angle(T_out[..., :3, :3], T_true[..., :3, :3]).max()))
    err[name + "_t"] = max(err[name + "_t"], float(np.abs(T_out[..., :3, 3] - T_true[..., :3, 3]).max()))


# ------------------------------------------------------------------------------------------------- the runner


def test_scenes_convert_and_bad_inputs_are_clear_per_scene_entries(raw, converted):
    root, info = raw
    out, summary = converted
    assert summary.scenes == 7
    by_scene = _by_scene(out)
    assert sorted(by_scene) == [A, B, C, MISSING_DEPTH, CORRUPT]  # a corrupt depth file costs only its clips
    # 10 Hz at 0.5 s steps: five interleaved chains (phases); A's 56 frames give chains of 12, 11, 11, 11, 11
    assert len(by_scene[A]) == 5 + 4 * 4 and len(by_scene[B]) == 1 and len(by_scene[C]) == 1
    fails = {f["scene"]: f for f in map(json.loads, open(os.path.join(out, "failures.jsonl")))}
    assert set(fails) == {NO_CAMERA, CORRUPT, "scene_000009"}
    # files are named relative to --root, as by every source
    cal = os.path.join(NO_CAMERA, "calibration", os.path.basename(info[A]["calibration"]))
    assert fails[NO_CAMERA]["error"].startswith(cal) and "no entry for camera yaw-0" in fails[NO_CAMERA]["error"]
    npz = os.path.join(CORRUPT, "depth", "yaw-0", "000000000000000005.npz")
    assert fails[CORRUPT]["error"].startswith(npz) and "corrupt" in fails[CORRUPT]["error"]
    assert fails[CORRUPT]["kind"] == "frame" and fails[CORRUPT]["file"] == npz and fails[CORRUPT]["clips"]
    assert "scene_000009" in fails["scene_000009"]["error"] and "missing" in fails["scene_000009"]["error"]
    assert all(len(f["error"].splitlines()) == 1 for f in fails.values())
    # missing depth: frames flagged, observed ones skip their clips with the file named, the scene still converts
    rec = json.load(open(os.path.join(out, ".gwdata", "done", f"{MISSING_DEPTH}.json")))
    assert rec["clip_skips"] == {SKIP_OBSERVED_MISSING: 4}
    lost = os.path.join(root, MISSING_DEPTH, "depth", "yaw-0", f"{LOST_STEMS[0]}.npz")
    assert lost in rec["skip_examples"][SKIP_OBSERVED_MISSING]
    assert any("2 of 56 frames have no depth file" in n for n in rec["notes"])
    assert len(by_scene[MISSING_DEPTH]) == 21 - 4  # both lost stems are in phase 0
    (clip,) = [c for c in by_scene[MISSING_DEPTH] if LOST_STEMS[1] in c["meta"]["frame_tokens"]]
    avail = clip["meta"]["available"]["depth"]
    assert avail == [True] * 5 + [False] + [True] * 2  # stem 455 is future frame 5 of the last clip
    assert clip["meta"]["frame_tokens"][5] == LOST_STEMS[1]


def test_10hz_scene_gives_half_second_steps_from_timestamps_and_from_stems(raw, converted):
    _, info = raw
    by_scene = _by_scene(converted[0])
    for name, source in ((A, "timestamp"), (B, "stem")):
        assert info[name]["time_source"] == source
        assert_half_second_chains(by_scene[name], info[name], source, step=5)  # every fifth 10 Hz frame
    assert by_scene[A][0]["meta"]["timestamps_us"][0] == 1675829175834000  # RFC 3339 -> Unix us
    assert by_scene[B][0]["meta"]["timestamps_us"][0] == 50_000           # stem 005 = 0.05 s
    assert by_scene[C][0]["meta"]["split"] == "val"


# ------------------------------------------------------------------------------------------------- geometry


def test_depth_and_points_equal_the_world_at_native_resolution(raw, converted, world):
    _, info = raw
    by_scene = _by_scene(converted[0])
    err_d = err_p = 0.0
    for name in (A, B, C):
        c = by_scene[name][0]
        t = _t_world(info[name], c["meta"]["frame_tokens"])
        cam_name = c["meta"]["camera"]
        raw_depth = {d.stem: os.path.join(info[name]["dir"], d.annotations[dgp.DEPTH])
                     for smp in dgp.read_scene(info[name]["scene_json"]).samples
                     for d in [smp.images.get(cam_name)] if d is not None}
        K_raw = dgp.read_calibration(info[name]["calibration"])[cam_name].K
        for i in (0, 3, 7):
            cam = camera_from_clip(c, i, world)
            _, truth = world.render(cam, float(t[i]))
            d = c["depth"][i]
            valid = d > 0
            expect = np.isfinite(truth) & (truth <= 150.0)
            assert np.array_equal(valid, expect)
            err_d = max(err_d, float(np.abs(d[valid] - truth[valid]).max()))
            assert valid.mean() > 0.5 and (~np.isfinite(truth)).any()  # sky (written as 1e4 m) is zeroed
            p = c["points"][i]
            H, W = d.shape
            v, u = np.mgrid[0:H, 0:W]
            K = cam.K
            ray = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
            err_p = max(err_p, float(np.abs(p[valid] - ray[valid] * truth[valid][:, None]).max()))
            assert np.all(p[~valid] == 0)
            # sky: the raw npz holds SKY_DEPTH (1e4 m) there; the clip's depth and points are 0 there
            x0, y0 = K_raw[0, 2] - c["intrinsics"][i][0, 2], K_raw[1, 2] - c["intrinsics"][i][1, 2]
            assert x0 == int(x0) and y0 == int(y0)  # native resolution: an integer centring crop
            raw_d = dgp.read_depth_npz(raw_depth[c["meta"]["frame_tokens"][i]])[int(y0):int(y0) + H,
                                                                              int(x0):int(x0) + W]
            sky = raw_d == np.float32(SKY_DEPTH)
            assert sky.mean() > 0.01 and np.array_equal(sky, ~np.isfinite(truth))
            assert np.all(d[sky] == 0) and np.all(p[sky] == 0)
    assert err_d <= DEPTH_TOL and err_p < 0.004  # achieved: 1/512 m and 1/512 m


def test_poses_rel_pose_trajectory_equal_the_truth_at_the_box_origin(raw, converted, world):
    _, info = raw
    by_scene = _by_scene(converted[0])
    n_traj = 0
    err = dict.fromkeys(("cur_r", "cur_t", "rel_r", "rel_t", "ego_cam", "traj_xy", "traj_h"), 0.0)
    for name in (A, B, C):
        for c in by_scene[name]:
            m = c["meta"]
            assert m["ego_origin"] == "box_bottom_centre" and m["depth_kind"] == "dense"
            t = _t_world(info[name], m["frame_tokens"])
            T = T_world_egobox(world, t)
            _worst(err, "cur", c["T_cur_ego"], cur_ego_truth(T, 3))
            T_box_cam = info[name]["T_ego_cam_box"][m["camera"]]
            err["ego_cam"] = max(err["ego_cam"], np.abs(c["T_ego_cam"] - T_box_cam).max())
            _worst(err, "rel", c["rel_pose"], rel_pose_truth(T @ T_box_cam))
            assert np.isfinite(c["pose_enc"]).all() and all(m["available"]["pose"])
            t_fut = t[3] + 0.5 * np.arange(1, 9)
            if t_fut[-1] <= info[name]["t_world"][-1] + 1e-9:
                n_traj += 1
                truth = trajectory_truth(world, t[3], t_fut, T_egoRA_egoBox(world))
                assert m["available"]["trajectory"]
                err["traj_xy"] = max(err["traj_xy"], np.abs(c["trajectory"][:, :2] - truth[:, :2]).max())
                err["traj_h"] = max(err["traj_h"], np.abs(c["trajectory"][:, 2] - truth[:, 2]).max())
                assert np.array_equal(c["ego_status"][6:], geometry.driving_command_from_trajectory(truth))
            else:  # PD-4D's 4.9 s scenes cannot hold 8 poses at 0.5 s after the 4th observed frame
                assert not m["available"]["trajectory"] and np.isnan(c["trajectory"]).all()
                assert c["ego_status"][9] == 1  # command unknown
    assert n_traj == 1
    # achieved: rotations 1.2e-15 rad, translations 1.25e-12 m (km-scale map poses), T_ego_cam exact,
    # trajectory 1.02e-6 m (float32 storage) and 4.4e-16 rad (a straight stretch: headings exactly 0)
    assert err["cur_r"] < ROUND_OFF and err["rel_r"] < ROUND_OFF and err["ego_cam"] < ROUND_OFF
    assert err["cur_t"] < 2.5e-12 and err["rel_t"] < 2.5e-12
    assert err["traj_xy"] < 2e-6 and err["traj_h"] < ROUND_OFF


def test_ego_motion_by_finite_differences_matches_the_truth(raw, converted, world):
    _, info = raw
    by_scene = _by_scene(converted[0])
    err = np.zeros(5)
    for name in (A, B):
        s = info[name]
        for c in by_scene[name]:
            k = s["stems"].index(c["meta"]["current_token"])
            st = c["ego_status"]
            exact = box_origin_motion(world, float(s["t_world"][k]))  # closed form at the box origin
            truth = [exact[x] for x in ("vx", "vy", "ax", "ay", "yaw_rate")]
            err = np.maximum(err, np.abs(st[[0, 1, 2, 3, 5]] - truth))
            assert np.isnan(st[4]) and not c["ego_status_valid"][4]  # steering unknown
            assert c["ego_status_valid"][[0, 1, 2, 3, 5]].all() and c["meta"]["available"]["ego_status"]
    # 10 Hz central differences; achieved: vx 8.0e-4, vy 2.9e-4 m/s, ax 4.7e-4, ay 2.2e-4 m/s^2, yaw rate 5.8e-9
    assert (err < [1.6e-3, 6e-4, 9.5e-4, 4.4e-4, 1.2e-8]).all(), err
    # scene B turns: the box origin's lateral velocity w * r is visible, so the origin matters
    cB = by_scene[B][0]
    assert abs(cB["ego_status"][1]) > 0.05


def test_far_cap_and_resampling_without_edge_blending(raw, resized, world):
    _, info = raw
    out, output = resized
    assert "paralleldomain: scenes from scene_dataset.json" in output
    by_scene = _by_scene(out)
    assert sorted(by_scene) == [A, B]
    assert sorted({c["meta"]["camera"] for c in by_scene[B]}) == ["yaw-0", "yaw-60"]  # --cameras all
    c = by_scene[A][0]
    assert c["meta"]["image_hw"][1] == 518
    t = _t_world(info[A], c["meta"]["frame_tokens"])
    for i in (0, 4):
        cam = camera_from_clip(c, i, world)
        _, truth = world.render(cam, float(t[i]))
        d = c["depth"][i]
        assert d.max() <= 30.0 + DEPTH_TOL
        far = ~np.isfinite(truth) | (truth > 31.0)
        assert (d[far] != 0).mean() < 0.009  # beyond the cap (and sky) -> 0, save edge pixels; achieved 0.0048
        # away from depth edges the resampled depth equals the truth at the output camera
        lo = np.minimum.reduce([np.roll(truth, s, a) for a in (0, 1) for s in (-2, 2)] + [truth])
        hi = np.maximum.reduce([np.roll(truth, s, a) for a in (0, 1) for s in (-2, 2)] + [truth])
        smooth = np.isfinite(hi) & (hi < 29.0) & (hi <= lo * 1.02)
        smooth[:3], smooth[-3:], smooth[:, :3], smooth[:, -3:] = False, False, False, False
        assert smooth.sum() > 1000
        rel = np.abs(d[smooth] - truth[smooth]) / truth[smooth]
        assert np.median(rel) < 1.4e-4 and rel.max() < 0.015  # achieved: 6.6e-5 and 0.0073
        # no blended values across edges: every valid pixel is near some true depth in its neighbourhood
        near_edge = (d > 0) & ~smooth & np.isfinite(hi)
        ok = (d[near_edge] >= lo[near_edge] * 0.98 - DEPTH_TOL)
        assert ok.all()  # achieved: every pixel


def test_default_camera_is_the_forward_one_when_there_is_no_yaw_0(raw, converted):
    by_scene = _by_scene(converted[0])
    assert [c["meta"]["camera"] for c in by_scene[C]] == ["front"]
    assert {c["meta"]["camera"] for c in by_scene[A]} == {"yaw-0"}  # lidar and yaw-60 are not default streams
    rec = json.load(open(os.path.join(converted[0], ".gwdata", "done", f"{C}.json")))
    assert any("default camera front" in n for n in rec["notes"])


# ------------------------------------------------------------------------------------------------- the reader


def test_dgp_reader_handles_proto3_json_quirks(raw):
    root, info = raw
    scene = dgp.read_scene(info[A]["scene_json"])
    assert [s.index for s in scene.samples[:3]] == [0, 1, 2]  # index "0" omitted, the others strings
    d0, d1 = scene.samples[0].images["yaw-0"], scene.samples[1].images["yaw-0"]
    assert d0.annotations[dgp.DEPTH] == "depth/yaw-0/000000000000000005.npz"
    assert "back_motion_vectors_2d" in d0.annotations and "key_line_2d" not in d0.annotations  # v0 id 11
    raw_json = json.load(open(info[A]["scene_json"]))
    q1 = [d for d in raw_json["data"] if d["key"] == d1.key][0]["datum"]["image"]["pose"]["rotation"]
    assert q1["qw"] < 0  # the odd frames are written as -q ...
    assert geometry.is_finite_pose(d1.T_world_sensor)  # ... and read as the same rotation
    assert "velodyne" not in scene.samples[0].images  # point-cloud datums are not images
    cal = dgp.read_calibration(info[A]["calibration"])
    assert cal["velodyne"].is_lidar and not cal["yaw-0"].is_lidar and cal["yaw-0"].distortion is None
    assert np.abs(cal["yaw-0"].T_ego_sensor - info[A]["T_ego_cam_box"]["yaw-0"]).max() < 1e-12
    cal_c = dgp.read_calibration(info[C]["calibration"])  # orientation{w,x,y,z} / position{x,y,z}
    assert np.abs(cal_c["front"].T_ego_sensor - info[C]["T_ego_cam_box"]["front"]).max() < 1e-12
    assert dgp.forward_camera(cal_c, ["yaw-60", "front", "velodyne"]) == "front"
    assert dgp.annotation_kind("13", "surface_normals_2d/cam/x.png") == "surface_normals_2d"
    assert dgp.annotation_kind("6", "weird/cam/x.npz") == dgp.DEPTH
    assert dgp.annotation_kind("12", "weird/cam/x.png") == "unknown:12"  # v0/v1 disagree above 9
    assert dgp.parse_rfc3339_us("2022-11-10T01:00:27.752Z") == 1668042027752000
    assert dgp.parse_rfc3339_us("2022-11-10T02:00:27.752+01:00") == 1668042027752000
    assert dgp.stem_time_us("000000000000000005") == 50_000
    assert dgp.pose_matrix({"rotation": {"qw": -1.0}}, "x")[:3, :3].tolist() == np.eye(3).tolist()
    with pytest.raises(gwdata.errors.BadInput):
        dgp.pose_matrix({"rotation": {"qw": 0.0, "qx": "0"}}, "x")
    depth = dgp.read_depth_npz(os.path.join(info[A]["dir"], d0.annotations[dgp.DEPTH]))
    assert depth.dtype == np.float32 and depth.shape == (120, 160) and depth.max() == np.float32(SKY_DEPTH)
    rgb = gwdata.sources.paralleldomain.ParallelDomainSource.read_image(os.path.join(info[A]["dir"], d0.filename))
    assert rgb.shape == (120, 160, 3) and rgb.dtype == np.uint8


# ------------------------------------------------------------------------------------------------- untrusted input


def _copy_scene(info, dst, name):
    """A copy of scene B (cameras yaw-0 and yaw-60) as ``dst/name``: (scene JSON, parsed JSON, calib path, parsed)."""
    d = os.path.join(str(dst), name)
    shutil.copytree(info[B]["dir"], d)
    sj = os.path.join(d, os.path.basename(info[B]["scene_json"]))
    cal = os.path.join(d, "calibration", os.path.basename(info[B]["calibration"]))
    return sj, json.load(open(sj)), cal, json.load(open(cal))


def _image_datum(scene_json, sensor, k=0):
    """The k-th image datum (dict) of ``sensor`` in a parsed scene JSON."""
    return [d for d in scene_json["data"] if d["id"].get("name") == sensor and "image" in d["datum"]][k]


def _load(scene_json, cameras=None):
    task = SceneTask(scene="x", payload={"scene_json": scene_json, "split": ""})
    return ParallelDomainSource.load_scene(task, {"cameras": cameras})


def test_nan_pose_fails_its_scene_naming_the_file_and_the_others_convert(raw, tmp_path):
    _, info = raw
    root = tmp_path / "raw"
    _copy_scene(info, root, "scene_000001")
    sj, scene, cal, calib = _copy_scene(info, root, "scene_000011")
    datum = _image_datum(scene, "yaw-0", 3)
    datum["datum"]["image"]["pose"]["translation"]["x"] = "NaN"  # proto3 JSON writes NaN as a string
    json.dump(scene, open(sj, "w"))
    summary = convert("paralleldomain", str(root), tmp_path / "out", ClipOptions(native_res=True),
                      {"split": None, "cameras": None}, workers=1, progress=False, echo=lambda *_: None)
    assert summary.scenes == 2 and summary.failed == 1
    assert sorted(_by_scene(tmp_path / "out")) == ["scene_000001"]
    (fail,) = map(json.loads, open(tmp_path / "out" / "failures.jsonl"))
    assert fail["scene"] == "scene_000011" and len(fail["error"].splitlines()) == 1
    # the file is named relative to --root, as by every source
    assert fail["error"].startswith(f"{os.path.relpath(sj, root)}: datum {datum['key']} (sensor yaw-0): bad pose "
                                    "(pose is not finite")
    # a calibration extrinsic with a NaN (here a bare JSON NaN) names the calibration file and the sensor
    calib["extrinsics"][calib["names"].index("yaw-60")]["rotation"]["qz"] = float("nan")
    json.dump(calib, open(cal, "w"))
    with pytest.raises(gwdata.errors.BadInput) as e:
        dgp.read_calibration(cal)
    assert str(e.value).startswith(f"{cal}: sensor yaw-60 extrinsic: bad pose (pose is not finite")
    with pytest.raises(gwdata.errors.BadInput, match="not a number"):
        dgp.pose_matrix({"rotation": {"qw": 1.0}, "translation": {"x": "one"}}, "x")


def test_one_unusable_camera_skips_only_its_stream(raw, tmp_path):
    _, info = raw
    # yaw-60 fisheye: 'all' keeps yaw-0 and notes yaw-60; the default is unaffected; naming yaw-60 skips the scene
    sj, _, cal, calib = _copy_scene(info, tmp_path, "scene_fisheye")
    calib["intrinsics"][calib["names"].index("yaw-60")]["fisheye"] = 3
    json.dump(calib, open(cal, "w"))
    data = _load(sj, "all")
    assert list(data.streams) == ["yaw-0"] and len(data.streams["yaw-0"]) == 36
    assert any(n.startswith("camera skipped:") and cal in n and "yaw-60 uses camera model fisheye=3" in n
               for n in data.notes)
    assert list(_load(sj).streams) == ["yaw-0"]
    with pytest.raises(gwdata.errors.SkipScene, match="fisheye=3"):
        _load(sj, "yaw-60")
    # yaw-60 missing from the calibration: 'all' keeps yaw-0; naming it alone is BadInput naming the calibration
    sj, _, cal, calib = _copy_scene(info, tmp_path, "scene_uncalibrated")
    k = calib["names"].index("yaw-60")
    for key in ("names", "intrinsics", "extrinsics"):
        del calib[key][k]
    json.dump(calib, open(cal, "w"))
    data = _load(sj, "all")
    assert list(data.streams) == ["yaw-0"]
    assert any(cal in n and "no entry for camera yaw-60" in n for n in data.notes)
    with pytest.raises(gwdata.errors.BadInput) as e:
        _load(sj, "yaw-60")
    assert str(e.value).startswith(f"{cal}: calibration has no entry for camera yaw-60")
    # yaw-0 fisheye: the default falls back to the most forward usable camera, with a note
    sj, _, cal, calib = _copy_scene(info, tmp_path, "scene_default_fisheye")
    calib["intrinsics"][calib["names"].index("yaw-0")]["fisheye"] = 1
    json.dump(calib, open(cal, "w"))
    data = _load(sj)
    assert list(data.streams) == ["yaw-60"]
    assert any("yaw-0 uses camera model fisheye=1" in n for n in data.notes)
    assert any("yaw-0 cannot be used: default camera yaw-60" in n for n in data.notes)
    # no usable camera left: the scene is skipped with the first camera's reason
    calib["intrinsics"][calib["names"].index("yaw-60")]["fisheye"] = 3
    json.dump(calib, open(cal, "w"))
    for cams in (None, "all"):
        with pytest.raises(gwdata.errors.SkipScene) as e:
            _load(sj, cams)
        assert str(e.value) == f"{cal}: camera yaw-0 uses camera model fisheye=1; only pinhole is supported"


@pytest.mark.parametrize("where, value, why", [
    ("filename", "/tmp/rgb/yaw-0/{stem}.png", "is an absolute path"),
    ("filename", "../../rgb/{stem}.png", "leads out of the scene folder"),
    ("depth", "depth/../../scene_000001/depth/yaw-0/{stem}.npz", "leads out of the scene folder"),
    ("calibration_key", "../../calibration/x", "is not a plain file name"),
])
def test_stored_paths_must_stay_in_the_scene_folder(raw, tmp_path, where, value, why):
    _, info = raw
    sj, scene, _, _ = _copy_scene(info, tmp_path, "scene_paths")
    image = _image_datum(scene, "yaw-0", 2)["datum"]["image"]
    good = {"filename": image["filename"], "depth": image["annotations"]["6"],
            "calibration_key": scene["samples"][0]["calibration_key"]}
    value = value.format(stem=dgp.stem_of(good["filename"]))  # stems give scene B its timing: keep them

    def store(v):
        if where == "filename":
            image["filename"] = v
        elif where == "depth":
            image["annotations"]["6"] = v
        else:
            scene["samples"][0]["calibration_key"] = v
        json.dump(scene, open(sj, "w"))

    store(value)
    with pytest.raises(gwdata.errors.BadInput) as e:
        _load(sj, "all")
    assert str(e.value).startswith(f"{sj}: ") and why in str(e.value) and repr(value) in str(e.value)
    assert len(str(e.value).splitlines()) == 1
    if where != "calibration_key":  # a stored name that wanders but stays inside the folder is fine
        store("./x/../" + good[where])
        f = _load(sj, "all").streams["yaw-0"][2]
        assert (f.image_path if where == "filename" else f.depth_path) == os.path.join(
            os.path.dirname(sj), os.path.normpath(good[where]))

"""nuScenes converter: the synthetic world written as a genuine v1.0 dataset, converted through the runner and
checked against the world's exact geometry and against nuscenes-devkit's own projection."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from nuscenes.nuscenes import NuScenes  # a hard dependency: a missing devkit fails here, never skips

import gwdata
from gwdata import geometry
from gwdata.assembly import SKIP_OBSERVED_MISSING, SKIP_SHORT_CHAIN, ClipOptions
from gwdata.convert import convert
from gwdata.errors import BadInput, GwdataError, SkipScene
from gwdata.sources.nuscenes import NuScenesSource, interpolate_messages
from gwdata.sources.nuscenes_tables import can_messages, load_tables, official_splits
from gwdata.synth import PinholeCamera
from gwdata.synth.world import nuscenes_cameras
from gwdata.synth.nuscenes_writer import CAMERA_LEAD_US, STEERING_RATIO, SceneSpec, write_nuscenes
from tests.world_truth import cur_ego_truth, rel_pose_truth, rot_angle, trajectory_truth

VERSION = "v1.0-mini"
# scene-0001: 12 samples through a curve entry, CAN present, 1 LiDAR sweep between keyframes;
# scene-0161: no CAN data (a real no-CAN scene number); scene-0002: shorter than a clip.
SCENES = [SceneSpec("scene-0001", 8.0, 12, lidar_sweeps=1), SceneSpec("scene-0161", 1.0, 6, can=False),
          SceneSpec("scene-0003", 15.0, 4), SceneSpec("scene-0004", 18.0, 4), SceneSpec("scene-0002", 30.0, 3)]
GEOM = ["meta", "depth", "intrinsics", "T_ego_cam", "rel_pose", "T_cur_ego", "trajectory", "ego_status",
        "ego_status_valid", "agents"]
OPTS_NATIVE = ClipOptions(n_obs=2, n_fut=2, native_res=True)
CAMERAS = {c.name: c for c in nuscenes_cameras()}  # the rig the writer calibrates (truth)
PX_TOL = 0.073  # devkit vs our projection, px: 2x the achieved 0.0366 px
SRC_OPTS = {"split": None, "cameras": "CAM_FRONT", "version": VERSION, "can_bus": None, "lidar_sweeps": 0}


@pytest.fixture(scope="module")
def raw(tmp_path_factory, world):
    root = tmp_path_factory.mktemp("nuscenes_raw")
    info = write_nuscenes(root, world, scenes=SCENES, version=VERSION, scale=1.0, images="flat", lidar_sweeps=0,
                          camera_sweeps=1, workers=2)
    return root, info


@pytest.fixture(scope="module")
def native(raw, tmp_path_factory):
    root, _ = raw
    out = tmp_path_factory.mktemp("nuscenes_native")
    summary = convert("nuscenes", str(root), out, OPTS_NATIVE, dict(SRC_OPTS), workers=2, progress=False)
    return out, summary


@pytest.fixture(scope="module")
def nusc(raw):
    return NuScenes(VERSION, str(raw[0]), verbose=False)


def load_clips(out, scene=None, camera=None, fields=GEOM):
    """Decoded clips of one scene / camera (only the given fields: no images, no point maps)."""
    ds = gwdata.open_dataset(out, fields=fields)
    sc, cam = ds.index.column("scene").to_pylist(), ds.index.column("camera").to_pylist()
    return [ds[i] for i in range(len(ds)) if scene in (None, sc[i]) and camera in (None, cam[i])]


def world_t(info, t_us):
    return (int(t_us) - info["time_origin_us"]) * 1e-6


def out_camera(clip, j):
    H, W = clip["meta"]["image_hw"]
    return PinholeCamera("out", clip["intrinsics"][j].astype(np.float64), W, H, clip["T_ego_cam"][j])


def unique_frames(clips):
    """{token: (clip, index)} over the clips' frames."""
    out = {}
    for c in clips:
        for j, tok in enumerate(c["meta"]["frame_tokens"]):
            out.setdefault(tok, (c, j))
    return out


def depth_errors(world, info, clips):
    errs, n = [], 0
    for tok, (c, j) in unique_frames(clips).items():
        d = c["depth"][j]
        v, u = np.nonzero(d > 0)
        n += u.size
        truth = world.depth_at_pixels(out_camera(c, j), world_t(info, c["meta"]["timestamps_us"][j]),
                                      np.stack([u, v], 1).astype(np.float64))
        errs.append(np.abs(d[v, u] - truth))
    return np.concatenate(errs), n


# ------------------------------------------------------------------------------------------------ the fixture


def test_devkit_loads_fixture(raw, nusc):
    root, info = raw
    assert len(nusc.scene) == len(SCENES) and len(nusc.sample) == sum(s.n_samples for s in SCENES)
    s = nusc.get("sample", info["scenes"]["scene-0001"]["samples"][3]["token"])
    assert set(s["data"]) == {"CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT",
                              "CAM_BACK_RIGHT", "LIDAR_TOP", "RADAR_FRONT"}
    lidar = nusc.get("sample_data", s["data"]["LIDAR_TOP"])
    cam = nusc.get("sample_data", s["data"]["CAM_FRONT"])
    assert lidar["timestamp"] == s["timestamp"] and 20_000 < lidar["timestamp"] - cam["timestamp"] < 60_000
    assert lidar["prev"] and not nusc.get("sample_data", lidar["prev"])["is_key_frame"]  # a sweep
    from nuscenes.utils.data_classes import LidarPointCloud, RadarPointCloud
    assert LidarPointCloud.from_file(os.path.join(root, lidar["filename"])).points.shape[1] > 20000
    RadarPointCloud.from_file(os.path.join(root, nusc.get("sample_data", s["data"]["RADAR_FRONT"])["filename"]))
    pc, _ = LidarPointCloud.from_file_multisweep(nusc, s, "LIDAR_TOP", "LIDAR_TOP", nsweeps=2)
    assert pc.points.shape[1] > 2 * 20000
    boxes = nusc.get_boxes(s["data"]["LIDAR_TOP"])
    assert boxes and any(b.name == "movable_object.barrier" for b in boxes)
    from nuscenes.can_bus.can_bus_api import NuScenesCanBus
    can = NuScenesCanBus(dataroot=str(root))
    assert len(can.get_messages("scene-0001", "pose")) > 250
    with pytest.raises(Exception):
        can.get_messages("scene-0161", "pose")  # the devkit knows this scene has no CAN data


def test_our_tables_link_records_as_the_devkit_does(raw, nusc):
    ours = load_tables(raw[0], VERSION)
    assert ours.problems == []
    for name in ("scene", "sample", "sample_data", "sample_annotation", "calibrated_sensor", "ego_pose"):
        assert [r["token"] for r in getattr(ours, name)] == [r["token"] for r in getattr(nusc, name)], name
    for s in nusc.sample:
        mine = ours.get("sample", s["token"])
        assert mine["data"] == s["data"] and mine["anns"] == s["anns"]
    assert sum(len(s["anns"]) for s in nusc.sample) > 100
    for a in nusc.sample_annotation:
        assert ours.get("sample_annotation", a["token"])["category_name"] == a["category_name"]
    for sd in nusc.sample_data:
        m = ours.get("sample_data", sd["token"])
        assert (m["channel"], m["sensor_modality"]) == (sd["channel"], sd["sensor_modality"])


def test_official_splits_are_the_devkits():
    from nuscenes.utils import splits
    want = splits.create_splits_scenes()
    assert {k: set(v) for k, v in official_splits().items()} == {k: set(v) for k, v in want.items()}


def test_malformed_tables_and_can_files_are_one_line_errors(raw, tmp_path):
    root = raw[0]

    def broken(table, text):
        bad = tmp_path / f"{table}_{len(text or '')}"
        shutil.copytree(root / VERSION, bad / VERSION)
        path = bad / VERSION / f"{table}.json"
        path.unlink() if text is None else path.write_text(text)
        with pytest.raises(BadInput) as e:
            NuScenesSource(str(bad), dict(SRC_OPTS)).list_scenes()
        assert str(path) in str(e.value) and "\n" not in str(e.value)
        return str(e.value)

    assert "table is missing" in broken("sensor", None)
    assert "not valid JSON" in broken("ego_pose", '[{"token": "a"')
    assert "not a JSON list" in broken("scene", '{"token": "a"}')
    assert "record 1 is not a JSON object" in broken("log", '[{"token": "a"}, 7]')
    assert "record 0 has no token" in broken("sample", '[{"timestamp": 1}]')
    assert can_messages(root, "scene-0161", "pose")[1] == "scene-0161 has no CAN bus data (a known gap of the " \
                                                          "CAN expansion)"
    assert "not scene-NNNN" in can_messages(root, "scene-1", "pose")[1]
    assert "is absent" in can_messages(root, "scene-0003", "ms_imu")[1]
    assert len(can_messages(root, "scene-0001", "pose")[0]) > 250
    can = tmp_path / "can"
    shutil.copytree(root / "can_bus", can / "can_bus")
    for text, why in (("[{", "not valid JSON"), ('{"utime": 1}', "not a JSON list of message objects")):
        (can / "can_bus" / "scene-0001_pose.json").write_text(text)
        with pytest.raises(BadInput, match=why) as e:
            can_messages(can, "scene-0001", "pose")
        assert "scene-0001_pose.json" in str(e.value)


def test_conversion_never_imports_the_devkit(raw, tmp_path):
    """The devkit is the tests' oracle; converting must not pay its ~1.5 s import (scikit-learn, matplotlib)."""
    code = ("import sys; import gwdata.convert as r; from gwdata.assembly import ClipOptions; "
            f"s = r.convert('nuscenes', {str(raw[0])!r}, {str(tmp_path / 'out')!r}, ClipOptions(width=112), "
            f"{SRC_OPTS!r}, workers=1, progress=False, echo=lambda *a: None); "
            "print(s.clips, sorted(m for m in sys.modules if m.split('.')[0] in ('nuscenes', 'sklearn', "
            "'matplotlib')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=Path(__file__).resolve().parents[1])
    clips, modules = out.stdout.split(" ", 1)
    assert int(clips) > 0 and modules.strip() == "[]"


# ------------------------------------------------------------------------------------------------ geometry


def test_depth_matches_world_at_native_resolution(native, raw, world):
    out, summary = native
    _, info = raw
    clips = load_clips(out, "scene-0001")
    assert clips and clips[0]["meta"]["image_hw"][0] > 800  # native pixels (only the principal-point centring crop)
    err, n = depth_errors(world, info, clips)
    med, p90 = float(np.median(err)), float(np.percentile(err, 90))
    print(f"\nnative depth vs world: {n} LiDAR pixels, median {med * 100:.2f} cm, p90 {p90 * 100:.2f} cm, "
          f"p99 {np.percentile(err, 99):.3f} m")
    assert n > 12 * 3000
    assert med < 0.0145 and p90 < 0.079  # achieved: median 0.74 cm, p90 4.00 cm


def test_time_aware_chain_matters(raw, world):
    """Projecting with the calibration only (no ego hop between t_lidar and t_cam) is visibly wrong."""
    root, info = raw
    task = next(t for t in NuScenesSource(str(root), dict(SRC_OPTS)).list_scenes() if t.scene == "scene-0001")
    f = NuScenesSource.load_scene(task, dict(SRC_OPTS)).streams["CAM_FRONT"][4]
    ref = f.lidar[0]
    pts = NuScenesSource.read_points(ref.path)
    cam = PinholeCamera("c", f.K, 1600, 900, f.T_ego_cam)
    t = world_t(info, f.timestamp_us)
    chains = {"time_aware": geometry.invert_se3(f.T_world_ego @ f.T_ego_cam) @ ref.T_world_ego @ ref.T_ego_sensor,
              "naive": geometry.invert_se3(f.T_ego_cam) @ ref.T_ego_sensor}
    p90 = {}
    for name, T in chains.items():
        d = geometry.project_to_depth(geometry.transform_points(T, pts), f.K, (900, 1600))
        v, u = np.nonzero(d > 0)
        p90[name] = float(np.percentile(np.abs(d[v, u] - world.depth_at_pixels(cam, t, np.stack([u, v], 1))), 90))
    # (a flat ground shifted along itself looks the same, so the median hides the error: compare the tails)
    assert p90["time_aware"] < 0.07 and p90["naive"] > 8 * p90["time_aware"], p90  # achieved: 3.5 cm, 16 x


def _match_in_order(ours_uv, ours_d, dk_uv, dk_d, tol_px):
    """Greedy in-order matching of two file-ordered point subsets; returns matched index pairs."""
    pairs, i = [], 0
    for j in range(dk_uv.shape[0]):
        while i < ours_uv.shape[0] and np.abs(ours_uv[i] - dk_uv[j]).max() > tol_px:
            i += 1
        if i == ours_uv.shape[0]:
            break
        pairs.append((i, j))
        i += 1
    return np.array(pairs)


def test_devkit_projection_matches_our_chain(raw, nusc):
    root, info = raw
    task = next(t for t in NuScenesSource(str(root), dict(SRC_OPTS)).list_scenes() if t.scene == "scene-0001")
    frames = NuScenesSource.load_scene(task, dict(SRC_OPTS)).streams["CAM_FRONT"]
    samples = info["scenes"]["scene-0001"]["samples"]
    worst_px, worst_rel = 0.0, 0.0
    for k in (0, 5, 11):
        f, s = frames[k], samples[k]
        assert f.token == s["data"]["CAM_FRONT"]
        dk_pts, dk_depth, _ = nusc.explorer.map_pointcloud_to_image(s["data"]["LIDAR_TOP"], s["data"]["CAM_FRONT"])
        ref = f.lidar[0]
        T = geometry.invert_se3(f.T_world_ego @ f.T_ego_cam) @ ref.T_world_ego @ ref.T_ego_sensor
        p = geometry.transform_points(T, NuScenesSource.read_points(ref.path))
        z = p[:, 2]
        uv = (p @ f.K.T)[:, :2] / z[:, None]
        W, H = 1600, 900
        margin = PX_TOL  # points this close to the devkit's strict borders may flip either way
        loose = (z > 1 - 1e-3) & (uv[:, 0] > 1 - margin) & (uv[:, 0] < W - 1 + margin) & \
                (uv[:, 1] > 1 - margin) & (uv[:, 1] < H - 1 + margin)
        strict = (z > 1 + 1e-3) & (uv[:, 0] > 1 + margin) & (uv[:, 0] < W - 1 - margin) & \
                 (uv[:, 1] > 1 + margin) & (uv[:, 1] < H - 1 - margin)
        assert strict.sum() <= dk_pts.shape[1] <= loose.sum()
        pairs = _match_in_order(uv[loose], z[loose], dk_pts[:2].T, dk_depth, PX_TOL)
        assert len(pairs) == dk_pts.shape[1], f"every devkit point has our counterpart within {PX_TOL} px"
        ou, od = uv[loose][pairs[:, 0]], z[loose][pairs[:, 0]]
        worst_px = max(worst_px, float(np.abs(ou - dk_pts[:2].T[pairs[:, 1]]).max()))
        worst_rel = max(worst_rel, float(np.max(np.abs(od - dk_depth[pairs[:, 1]]) / od)))
        # every point both keep for sure is matched (no point of ours is silently lost)
        assert np.isin(np.nonzero(strict[loose])[0], pairs[:, 0]).all()
    print(f"\ndevkit vs float64 chain: max {worst_px:.4f} px, max relative depth {worst_rel:.2e}")
    assert worst_px < PX_TOL and worst_rel < 3.1e-5  # achieved: 0.0366 px, 1.56e-5 (the devkit's float32 chain)


def test_devkit_projection_matches_our_stored_depth_maps(native, raw, nusc):
    """End to end: the devkit's projected LiDAR, z-buffered per pixel, equals the depth our converter stored."""
    out, _ = native
    _, info = raw
    samples = {s["data"]["CAM_FRONT"]: s for s in info["scenes"]["scene-0001"]["samples"]}
    clip = load_clips(out, "scene-0001", fields=["meta", "depth", "intrinsics"])[0]
    checked = 0
    for j, tok in enumerate(clip["meta"]["frame_tokens"]):
        s = samples[tok]
        sd = nusc.get("sample_data", tok)
        K = np.array(nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])["camera_intrinsic"])
        x0 = int(round(K[0, 2] - clip["intrinsics"][j][0, 2]))  # the native output's centring crop
        y0 = int(round(K[1, 2] - clip["intrinsics"][j][1, 2]))
        pts, depth, _ = nusc.explorer.map_pointcloud_to_image(s["data"]["LIDAR_TOP"], tok)
        ours = clip["depth"][j]
        H, W = ours.shape
        u = np.rint(pts[0] - x0).astype(int)
        v = np.rint(pts[1] - y0).astype(int)
        keep = (u >= 2) & (u < W - 2) & (v >= 2) & (v < H - 2) & (depth <= 150)  # away from the strict borders
        pix, z = v[keep] * W + u[keep], depth[keep]
        nearest = np.full(H * W, np.inf)
        np.minimum.at(nearest, pix, z)  # the devkit has no z-buffer: build one from its points
        has = np.isfinite(nearest).reshape(H, W)
        want = nearest.reshape(H, W)[has]
        agree = np.abs(ours[has] - want) <= 1.0 / 512 + 3.1e-5 * want  # 2x the devkit chain's relative error
        # equal up to 16-bit storage and the devkit's float32 chain, except where a point sits on a pixel edge
        # and the two roundings (0.04 px apart) pick different pixels
        assert np.mean(agree) > 0.991  # achieved: at least 0.9955 per frame
        checked += int(has.sum())
    assert checked > len(clip["meta"]["frame_tokens"]) * 3000


def test_poses_and_trajectory_match_world(native, raw, world):
    out, _ = native
    _, info = raw
    clips = load_clips(out, "scene-0001")
    cam_times = [s["timestamp_us"] - CAMERA_LEAD_US["CAM_FRONT"] for s in info["scenes"]["scene-0001"]["samples"]]
    T_ego_cam = CAMERAS["CAM_FRONT"].T_ego_cam
    err = dict.fromkeys(("cur_t", "cur_r", "rel_t", "rel_r", "traj_xy", "traj_h"), 0.0)
    with_traj = 0
    for c in clips:
        m = c["meta"]
        t = [world_t(info, x) for x in m["timestamps_us"]]
        T_we = world.T_world_ego(np.array(t))
        cur = m["n_obs"] - 1
        T_cur = cur_ego_truth(T_we, cur)
        err["cur_t"] = max(err["cur_t"], np.abs(c["T_cur_ego"][:, :3, 3] - T_cur[:, :3, 3]).max())
        err["cur_r"] = max(err["cur_r"], rot_angle(c["T_cur_ego"][:, :3, :3], T_cur[:, :3, :3]).max())
        rel = rel_pose_truth(T_we @ T_ego_cam)
        err["rel_t"] = max(err["rel_t"], np.abs(c["rel_pose"][:, :3, 3] - rel[:, :3, 3]).max())
        err["rel_r"] = max(err["rel_r"], rot_angle(c["rel_pose"][:, :3, :3], rel[:, :3, :3]).max())
        k = cam_times.index(m["timestamps_us"][cur])
        if k + 8 < len(cam_times):
            with_traj += 1
            assert m["available"]["trajectory"]
            truth = trajectory_truth(world, t[cur], [world_t(info, x) for x in cam_times[k + 1:k + 9]])
            err["traj_xy"] = max(err["traj_xy"], np.abs(c["trajectory"][:, :2] - truth[:, :2]).max())
            err["traj_h"] = max(err["traj_h"], np.abs(c["trajectory"][:, 2] - truth[:, 2]).max())
        else:
            assert not m["available"]["trajectory"] and np.isnan(c["trajectory"]).all()
    assert with_traj >= 2
    # achieved: translations 4.6e-13 m, rotations 7e-16 rad (round-off: floor 1e-14), trajectory 1.02e-6 m and
    # 2.9e-8 rad (float32 storage)
    assert err["cur_t"] < 9e-13 and err["cur_r"] < 1e-14 and err["rel_t"] < 9e-13 and err["rel_r"] < 1e-14
    assert err["traj_xy"] < 2e-6 and err["traj_h"] < 5.8e-8


def test_ego_status_from_can(native, raw, world):
    out, _ = native
    _, info = raw
    clips = load_clips(out, "scene-0001", fields=["meta", "trajectory", "ego_status", "ego_status_valid"])
    n, err = 0, np.zeros(6)
    for c in clips:
        m = c["meta"]
        st = world.ego_state(world_t(info, m["timestamps_us"][m["n_obs"] - 1]))
        es = c["ego_status"]
        assert c["ego_status_valid"][:6].all()
        truth = [st["vx"], st["vy"], st["ax"], st["ay"], STEERING_RATIO * st["steering"], st["yaw_rate"]]
        err = np.maximum(err, np.abs(es[:6] - truth))  # steering: the wheel angle, as nuScenes records it
        cmd = geometry.driving_command_from_trajectory(c["trajectory"] if m["available"]["trajectory"] else None)
        np.testing.assert_array_equal(es[6:], cmd)
        n += 1
    assert n >= 5
    # achieved: vx, vy, ax exact (constant-speed stretch: floor 1e-6, float32 storage), ay 7.0e-5, steering 8.0e-6,
    # yaw rate 7.4e-6 (CAN messages at 100 Hz interpolated to the camera time)
    assert (err < [1e-6, 1e-6, 1e-6, 1.4e-4, 1.6e-5, 1.5e-5]).all(), err
    assert any(abs(c["ego_status"][5]) > 0.05 for c in clips)  # the scene has a curve: yaw rate is exercised


def test_scene_without_can_falls_back_to_pose_differences(native, raw, world):
    out, _ = native
    root, info = raw
    clips = load_clips(out, "scene-0161")
    assert clips
    err = np.zeros(5)
    for c in clips:
        m = c["meta"]
        es, valid = c["ego_status"], c["ego_status_valid"]
        assert np.isnan(es[4]) and not valid[4], "steering must be unknown without CAN"
        assert valid[[0, 1, 2, 3, 5]].all() and m["available"]["ego_status"]
        # finite differences of the 2 Hz keyframe poses against the World's exact motion
        st = world.ego_state(world_t(info, m["timestamps_us"][m["n_obs"] - 1]))
        err = np.maximum(err, np.abs(es[[0, 1, 2, 3, 5]] - [st[x] for x in ("vx", "vy", "ax", "ay", "yaw_rate")]))
    # achieved (2 Hz keyframe differences): vx 5.4e-3, vy 1.0e-4, ax 2.2e-3, ay 4.0e-6, yaw rate 4.5e-16 (straight)
    assert (err < [0.011, 2e-4, 4.3e-3, 8e-6, 1e-14]).all(), err
    done = json.loads((out / ".gwdata" / "done" / "scene-0161.json").read_text())
    assert any("no CAN pose data" in n for n in done["notes"])


def test_agents_match_world(native, raw, world):
    """Boxes at the current frame and the 8 trajectory slots, in the current ego frame, instance tokens as ids."""
    out, _ = native
    _, info = raw
    inst = info["scenes"]["scene-0001"]["instances"]
    samples = info["scenes"]["scene-0001"]["samples"]
    cam_token_index = {s["data"]["CAM_FRONT"]: k for k, s in enumerate(samples)}
    checked = 0
    err = np.zeros(3)
    for c in load_clips(out, "scene-0001", fields=["meta", "agents"]):
        m = c["meta"]
        a = c["agents"]
        assert m["available"]["agents"] and len(a["track_ids"]) > 0
        names = [inst[t] for t in a["track_ids"]]
        assert not any(n.startswith(("bin", "bollard")) for n in names), "props are not road users"
        t_cur = world_t(info, m["timestamps_us"][m["n_obs"] - 1])
        T_cur_world, yaw_cur = np.linalg.inv(world.T_world_ego(t_cur)), world.ego_state(t_cur)["yaw"]
        k = cam_token_index[m["current_token"]]
        for slot in range(9):
            if k + slot >= len(samples):
                assert not a["valid"][slot].any()
                continue
            # annotations are at the sample (LiDAR) time, not interpolated to the camera's
            truth = {x.track_id: x for x in world.agents(world_t(info, samples[k + slot]["timestamp_us"]))}
            for col, name in enumerate(names):
                if not a["valid"][slot, col]:
                    continue
                x, box = truth[name], a["boxes"][slot, col]
                centre = T_cur_world[:3, :3] @ x.center + T_cur_world[:3, 3]
                err = np.maximum(err, [np.abs(box[:3] - centre).max(),
                                       np.abs(box[3:6] - x.size).max(),  # (length, width, height)
                                       abs(np.angle(np.exp(1j * (box[6] - (x.yaw - yaw_cur)))))])
                checked += 1
    assert checked > 50
    assert err[0] < 3.8e-6 and err[1] < 4.6e-7 and err[2] < 2.4e-7  # achieved: 1.9e-6 m, 2.3e-7 m, 1.2e-7 rad


# ------------------------------------------------------------------------------------------------ CLI, cameras


def test_cli_all_cameras_with_sweeps(raw, world, tmp_path):
    import cli

    root, info = raw
    out = tmp_path / "all"
    res = CliRunner().invoke(cli.cli, ["convert", "nuscenes", "--root", str(root), "--out", str(out),
                                       "--version", VERSION, "--cameras", "all", "--lidar-sweeps", "1",
                                       "--obs-frames", "2", "--future-frames", "2", "--workers", "2",
                                       "--no-progress", "--limit-scenes", "1"], obj={})
    assert res.exit_code == 0, res.output
    ds = gwdata.open_dataset(out, fields=["meta"])
    assert set(ds.index.column("camera").to_pylist()) == set(info["cameras"])
    assert len(ds) == 6 * (12 - 4 + 1)
    for cam in ("CAM_FRONT", "CAM_BACK"):
        clips = load_clips(out, camera=cam)[:2]
        assert clips[0]["meta"]["image_hw"][1] == 518
        err, n = depth_errors(world, info, clips)
        assert n > 1000 and np.median(err) < 0.042, (cam, np.median(err))  # achieved: 2.10 cm, 2.22 cm
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["options"]["source"]["lidar_sweeps"] == 1
    # every camera (CAM_BACK has another K and principal point) gets one output size: they share a batch
    assert manifest["clip_format"]["image_hw"] == [294, 518]


def test_sweeps_are_nearest_with_own_poses(raw):
    root, _ = raw
    opts = dict(SRC_OPTS, lidar_sweeps=1)
    task = next(t for t in NuScenesSource(str(root), opts).list_scenes() if t.scene == "scene-0001")
    f = NuScenesSource.load_scene(task, opts).streams["CAM_FRONT"][5]
    assert len(f.lidar) == 2 and "samples/LIDAR_TOP" in f.lidar[0].path
    assert all("sweeps/LIDAR_TOP" in r.path for r in f.lidar[1:])
    poses = [r.T_world_ego[:3, 3] for r in f.lidar]
    assert np.linalg.norm(poses[1] - poses[0]) > 0.5  # each sweep carries its own ego pose
    stamps = [int(Path(r.path).name.split("__")[-1].split(".")[0]) for r in f.lidar]
    assert stamps[1] < stamps[0]  # of the sweeps 250 ms before and after, the camera (35 ms early) is nearer the first


def test_options_and_splits(raw):
    root, _ = raw
    src = NuScenesSource(str(root), {"split": None, "cameras": None})
    assert src.version == VERSION and src.cameras == ("CAM_FRONT",) and src.can_root == str(root)
    assert NuScenesSource(str(root), {"cameras": "CAM_BACK,CAM_FRONT"}).cameras == ("CAM_BACK", "CAM_FRONT")
    with pytest.raises(GwdataError, match="unknown nuScenes camera"):
        NuScenesSource(str(root), {"cameras": "CAM_TOP"})
    with pytest.raises(GwdataError, match="belongs to v1.0-trainval"):
        NuScenesSource(str(root), {"split": "train"})
    with pytest.raises(GwdataError, match="no table folder"):
        NuScenesSource(str(root), {"version": "v1.0-trainval"}).list_scenes()
    assert NuScenesSource(str(root), {"split": "mini_val"}).list_scenes() == []  # none of our names is in it
    with pytest.raises(GwdataError, match="can_bus folder"):
        NuScenesSource(str(root), {"can_bus": str(root / VERSION)})
    assert NuScenesSource(str(root), {"can_bus": str(root / "can_bus")}).can_root == str(root)


def test_interpolate_messages_gaps_and_edges():
    mt = np.array([0, 20_000, 40_000, 1_000_000, 1_020_000])
    vals = np.array([[0.0], [2.0], [4.0], [100.0], [102.0]])
    out = interpolate_messages(mt, vals, np.array([10_000, 40_000, 500_000, 1_010_000, 1_040_000, 1_100_000, -5_000]))
    np.testing.assert_allclose(out[:, 0], [1.0, 4.0, np.nan, 101.0, 102.0, np.nan, 0.0])


# ------------------------------------------------------------------------------------------------ bad input


def test_readers_reject_truncated_files(raw, tmp_path):
    root, info = raw
    s = info["scenes"]["scene-0001"]["samples"][0]
    rows = json.loads((root / VERSION / "sample_data.json").read_text())
    by_tok = {r["token"]: r for r in rows}
    lidar = root / by_tok[s["data"]["LIDAR_TOP"]]["filename"]
    jpg = root / by_tok[s["data"]["CAM_FRONT"]]["filename"]
    assert NuScenesSource.read_points(lidar).shape[1] == 3
    assert NuScenesSource.read_image(jpg).shape == (900, 1600, 3)
    cut = tmp_path / "cut.pcd.bin"
    cut.write_bytes(lidar.read_bytes()[:-7])
    with pytest.raises(BadInput, match="truncated"):
        NuScenesSource.read_points(cut)
    cutj = tmp_path / "cut.jpg"
    cutj.write_bytes(jpg.read_bytes()[:-300])
    with pytest.raises(BadInput, match="truncated") as e:
        NuScenesSource.read_image(cutj)
    assert str(cutj) in str(e.value)
    with pytest.raises(BadInput, match="missing"):
        NuScenesSource.read_points(tmp_path / "absent.pcd.bin")


def _rewrite(path, fn):
    rows = json.loads(path.read_text())
    fn(rows)
    path.write_text(json.dumps(rows))


def test_bad_input_scenes_are_isolated(raw, tmp_path):
    root, info = raw
    bad = tmp_path / "bad"
    shutil.copytree(root, bad)
    rows = {r["token"]: r for r in json.loads((bad / VERSION / "sample_data.json").read_text())}
    sc = info["scenes"]
    # scene-0001: one observed keyframe image missing -> its clips are skipped, the scene's other clips convert
    missing = bad / rows[sc["scene-0001"]["samples"][2]["data"]["CAM_FRONT"]]["filename"]
    missing.unlink()
    # scene-0161: a truncated LiDAR keyframe -> a frame record naming the file; only clips observing it are lost
    lid = bad / rows[sc["scene-0161"]["samples"][1]["data"]["LIDAR_TOP"]]["filename"]
    lid.write_bytes(lid.read_bytes()[:-13])
    # scene-0003: a sample_data row pointing to a calibrated_sensor that does not exist
    dangling = sc["scene-0003"]["samples"][1]["data"]["CAM_FRONT"]

    def point_nowhere(rs):
        next(r for r in rs if r["token"] == dangling)["calibrated_sensor_token"] = "deadbeef" * 4
    _rewrite(bad / VERSION / "sample_data.json", point_nowhere)
    # scene-0004: a truncated camera JPEG (a frame record too)
    jpg = bad / rows[sc["scene-0004"]["samples"][0]["data"]["CAM_FRONT"]]["filename"]
    jpg.write_bytes(jpg.read_bytes()[:-500])

    out = tmp_path / "bad_out"
    summary = convert("nuscenes", str(bad), out, OPTS_NATIVE, dict(SRC_OPTS), workers=2, progress=False)
    lines = [json.loads(x) for x in (out / "failures.jsonl").read_text().splitlines()]
    fails = {x["scene"]: x for x in lines if x["kind"] in ("error", "skip")}
    frames = {x["scene"]: x for x in lines if x["kind"] == "frame"}
    assert set(frames) == {"scene-0161", "scene-0004"}  # a missing file is no failure: flagged or skipped
    # scene-0004's only clip observes the truncated frame: no clip is left, so the scene is a skip as well
    assert set(fails) == {"scene-0003", "scene-0002", "scene-0004"} and fails["scene-0004"]["kind"] == "skip"
    # files are named relative to --root, as by every source
    assert frames["scene-0161"]["file"] == str(lid.relative_to(bad)) and "truncated" in frames["scene-0161"]["reason"] \
        and frames["scene-0161"]["clips"]
    assert fails["scene-0003"]["kind"] == "error" and "calibrated_sensor" in fails["scene-0003"]["error"] \
        and dangling in fails["scene-0003"]["error"] and "sample_data.json" in fails["scene-0003"]["error"]
    assert frames["scene-0004"]["file"] == str(jpg.relative_to(bad)) and frames["scene-0004"]["clips"]
    assert fails["scene-0002"]["kind"] == "skip" and "a clip needs 4" in fails["scene-0002"]["error"]
    done = json.loads((out / ".gwdata" / "done" / "scene-0001.json").read_text())
    assert done["status"] == "done" and done["clips"] == 12 - 4 + 1 - 2  # clips observing frame 2 are skipped
    assert str(missing) in done["skip_examples"][SKIP_OBSERVED_MISSING]
    short = json.loads((out / ".gwdata" / "done" / "scene-0002.json").read_text())
    assert short["status"] == "skipped" and short["clip_skips"] == {SKIP_SHORT_CHAIN: 1}
    metas = [c for c in load_clips(out, fields=["meta"]) if c["meta"]["scene"] == "scene-0001"]
    assert len(metas) == done["clips"] and summary.failed == 1 and summary.frames_failed == 2
    flagged = [c for c in metas if not all(c["meta"]["available"]["image"])]
    assert len(flagged) == 1  # frame 2 as a future frame (clip 0): written, flagged unavailable


def test_table_problems_detected_in_parent(raw, tmp_path):
    """A dangling ego_pose token (the devkit loads it) and an annotation pointing to a missing instance."""
    root, info = raw
    bad = tmp_path / "tables"
    shutil.copytree(root / VERSION, bad / VERSION)
    shutil.copytree(root / "maps", bad / "maps")
    sc = info["scenes"]
    tok = sc["scene-0003"]["samples"][2]["data"]["LIDAR_TOP"]

    def drop_pose(rs):
        rs[:] = [r for r in rs if r["token"] != tok]
    _rewrite(bad / VERSION / "ego_pose.json", drop_pose)
    s4 = sc["scene-0004"]["samples"][1]["token"]

    def orphan(rs):
        next(r for r in rs if r["sample_token"] == s4)["instance_token"] = "0" * 32
    _rewrite(bad / VERSION / "sample_annotation.json", orphan)
    cam = sc["scene-0001"]["samples"][1]["data"]["CAM_FRONT"]

    def nan_pose(rs):
        next(r for r in rs if r["token"] == cam)["translation"][0] = float("nan")
    _rewrite(bad / VERSION / "ego_pose.json", nan_pose)
    tasks = {t.scene: t for t in NuScenesSource(str(bad), dict(SRC_OPTS)).list_scenes()}
    assert "ego_pose" in tasks["scene-0003"].payload["error"] and tok in tasks["scene-0003"].payload["error"]
    assert "instance" in tasks["scene-0004"].payload["error"]
    # a NaN pose is a clear error naming the table and record, not an empty depth map flagged available
    assert "ego_pose.json" in tasks["scene-0001"].payload["error"] and cam in tasks["scene-0001"].payload["error"]
    assert "not finite" in tasks["scene-0001"].payload["error"]
    assert "error" not in tasks["scene-0002"].payload
    with pytest.raises(BadInput, match="ego_pose"):
        NuScenesSource.load_scene(tasks["scene-0003"], dict(SRC_OPTS))


def test_scene_without_any_image_on_disk_is_skipped(raw):
    root, _ = raw
    task = next(t for t in NuScenesSource(str(root), dict(SRC_OPTS)).list_scenes() if t.scene == "scene-0003")
    for f in task.payload["streams"]["CAM_FRONT"]:
        f["image_path"] = f["image_path"] + ".absent"
    with pytest.raises(SkipScene, match="partial download"):
        NuScenesSource.load_scene(task, dict(SRC_OPTS))

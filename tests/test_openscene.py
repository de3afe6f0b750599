"""OpenScene / NAVSIM converter on synthetic logs in the real layout: geometry against the world's truth, NAVSIM
trajectory parity, gaps, partial navtrain blobs, scene filters, readers (PCD, allow-list pickle) and bad input."""

import json
import math
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from pyquaternion import Quaternion

import gwdata
from gwdata.assembly import SKIP_OBSERVED_MISSING, SKIP_SHORT_CHAIN, ClipOptions
from gwdata.clip import EGO_STATUS_NAMES
from gwdata.convert import convert
from gwdata.errors import BadInput, GwdataError
from gwdata.sources import openscene as osrc
from gwdata.sources import pcd, safe_pickle
from gwdata.sources.base import SceneTask
from gwdata.synth import PinholeCamera
from gwdata.synth.world import openscene_cameras
from gwdata.synth.openscene_writer import (T0_US, LogSpec, pcd_bytes, write_openscene,
                                           write_scene_filter)
from tests.world_truth import cur_ego_truth, rel_pose_truth, rot_angle

OPTS = ClipOptions(width=252)
CAMERAS = {c.name: c for c in openscene_cameras()}  # the rig the writer calibrates (truth)
LOG_A = "2021.05.12.22.00.38_veh-35_01008_01518"   # curve across heading +-pi, unknown command at frame 5
LOG_GAP = "2021.06.07.12.54.00_veh-35_01843_02314"  # frame 9 dropped (a 1 s hole)
LOG_NAVTRAIN = "2021.06.09.17.23.18_veh-38_00773_01140"  # blobs only for frames 0-5
BAD = {"trunc": "bad_truncated_pickle", "nocams": "bad_frame_without_cams", "misspcd": "bad_missing_future_pcd",
       "missjpg": "bad_missing_observed_jpeg", "truncpcd": "bad_truncated_pcd"}


def _opts(**kw):
    return {"split": None, "cameras": None, "scene_filter": None, **kw}


@pytest.fixture(scope="module")
def raw(tmp_path_factory, world):
    root = tmp_path_factory.mktemp("openscene_raw")
    specs = [LogSpec(LOG_A, t0=9.0, n_frames=14, unknown_command=(5,)),
             LogSpec(LOG_GAP, t0=9.0, n_frames=20, drop=(9,)),
             LogSpec(LOG_NAVTRAIN, t0=9.0, n_frames=12, blobs_until=6)]
    specs += [LogSpec(name, t0=9.0, n_frames=10) for name in BAD.values()]
    logs = write_openscene(root, world, specs, split="mini", scale=0.2, render_cameras=("CAM_F0",))
    # bad input, made from good logs
    p = Path(logs[BAD["trunc"]].pickle)
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    p = Path(logs[BAD["nocams"]].pickle)
    frames = pickle.loads(p.read_bytes())
    del frames[5]["cams"]
    p.write_bytes(pickle.dumps(frames, protocol=pickle.HIGHEST_PROTOCOL))
    blobs = root / "sensor_blobs" / "mini"
    os.remove(blobs / logs[BAD["misspcd"]].frames[7]["lidar_path"])
    os.remove(blobs / logs[BAD["missjpg"]].frames[3]["cams"]["CAM_F0"]["data_path"])
    q = blobs / logs[BAD["truncpcd"]].frames[0]["lidar_path"]
    q.write_bytes(q.read_bytes()[:-100])
    return root, logs


@pytest.fixture(scope="module")
def converted(raw, tmp_path_factory):
    root, logs = raw
    out = tmp_path_factory.mktemp("openscene_out")
    summary = convert("openscene", str(root), out, OPTS, _opts(), workers=2, progress=False)
    ds = gwdata.open_dataset(out)
    clips = [ds[i] for i in range(len(ds))]
    return out, summary, clips


def _clips_of(clips, log):
    return [c for c in clips if c["meta"]["scene"] == log]


def _t(ts_us):
    return (ts_us - T0_US) / 1e6


# ------------------------------------------------------------------------------------------ fixture realism


def test_fixture_has_every_sheet_key(raw):
    root, logs = raw
    frames = safe_pickle.load_pickle(logs[LOG_A].pickle)
    assert isinstance(frames, list) and len(frames) == 14
    f = frames[0]
    types = {"token": str, "timestamp": int, "log_name": str, "scene_token": str, "map_location": str,
             "roadblock_ids": list, "traffic_lights": list, "anns": dict, "lidar_path": str,
             "ego2global_translation": np.ndarray, "ego2global_rotation": np.ndarray, "ego_dynamic_state": list,
             "driving_command": np.ndarray, "cams": dict, "frame_idx": int, "log_token": str, "scene_name": str,
             "vehicle_name": str, "can_bus": np.ndarray, "lidar2ego_translation": np.ndarray,
             "lidar2ego_rotation": list, "ego2global": np.ndarray, "lidar2ego": np.ndarray,
             "lidar2global": np.ndarray}
    for key, typ in types.items():
        assert isinstance(f[key], typ), key
    assert f["sample_prev"] is None and isinstance(f["sample_next"], str)
    assert len(f["token"]) == 16 and f["log_name"] == LOG_A and f["lidar_path"].startswith(LOG_A + "/")
    assert f["can_bus"].shape == (18,) and f["driving_command"].shape == (4,) and len(f["ego_dynamic_state"]) == 4
    assert sorted(f["cams"]) == sorted(osrc.CAMERAS)
    for cam in f["cams"].values():
        assert cam["sensor2lidar_rotation"].shape == (3, 3) and cam["cam_intrinsic"].shape == (3, 3)
        assert cam["distortion"].shape == (5,) and np.all(cam["distortion"] != 0)
    a = f["anns"]
    assert a["gt_boxes"].shape[1] == 7 and len(a["gt_names"]) == len(a["track_tokens"]) == len(a["gt_boxes"])
    assert frames[3]["roadblock_ids"]
    assert np.all(np.diff([x["timestamp"] for x in frames]) == 500_000)
    # PCD header as in the sheet; JPEG size is the scaled rig, not 1920x1080
    data = (root / "sensor_blobs" / "mini" / f["lidar_path"]).read_bytes()
    assert data.startswith(b"# .PCD v0.7") and b"FIELDS x y z intensity ring lidar_info\n" in data
    assert osrc.jpeg_size(root / "sensor_blobs" / "mini" / f["cams"]["CAM_F0"]["data_path"]) == (216, 384)
    # yaw not wrapped: box yaw = agent yaw - ego yaw can leave (-pi, pi] on the curve across +-pi
    yaws = np.concatenate([x["anns"]["gt_boxes"][:, 6] for x in frames])
    assert np.all(np.isfinite(yaws)) and np.any(np.abs(yaws) > math.pi)


def test_fixture_images_are_distorted(raw, world):
    root, logs = raw
    log = logs[LOG_A]
    cam = log.cameras[0]
    img = osrc.OpenSceneSource.read_image(root / "sensor_blobs" / "mini" / log.frames[0]["cams"]["CAM_F0"]["data_path"])
    distorted, _ = world.render(cam, log.times_s[0])
    pinhole, _ = world.render(PinholeCamera("p", cam.K, cam.width, cam.height, cam.T_ego_cam), log.times_s[0])
    err_d = np.abs(img.astype(float) - distorted).mean()
    err_p = np.abs(img.astype(float) - pinhole).mean()
    assert err_d < 4.0 and err_p > 3 * err_d  # achieved: 2.07 grey levels, 5.98 x


# ------------------------------------------------------------------------------------------ readers


def test_pcd_reader_header_driven(tmp_path):
    pts = np.array([[1.5, -2.0, 3.25, 17, 5, 0], [4.0, 5.0, -6.0, 200, 63, 3]], dtype=np.float64)
    for mixed in (False, True):
        p = tmp_path / f"m{mixed}.pcd"
        p.write_bytes(pcd_bytes(pts, mixed=mixed) + b"trailing bytes are ignored")
        rec = pcd.read_pcd(p)
        assert rec.dtype.names == ("x", "y", "z", "intensity", "ring", "lidar_info")
        assert rec.dtype.itemsize == (15 if mixed else 24)
        np.testing.assert_array_equal(pcd.read_pcd_xyz(p), pts[:, :3])
        np.testing.assert_array_equal(rec["ring"], [5, 63])
    # COUNT > 1, a double field and an ascii body read from the header too
    hdr = ("VERSION 0.7\nFIELDS x y z rgb\nSIZE 8 8 8 1\nTYPE F F F U\nCOUNT 1 1 1 3\nWIDTH 2\nHEIGHT 1\n"
           "VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n1 2 3 4 5 6\n7 8 9 10 11 12\n")
    (tmp_path / "a.pcd").write_text(hdr)
    np.testing.assert_array_equal(pcd.read_pcd_xyz(tmp_path / "a.pcd"), [[1, 2, 3], [7, 8, 9]])
    assert pcd.read_pcd(tmp_path / "a.pcd")["rgb"].tolist() == [[4, 5, 6], [10, 11, 12]]
    p = tmp_path / "t.pcd"
    p.write_bytes(pcd_bytes(pts)[:-5])
    with pytest.raises(BadInput, match="truncated") as e:
        pcd.read_pcd(p)
    assert str(p) in str(e.value)
    p.write_bytes(pcd_bytes(pts).replace(b"DATA binary", b"DATA binary_compressed"))
    with pytest.raises(BadInput, match="not supported"):
        pcd.read_pcd(p)
    with pytest.raises(BadInput, match="missing"):
        pcd.read_pcd(tmp_path / "absent.pcd")


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo owned",))


def test_safe_pickle_allow_list(tmp_path):
    obj = {"a": np.arange(6.0).reshape(2, 3), "s": np.float64(2.5), "i": np.int64(-3), "n": np.array(["x", "yy"]),
           "o": np.array(["car", None], dtype=object), "t": [(1, True)], "set": {1, 2}, "b": b"\x00\x01",
           "c": 1 + 2j, "none": None, "bool": np.bool_(True)}
    for proto in range(2, pickle.HIGHEST_PROTOCOL + 1):
        back = safe_pickle.loads(pickle.dumps(obj, protocol=proto))
        assert back.keys() == obj.keys()
        np.testing.assert_array_equal(back["a"], obj["a"])
        assert back["s"] == 2.5 and back["i"] == -3 and back["o"].tolist() == ["car", None]
        assert back["set"] == {1, 2} and back["b"] == b"\x00\x01" and back["t"] == [(1, True)]
    # numpy 2 writes numpy._core.*: mapped onto this numpy
    data = pickle.dumps(np.arange(3.0), protocol=2).replace(b"numpy.core.multiarray", b"numpy._core.multiarray")
    np.testing.assert_array_equal(safe_pickle.loads(data), np.arange(3.0))
    p = tmp_path / "evil.pkl"
    p.write_bytes(pickle.dumps([{"token": _Evil()}]))
    with pytest.raises(BadInput, match=r"posix\.system|os\.system") as e:
        safe_pickle.load_pickle(p)
    assert str(p) in str(e.value)
    p.write_bytes(pickle.dumps([{"x": 1}])[:-3])
    with pytest.raises(BadInput, match="truncated"):
        safe_pickle.load_pickle(p)


# ------------------------------------------------------------------------------------------ geometry vs truth


def test_depth_matches_world(converted, world):
    _, _, clips = converted
    clip = _clips_of(clips, LOG_A)[0]
    H, W = clip["meta"]["image_hw"]
    for f in (0, 3, 7):
        cam = PinholeCamera("out", clip["intrinsics"][f], W, H, clip["T_ego_cam"][f])
        _, truth = world.render(cam, _t(clip["meta"]["timestamps_us"][f]))
        d = clip["depth"][f]
        m = d > 0
        assert m.sum() > 500
        with np.errstate(invalid="ignore"):
            rel = np.abs(d[m] - truth[m]) / truth[m]
        rel = np.where(np.isfinite(rel), rel, 1.0)  # a point on an edge pixel whose centre sees the sky
        assert np.median(rel) < 0.0055  # achieved: at most 0.0028 over the three frames
        assert np.mean(rel >= 0.05) < 0.027  # achieved: at most 0.0134


def test_images_are_undistorted_pinhole(converted, raw, world):
    _, _, clips = converted
    root, logs = raw
    clip = _clips_of(clips, LOG_A)[0]
    H, W = clip["meta"]["image_hw"]
    f = 2
    t = _t(clip["meta"]["timestamps_us"][f])
    cam = PinholeCamera("out", clip["intrinsics"][f], W, H, clip["T_ego_cam"][f])
    truth, _ = world.render(cam, t)
    err = np.abs(clip["images"][f].astype(float) - truth).mean()
    # control: the distorted source resampled without undistortion
    from gwdata import imaging
    src = logs[LOG_A].frames[f]["cams"]["CAM_F0"]
    img = osrc.OpenSceneSource.read_image(root / "sensor_blobs" / "mini" / src["data_path"])
    plan = imaging.plan_output(src["cam_intrinsic"], img.shape[:2], width=OPTS.width)
    control = np.abs(imaging.resample_image(img, plan).astype(float) - truth).mean()
    assert np.abs(plan.K_out - clip["intrinsics"][f]).max() < 1.1e-5  # achieved 5.4e-6 (float32 storage)
    assert err < 8.0 and control > 1.5 * err  # achieved: 5.64 grey levels, control 2.18 x that


def _navsim_relative(origin, poses):
    """NAVSIM's SE(2) relative transform, written from its definition (sheet §4)."""
    x0, y0, th0 = origin
    dx, dy = poses[:, 0] - x0, poses[:, 1] - y0
    out = np.empty_like(poses)
    out[:, 0] = math.cos(th0) * dx + math.sin(th0) * dy
    out[:, 1] = -math.sin(th0) * dx + math.cos(th0) * dy
    out[:, 2] = np.arctan2(np.sin(poses[:, 2] - th0), np.cos(poses[:, 2] - th0))
    return out


def _navsim_pose(frame):
    q = Quaternion(*np.asarray(frame["ego2global_rotation"], float))
    return (frame["ego2global_translation"][0], frame["ego2global_translation"][1], q.yaw_pitch_roll[0])


def test_trajectory_matches_navsim(converted, raw):
    _, _, clips = converted
    frames = raw[1][LOG_A].frames
    tok = [f["token"] for f in frames]
    with_traj = [c for c in _clips_of(clips, LOG_A) if c["meta"]["available"]["trajectory"]]
    assert len(with_traj) == 3  # current frames 3, 4, 5 have 8 future frames in a 14-frame log
    crossed = False
    err = np.zeros(2)
    for clip in with_traj:
        c = tok.index(clip["meta"]["current_token"])
        assert c == tok.index(clip["meta"]["frame_tokens"][3])
        fut = np.array([_navsim_pose(frames[c + k]) for k in range(1, 9)])
        ref = _navsim_relative(_navsim_pose(frames[c]), fut)
        err = np.maximum(err, [np.abs(clip["trajectory"][:, :2] - ref[:, :2]).max(),
                               np.abs(clip["trajectory"][:, 2] - ref[:, 2]).max()])
        crossed |= bool(np.any(np.abs(fut[:, 2]) > 3.0) and np.any(np.sign(fut[:, 2]) != np.sign(fut[0, 2])))
    assert crossed  # the global heading wraps across +-pi inside a tested trajectory
    assert err[0] < 2.7e-6 and err[1] < 5.8e-8  # achieved: 1.36e-6 m, 2.9e-8 rad (float32 storage)
    for clip in _clips_of(clips, LOG_A):
        if not clip["meta"]["available"]["trajectory"]:
            assert np.all(np.isnan(clip["trajectory"]))


def test_poses_match_world(converted, world):
    _, _, clips = converted
    err = np.zeros(4)
    for clip in _clips_of(clips, LOG_A)[:3]:
        ts = [_t(x) for x in clip["meta"]["timestamps_us"]]
        T = world.T_world_ego(np.array(ts))
        T_cur = cur_ego_truth(T, 3)
        rel = rel_pose_truth(T @ CAMERAS[clip["meta"]["camera"]].T_ego_cam)
        err = np.maximum(err, [np.abs(clip["T_cur_ego"][:, :3, 3] - T_cur[:, :3, 3]).max(),
                               rot_angle(clip["T_cur_ego"][:, :3, :3], T_cur[:, :3, :3]).max(),
                               np.abs(clip["rel_pose"][:, :3, 3] - rel[:, :3, 3]).max(),
                               rot_angle(clip["rel_pose"][:, :3, :3], rel[:, :3, :3]).max()])
    # achieved: T_cur_ego 4.5e-13 m, rel_pose 2.3e-13 m; rotations 9e-16 rad (round-off: floor 1e-14)
    assert err[0] < 9e-13 and err[1] < 1e-14 and err[2] < 4.6e-13 and err[3] < 1e-14


def test_ego_status(converted, raw, world):
    _, _, clips = converted
    frames = raw[1][LOG_A].frames
    names = list(EGO_STATUS_NAMES)
    seen_unknown, seen_turn = False, False
    err = 0.0
    for clip in _clips_of(clips, LOG_A):
        t = _t(clip["meta"]["timestamps_us"][3])
        st = world.ego_state(t)
        s, valid = clip["ego_status"], clip["ego_status_valid"]
        for k in ("vx", "vy", "ax", "ay", "yaw_rate"):
            assert valid[names.index(k)]
            err = max(err, abs(s[names.index(k)] - st[k]) / max(1.0, abs(st[k])))
        assert not valid[names.index("steering")] and np.isnan(s[names.index("steering")])
        fr = next(f for f in frames if f["token"] == clip["meta"]["current_token"])
        np.testing.assert_array_equal(s[6:], fr["driving_command"].astype(np.float32))
        seen_unknown |= bool(s[9] == 1)
        seen_turn |= abs(st["yaw_rate"]) > 0.1
    assert seen_unknown and seen_turn  # can_bus[15] (yaw), not [14] (pitch), is the yaw rate
    assert err < 6e-8  # relative to max(1, |value|); achieved 2.8e-8, float32 storage rounds to at most 6e-8


def test_agents_match_world(converted, world):
    _, _, clips = converted
    clip = _clips_of(clips, LOG_A)[2]
    ag = clip["agents"]
    assert ag is not None and ag["boxes"].shape[0] == 9
    t_c = _t(clip["meta"]["timestamps_us"][3])
    T_cur = world.T_world_ego(t_c)
    R = T_cur[:3, :3]
    yaw_c = math.atan2(-R[0, 1], R[0, 0])  # pyquaternion yaw of the ego
    ids = list(ag["track_ids"])
    assert len(ids) == len(world.agents(t_c))
    err = np.zeros(3)
    for p in range(9):
        truth = {a.track_id: a for a in world.agents(t_c + 0.5 * p)}
        for a_id, a in truth.items():
            col = next(i for i, x in enumerate(ids) if x == osrc_track(a_id))
            assert ag["valid"][p, col]
            b = ag["boxes"][p, col]
            err = np.maximum(err, [np.abs(b[:3] - np.linalg.inv(T_cur)[:3] @ [*a.center, 1.0]).max(),
                                   np.abs(b[3:6] - a.size).max(),
                                   abs(math.remainder(b[6] - (a.yaw - yaw_c), 2 * math.pi))])
    assert err[0] < 1.5e-5 and err[1] < 4.6e-7 and err[2] < 2.3e-7  # achieved: 7.3e-6 m, 2.3e-7 m, 1.1e-7 rad


def osrc_track(track_id):
    """The writer's track token of a world track id."""
    import hashlib
    return hashlib.sha1(f"track/{track_id}".encode()).hexdigest()[:16]


# ------------------------------------------------------------------------------------------ frames and blobs


def test_gap_is_never_spanned(converted, raw):
    _, summary, clips = converted
    log = raw[1][LOG_GAP]
    got = _clips_of(clips, LOG_GAP)
    assert len(got) == 2 + 3  # segments of 9 and 10 frames give 9-8+1 and 10-8+1 clips
    hole = T0_US + round((9.0 + 0.5 * 9) * 1e6)  # frame 9 is not in the pickle
    assert hole not in log.timestamps_us
    for clip in got:
        ts = clip["meta"]["timestamps_us"]
        assert np.all(np.diff(ts) == 500_000)
        assert ts[-1] < hole or ts[0] > hole
    assert summary.clip_skips.get(SKIP_SHORT_CHAIN, 0) == 0  # both sides of the hole are long enough


def test_navtrain_partial_blobs(converted):
    _, summary, clips = converted
    got = sorted(_clips_of(clips, LOG_NAVTRAIN), key=lambda c: c["meta"]["timestamps_us"][0])
    # blobs exist for frames 0-5: clips starting at 0, 1, 2 have full observed frames
    assert len(got) == 3
    for start, clip in enumerate(got):
        have = [start + k < 6 for k in range(8)]
        assert clip["meta"]["available"]["image"] == have and clip["meta"]["available"]["depth"] == have
        assert all(clip["meta"]["available"]["pose"])
        assert clip["meta"]["available"]["trajectory"] == (start + 3 + 8 < 12)
    # counted in the summary: 3 navtrain clips + 3 clips holding the missing future .pcd; skipped: navtrain
    # starts 3 and 4, the 3 clips whose observed frames hold the missing JPEG, and the clip observing the
    # truncated .pcd of frame 0 (a frame record: the rest of that log converts)
    assert summary.future_unavailable == 3 + 3
    assert summary.clip_skips[SKIP_OBSERVED_MISSING] == 2 + 3 + 1
    lines = "\n".join(summary.lines())
    assert "future frame unavailable (flagged in meta): 6" in lines
    assert f"6 x {SKIP_OBSERVED_MISSING}" in lines


def test_bad_inputs_fail_or_skip_per_log(converted, raw):
    out, summary, clips = converted
    root, logs = raw
    fails = {json.loads(x)["scene"]: json.loads(x) for x in (out / "failures.jsonl").read_text().splitlines()}
    assert fails[BAD["trunc"]]["kind"] == "error" and "truncated" in fails[BAD["trunc"]]["error"]
    # files are named relative to --root, as by every source
    rel = {k: os.path.relpath(logs[BAD[k]].pickle, root) for k in ("trunc", "nocams")}
    assert fails[BAD["trunc"]]["error"].startswith(f"{rel['trunc']}: ")
    e = fails[BAD["nocams"]]
    assert e["kind"] == "error" and "frame 5" in e["error"] and "'cams'" in e["error"]
    assert rel["nocams"] in e["error"] and str(root) not in e["error"]
    e = fails[BAD["truncpcd"]]
    assert e["kind"] == "frame" and "PCD is truncated" in e["error"] and e["file"].endswith(".pcd")
    e = fails[BAD["missjpg"]]
    assert e["kind"] == "skip" and "image" in e["error"] and "missing" in e["error"]
    assert BAD["misspcd"] not in fails
    got = sorted(_clips_of(clips, BAD["misspcd"]), key=lambda c: c["meta"]["timestamps_us"][0])
    assert len(got) == 3
    assert got[0]["meta"]["available"]["depth"] == [True] * 7 + [False]
    assert got[0]["meta"]["available"]["image"] == [True] * 8
    assert summary.failed == 2 and summary.skipped == 1 and summary.frames_failed == 1
    assert {LOG_A, LOG_GAP, LOG_NAVTRAIN, BAD["misspcd"]} <= {c["meta"]["scene"] for c in clips}


# ------------------------------------------------------------------------------------------ scene filters


NAVSIM_FILTER = """_target_: navsim.common.dataclasses.SceneFilter
_convert_: 'all'

num_history_frames: 4 # number of past frames
frame_interval: null
has_route: true
max_scenes: null
log_names:
  - "{a}"
  - '{b}'
tokens:
 - "{t1}"
 - {t2}   # a comment
"""


def test_scene_filter_yaml_keeps_tokens_as_written(tmp_path):
    """NAVSIM filters are read with PyYAML; hex tokens made of digits stay strings (0123... is no octal int)."""
    p = tmp_path / "f.yaml"
    p.write_text(NAVSIM_FILTER.format(a="log_a", b="1_000", t1="0123456701234567", t2="1234567890123456"))
    f = osrc.load_scene_filter(p)
    assert f.log_names == ("log_a", "1_000") and f.tokens == {"0123456701234567", "1234567890123456"}
    assert f.ignored_keys == ("num_history_frames", "has_route")
    p.write_text("log_names: [log_a, log_b]\ntokens: null\n")  # flow lists and nulls are plain YAML
    f = osrc.load_scene_filter(p)
    assert f.log_names == ("log_a", "log_b") and f.tokens is None
    p.write_text("tokens: [a, b\n")
    with pytest.raises(BadInput, match="not valid YAML") as e:
        osrc.load_scene_filter(p)
    assert len(str(e.value).splitlines()) == 1 and str(e.value).startswith(str(p))


def test_scene_filter_yaml_via_cli(raw, tmp_path):
    from cli import cli
    root, logs = raw
    a, g = logs[LOG_A].tokens, logs[LOG_GAP].tokens
    want = [a[3], a[5], g[12], a[1], "ffffffffffffffff"]  # a[1] has too little history to be a current frame
    filt = write_scene_filter(tmp_path / "navmini.yaml", tokens=want, log_names=[LOG_A, LOG_GAP])
    out = tmp_path / "out"
    res = CliRunner().invoke(cli, ["convert", "openscene", "--root", str(root), "--out", str(out), "--split", "mini",
                                   "--scene-filter", filt, "--width", "252", "--workers", "1", "--no-progress"],
                             obj={})
    assert res.exit_code == 0, res.output
    assert "scene filter" in res.output and "not applied" in res.output
    ds = gwdata.open_dataset(out)
    got = sorted(ds[i]["meta"]["current_token"] for i in range(len(ds)))
    assert got == sorted([a[3], a[5], g[12]])
    keys = {ds[i]["meta"]["key"] for i in range(len(ds))}
    assert f"{LOG_A.replace('.', '_')}_CAM_F0_{a[3]}" in keys
    assert ds.manifest["scenes"]["total"] == 2  # log_names restrict the logs
    # the wanted tokens that made no clip are listed, so NAVSIM scenes can be checked off one by one
    assert sorted((out / "filter_missing.txt").read_text().split()) == sorted([a[1], "ffffffffffffffff"])
    assert "3 of 5 wanted tokens produced a clip" in res.output


def test_scene_filter_token_list(raw, tmp_path):
    root, logs = raw
    a = logs[LOG_A].tokens
    p = tmp_path / "tokens.txt"
    p.write_text(f"# NAVSIM tokens\n{a[4]}\n\n{a[6]}\n")
    out = tmp_path / "out"
    summary = convert("openscene", str(root), out, OPTS, _opts(scene_filter=str(p)), workers=1,
                      progress=False, limit_scenes=None)
    ds = gwdata.open_dataset(out)
    assert sorted(ds[i]["meta"]["current_token"] for i in range(len(ds))) == sorted([a[4], a[6]])
    # the unreadable pickles still fail (the filter does not hide them); the truncated PCD is never read
    assert summary.failed == 2


# ------------------------------------------------------------------------------------------ other layouts and checks


@pytest.fixture(scope="module")
def raw_all(tmp_path_factory, world):
    root = tmp_path_factory.mktemp("openscene_meta_datas")
    logs = write_openscene(root, world, [LogSpec("2021.10.11.02.57.41_veh-50_00352_00535", t0=20.0, n_frames=8,
                                                 with_anns=False)],
                           split="trainval", naming="meta_datas", scale=0.1, mixed_pcd=True,
                           lidar_channels=16, lidar_azimuth_steps=512)
    return root, logs


def test_meta_datas_naming_all_cameras(raw_all, world, tmp_path):
    root, logs = raw_all
    out = tmp_path / "out"
    summary = convert("openscene", str(root), out, ClipOptions(width=126), _opts(cameras="all"), workers=1,
                      progress=False)
    assert summary.failed == 0
    ds = gwdata.open_dataset(out)
    clips = [ds[i] for i in range(len(ds))]
    assert sorted(c["meta"]["camera"] for c in clips) == sorted(osrc.CAMERAS)
    assert {c["meta"]["split"] for c in clips} == {"trainval"}
    cams = {c.name: c for c in logs[next(iter(logs))].cameras}
    for clip in clips:
        name = clip["meta"]["camera"]
        np.testing.assert_allclose(clip["T_ego_cam"][0], cams[name].T_ego_cam, atol=1e-12)
        assert clip["agents"] is None or clip["agents"]["boxes"].shape[1] == 0
        assert not clip["meta"]["available"]["agents"]
        if name in ("CAM_B0", "CAM_L1"):
            H, W = clip["meta"]["image_hw"]
            cam = PinholeCamera("out", clip["intrinsics"][0], W, H, clip["T_ego_cam"][0])
            _, truth = world.render(cam, _t(clip["meta"]["timestamps_us"][0]))
            d = clip["depth"][0]
            m = d > 0
            with np.errstate(invalid="ignore"):
                rel = np.abs(d[m] - truth[m]) / truth[m]
            # achieved: median 0.0059 (CAM_B0), 0.0038 (CAM_L1) on 658 and 797 pixels
            assert m.sum() > 300 and np.median(np.where(np.isfinite(rel), rel, 1.0)) < 0.01


def _task(log):
    return SceneTask(scene=log.name, payload={"pickle": log.pickle, "blobs": str(Path(log.blob_dir).parent),
                                              "split": "mini"})


def _edited_task(raw, tmp_path, edit):
    """A task for a copy of LOG_A's pickle after ``edit(frames)``, reading the original blobs."""
    root, logs = raw
    log = logs[LOG_A]
    frames = pickle.loads(Path(log.pickle).read_bytes())
    edit(frames)
    p = tmp_path / f"{log.name}.pkl"
    p.write_bytes(pickle.dumps(frames))
    return SceneTask(scene=log.name, payload={"pickle": str(p), "blobs": str(root / "sensor_blobs" / "mini"),
                                              "split": "mini"})


def test_intrinsics_checked_against_image_size(raw, tmp_path):
    log = raw[1][LOG_A]

    def full_res_K(frames):  # full-resolution K with the 0.2-scale images: (960, 560) is outside 384x216
        for f in frames:
            f["cams"]["CAM_F0"]["cam_intrinsic"] = np.array([[1545.0, 0, 960], [0, 1545, 560], [0, 0, 1]])
    task = _edited_task(raw, tmp_path, full_res_K)
    with pytest.raises(BadInput, match="principal point"):
        osrc.OpenSceneSource.load_scene(task, _opts())
    data = osrc.OpenSceneSource.load_scene(_task(log), _opts())
    assert all(f.image_hw == (216, 384) for f in data.streams["CAM_F0"])
    rec = data.streams["CAM_F0"][0]
    np.testing.assert_array_equal(rec.lidar[0].T_ego_sensor, np.eye(4))
    assert rec.lidar[0].T_world_ego is None and rec.token == log.tokens[0]


def test_lidar2ego_must_be_identity(raw, tmp_path):
    task = _edited_task(raw, tmp_path,
                        lambda frames: frames[2].__setitem__("lidar2ego_translation", np.array([1.3, 0.0, 1.85])))
    with pytest.raises(BadInput, match="frame 2.*lidar2ego"):
        osrc.OpenSceneSource.load_scene(task, _opts())


def test_split_and_camera_options(raw, raw_all, tmp_path):
    root, _ = raw
    both = tmp_path / "both"
    shutil.copytree(root / "navsim_logs", both / "navsim_logs")
    (both / "meta_datas" / "test").mkdir(parents=True)
    (both / "sensor_blobs").mkdir()
    with pytest.raises(GwdataError, match="several splits"):
        osrc.OpenSceneSource(both, _opts())
    with pytest.raises(GwdataError, match="not found"):
        osrc.OpenSceneSource(both, _opts(split="trainval"))
    src = osrc.OpenSceneSource(both, _opts(split="mini"))
    with pytest.raises(GwdataError, match="sensor_blobs/mini"):
        src.list_scenes()
    assert osrc.parse_cameras(None) == ["CAM_F0"] and len(osrc.parse_cameras("all")) == 8
    assert osrc.parse_cameras("cam_b0, CAM_F0") == ["CAM_B0", "CAM_F0"]
    with pytest.raises(GwdataError, match="unknown OpenScene camera"):
        osrc.parse_cameras("CAM_FRONT")


def test_agents_keep_road_users_only():
    """anns also box traffic cones, barriers and signs; agents are road users, with a category each."""
    from gwdata.sources.openscene import _agents

    frame = {"anns": {"gt_boxes": np.arange(28, dtype=np.float64).reshape(4, 7),
                      "gt_names": np.array(["vehicle", "traffic_cone", "bicycle", "pedestrian"]),
                      "track_tokens": ["a", "b", "c", "d"]}}
    notes = []
    out = _agents(frame, np.eye(4), notes, "log/frame")
    assert out.track_ids == ["a", "c", "d"] and out.categories == ["vehicle", "cyclist", "pedestrian"]
    np.testing.assert_array_equal(out.boxes_world[:, :6], frame["anns"]["gt_boxes"][[0, 2, 3], :6])

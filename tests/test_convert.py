"""The conversion runner on a toy source built on the synthetic world: truth, resume, SIGKILL, failures,
retry, partition and merge."""

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import gwdata
from gwdata import geometry
from gwdata.assembly import ClipOptions, select_frames
from gwdata.convert import convert
from gwdata.errors import GwdataError
from gwdata.manifest import merge_manifests
from gwdata.synth import nuscenes_cameras
from tests import toy_source  # noqa: F401  (registers the toy source)
from tests.toy_source import write_toy_scene
from tests.world_truth import trajectory_truth

REPO = Path(__file__).resolve().parents[1]
OPTS = ClipOptions(width=112)
N_FRAMES = 12  # 6 s at 2 Hz -> 12 - 8 + 1 = 5 clips per scene


@pytest.fixture(scope="module")
def camera():
    return nuscenes_cameras(scale=0.1)[0]


@pytest.fixture(scope="module")
def raw(tmp_path_factory, world, camera):
    root = tmp_path_factory.mktemp("toy_raw")
    for k, t0 in enumerate([1.0, 9.0, 17.0]):
        write_toy_scene(root, f"scene-{k}", world, camera, t0, N_FRAMES)
    write_toy_scene(root, "scene-short", world, camera, 30.0, 5)
    return root


@pytest.fixture(scope="module")
def converted(raw, tmp_path_factory):
    out = tmp_path_factory.mktemp("toy_out")
    summary = convert("toy", str(raw), out, OPTS, {"split": "train"}, workers=2, progress=False)
    return out, summary


def _copy_raw(raw, dest):
    shutil.copytree(raw, dest)
    return dest


def test_select_frames_from_timestamps():
    t = [0, 100_000, 200_000, 300_000, 400_000, 500_000, 1_000_000, 1_500_000, 3_100_000, 3_600_000]
    # 0 -> 5 -> 6 -> 7, then the gap to 3.1 s; frames 1-4 start their own (short) chains at their phase
    assert select_frames(t, 0.5) == [[0, 5, 6, 7], [1], [2], [3], [4], [8, 9]]
    ten_hz = [int(1e5 * k + 5e4) for k in range(50)]
    chains = select_frames(ten_hz, 0.5)
    # every fifth frame, computed from the timestamps; the five phases give five disjoint chains
    assert chains == [list(range(p, 50, 5)) for p in range(5)]
    jitter = [0, 497_000, 1_004_000, 1_650_000, 2_150_000]
    assert select_frames(jitter, 0.5) == [[0, 1, 2], [3, 4]]


def test_converts_with_workers_and_matches_truth(converted, world, camera):
    out, summary = converted
    assert summary.failed == 0 and summary.errors == []
    assert summary.skipped == 1  # scene-short
    ds = gwdata.open_dataset(out)
    assert len(ds) == 3 * (N_FRAMES - 8 + 1)
    H, W = ds[0]["images"].shape[1:3]
    assert W == 112 and H % 14 == 0
    n_traj = 0
    for i in range(len(ds)):
        c = ds[i]
        m = c["meta"]
        t = np.array(m["timestamps_us"]) * 1e-6
        T_world_ego = world.T_world_ego(t)
        T_world_cam = T_world_ego @ camera.T_ego_cam
        for f in range(1, 8):
            want = geometry.invert_se3(T_world_cam[f]) @ T_world_cam[f - 1]
            got = c["rel_pose"][f]
            dR = got[:3, :3] @ want[:3, :3].T
            angle = np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))
            assert angle < 1e-6 and np.abs(got[:3, 3] - want[:3, 3]).max() < 1e-4
        cur = geometry.invert_se3(T_world_ego[3]) @ T_world_ego
        np.testing.assert_allclose(c["T_cur_ego"], cur, atol=1e-9)
        # the trajectory needs 8 poses after the current frame inside the scene: only each scene's first clip
        first = m["frame_tokens"][0].endswith("-000")
        assert m["available"]["trajectory"] == first
        if first:
            n_traj += 1
            truth = trajectory_truth(world, t[3], t[3] + 0.5 * np.arange(1, 9))  # the World's closed form
            np.testing.assert_allclose(c["trajectory"], truth, atol=1e-4)
        else:
            assert np.isnan(c["trajectory"]).all()
        st = world.ego_state(t[3])
        np.testing.assert_allclose(c["ego_status"][:6], [st[k] for k in ("vx", "vy", "ax", "ay", "steering",
                                                                       "yaw_rate")], atol=1e-5)
        assert c["ego_status"][6:].sum() == 1 and c["ego_status_valid"].all()
        assert c["ego_status"][9] == (0 if first else 1)  # the command rule needs the trajectory
        # pose encoding decodes back to rel_pose and the stored intrinsics
        T_dec, K_dec = geometry.pose_encoding_to_extrinsic(c["pose_enc"][1:].astype(np.float64), (H, W))
        np.testing.assert_allclose(T_dec[:, :3, 3], c["rel_pose"][1:, :3, 3], atol=1e-5)
        np.testing.assert_allclose(K_dec[:, 0, 0], c["intrinsics"][1:, 0, 0], rtol=1e-5)
    assert n_traj == 3


def test_depth_matches_world_at_lidar_pixels(converted, world, camera):
    """Each stored LiDAR depth lies within the world's true depth range over that pixel's footprint.

    At 112 px width one pixel spans ~0.7 m of ground depth at 10 m, so the test brackets the stored value by the
    truth at the pixel's four corners instead of its centre (a point lands anywhere inside its pixel).
    """
    out, _ = converted
    c = gwdata.open_dataset(out)[0]
    t = np.array(c["meta"]["timestamps_us"]) * 1e-6
    H, W = c["depth"].shape[1:]
    inside, total = 0, 0
    for f in range(8):
        d = c["depth"][f]
        v, u = np.nonzero(d)
        cam = type(camera)(name="out", K=c["intrinsics"][f].astype(np.float64), width=W, height=H,
                           T_ego_cam=camera.T_ego_cam)
        corners = np.stack([world.depth_at_pixels(cam, t[f], np.stack([u + du, v + dv], 1).astype(np.float64))
                            for du in (-0.5, 0.5) for dv in (-0.5, 0.5)])
        ok = np.isfinite(corners).all(axis=0) & (corners.max(axis=0) < 1.5 * corners.min(axis=0))  # no edges
        lo, hi = corners.min(axis=0) - 0.01, corners.max(axis=0) + 0.01
        inside += int(np.sum(ok & (d[v, u] >= lo) & (d[v, u] <= hi)))
        total += int(np.sum(ok))
    assert total > 200
    assert inside / total > 0.95, inside / total


def test_rerun_reuses_everything_and_is_identical(raw, converted, tmp_path):
    out, _ = converted
    shard_times = {p.name: p.stat().st_mtime_ns for p in (out / "shards").iterdir()}
    (out / ".gwdata" / "parts" / "scene-0.tar").write_bytes(b"a v1 part")  # no done record names it
    again = convert("toy", str(raw), out, OPTS, {"split": "train"}, workers=1, progress=False)
    assert again.converted == 0 and again.reused == 4
    # nothing changed, so nothing is re-packed: the shards are the very same files
    assert {p.name: p.stat().st_mtime_ns for p in (out / "shards").iterdir()} == shard_times
    assert not (out / ".gwdata" / "parts" / "scene-0.tar").exists()
    fresh = tmp_path / "fresh"
    convert("toy", str(raw), fresh, OPTS, {"split": "train"}, workers=1, progress=False)
    _assert_same_output(out, fresh)


def _assert_same_output(a, b):
    ma = json.loads((Path(a) / "manifest.json").read_text())
    assert (Path(a) / "manifest.json").read_bytes() == (Path(b) / "manifest.json").read_bytes()
    assert (Path(a) / "index.parquet").read_bytes() == (Path(b) / "index.parquet").read_bytes()
    for s in ma["shards"]:
        assert (Path(a) / s["path"]).read_bytes() == (Path(b) / s["path"]).read_bytes()
    assert sorted(p.name for p in (Path(a) / "shards").iterdir()) == sorted(p.name for p in (Path(b) / "shards").iterdir())


def _cli(raw, out, *extra):
    code = ("import sys; sys.path.insert(0, %r); import tests.toy_source; from cli import main; "
            "sys.argv = ['gwdata'] + sys.argv[1:]; main()" % str(REPO))
    return [sys.executable, "-c", code, "convert", "toy", "--root", str(raw), "--out", str(out), "--width", "112",
            "--no-progress", "--shard-clips", "4", *extra]


def _wait_for(pred, timeout=60.0):
    t0 = time.monotonic()
    while not pred() and time.monotonic() - t0 < timeout:
        time.sleep(0.01)


def test_sigkill_at_any_moment_then_resume_is_byte_identical(raw, tmp_path):
    ref = tmp_path / "ref"
    subprocess.run(_cli(raw, ref, "--workers", "2"), check=True, capture_output=True)
    out = tmp_path / "killed"
    done = out / ".gwdata" / "done"
    rng = random.Random(1)
    hits = 0
    # kill at start-up, mid-scene with 1 and 2 scenes done, and once every scene is done (packing shards)
    for target in (0, 1, 2, 4):
        p = subprocess.Popen(_cli(raw, out, "--workers", "2"), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             start_new_session=True)
        _wait_for(lambda: p.poll() is not None or (done.exists() and len(list(done.iterdir())) >= target))
        time.sleep(rng.uniform(0.0, 0.15))
        hits += p.poll() is None
        try:
            os.killpg(p.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        p.wait()
    assert hits >= 1  # at least one kill landed mid-run (on a fast machine later ones may find it finished)
    r = subprocess.run(_cli(raw, out, "--workers", "2"), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    _assert_same_output(ref, out)
    assert not list(out.rglob("*.tmp-*"))


def _failures(out):
    return [json.loads(x) for x in (Path(out) / "failures.jsonl").read_text().splitlines()]


def test_frame_failures_cost_only_their_clips_and_retry(raw, tmp_path):
    """A truncated LiDAR file (observed frame 3 of scene-1) fails only the 4 clips observing it; a truncated
    image (frame 9 of scene-2, only ever a future frame) is flagged unavailable in the 3 clips holding it. Both
    are frame records, the exit code stays 0, and --retry-failed redoes just those scenes, rewriting only their
    shards, to the bytes of a clean conversion."""
    root = _copy_raw(raw, tmp_path / "raw")
    good_lidar = (root / "scene-1" / "lidar" / "3.npy").read_bytes()
    good_image = (root / "scene-2" / "images" / "9.png").read_bytes()
    (root / "scene-1" / "lidar" / "3.npy").write_bytes(good_lidar[:50])  # truncated
    (root / "scene-2" / "images" / "9.png").write_bytes(good_image[:100])
    out = tmp_path / "out"
    r = subprocess.run(_cli(root, out), capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "frames failed: 2" in r.stdout and "4 clips not written" in r.stdout
    lines = _failures(out)
    assert [(x["scene"], x["kind"]) for x in lines] == [("scene-1", "frame"), ("scene-2", "frame"),
                                                         ("scene-short", "skip")]
    lidar, image = lines[0], lines[1]
    assert lidar["file"].endswith("3.npy") and lidar["token"] == "scene-1-003" and lidar["reason"]
    assert lidar["clips"] == [f"scene-1_CAM_scene-1-{c:03d}" for c in (3, 4, 5, 6)] and lidar["flagged"] == []
    assert image["file"].endswith("9.png") and image["clips"] == []
    assert image["flagged"] == [f"scene-2_CAM_scene-2-{c:03d}" for c in (5, 6, 7)]
    ds = gwdata.open_dataset(out)
    assert ds.manifest["totals"]["clips"] == 15 - 4 and "failed_scenes" not in ds.manifest
    assert ds.manifest["frame_records"] == {"frame": 2, "warning": 0}
    flagged = {c["meta"]["key"]: c["meta"]["available"]["image"] for c in ds if c["meta"]["scene"] == "scene-2"}
    for key, k in zip(image["flagged"], (7, 6, 5)):  # frame 9 sits at clip index 7, 6, 5
        assert flagged[key][k] is False and sum(flagged[key]) == 7
    shards0 = {p.name: p.stat().st_ino for p in (out / "shards").glob("*scene-0*")}
    done_before = {p.name: p.stat().st_mtime_ns for p in (out / ".gwdata" / "done").iterdir()}
    # fix the files; --retry-failed redoes only the scenes with failed frames
    (root / "scene-1" / "lidar" / "3.npy").write_bytes(good_lidar)
    (root / "scene-2" / "images" / "9.png").write_bytes(good_image)
    s = convert("toy", str(root), out, OPTS, {"split": None, "cameras": None}, retry_failed=True, progress=False,
                max_shard_clips=4)
    assert s.converted == 2 and s.failed == 0 and s.frames_failed == 0
    done_after = {p.name: p.stat().st_mtime_ns for p in (out / ".gwdata" / "done").iterdir()}
    assert {k for k in done_after if done_before.get(k) != done_after[k]} == {"scene-1.json", "scene-2.json"}
    assert {p.name: p.stat().st_ino for p in (out / "shards").glob("*scene-0*")} == shards0  # not rewritten
    assert gwdata.open_dataset(out).manifest["totals"]["clips"] == 15
    assert [x["scene"] for x in _failures(out)] == ["scene-short"]
    fresh = tmp_path / "fresh"
    subprocess.run(_cli(raw, fresh), check=True, capture_output=True)
    _assert_same_output(out, fresh)


def test_scene_level_failure_fails_the_scene(raw, tmp_path):
    root = _copy_raw(raw, tmp_path / "raw")
    (root / "scene-1" / "frames.json").write_text("{broken")
    out = tmp_path / "out"
    r = subprocess.run(_cli(root, out), capture_output=True, text=True)
    assert r.returncode == 1 and "scene-1" in r.stdout and "frames.json" in r.stdout
    err = next(x for x in _failures(out) if x["scene"] == "scene-1")
    assert err["kind"] == "error" and err["stage"] == "load" and "Traceback" in err["traceback"]
    m = json.loads((out / "manifest.json").read_text())
    assert m["failed_scenes"] == ["scene-1"] and m["totals"]["clips"] == 10


def test_partition_and_merge_equal_the_whole(raw, converted, tmp_path):
    out, _ = converted
    parts = []
    for i in range(2):
        p = tmp_path / f"part{i}"
        convert("toy", str(raw), p, OPTS, {"split": "train"}, partition=f"{i}/2", workers=1, progress=False)
        parts.append(p)
    scenes = [set(gwdata.open_dataset(p).index.column("scene").to_pylist()) for p in parts]
    assert scenes[0] and scenes[1] and not scenes[0] & scenes[1]
    merged = merge_manifests(parts, tmp_path / "merged")
    whole = gwdata.open_dataset(out)
    m = gwdata.open_dataset(tmp_path / "merged")
    assert merged["totals"]["clips"] == len(whole)
    by_key = {c["meta"]["key"]: c for c in m}
    assert set(by_key) == set(whole.keys)
    for c in whole:
        np.testing.assert_array_equal(by_key[c["meta"]["key"]]["depth"], c["depth"])


def test_options_change_redoes_scenes(raw, tmp_path):
    out = tmp_path / "o"
    convert("toy", str(raw), out, ClipOptions(width=112), {"split": None}, workers=1, progress=False,
            limit_scenes=1)
    s = convert("toy", str(raw), out, ClipOptions(width=84), {"split": None}, workers=1, progress=False,
                limit_scenes=1)
    assert s.converted == 1 and s.reused == 0
    assert gwdata.open_dataset(out)[0]["images"].shape[2] == 84


def test_bad_options_are_one_line_errors(raw, tmp_path):
    r = subprocess.run(_cli(raw, tmp_path / "x", "--partition", "3/2"), capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "partition" in r.stderr
    r = subprocess.run(_cli(raw, tmp_path / "x", "--max-depth", "400"), capture_output=True, text=True)
    assert r.returncode == 2 and "max-depth" in r.stderr and "Traceback" not in r.stderr


def test_overwrite_redoes_everything(raw, tmp_path):
    out = tmp_path / "o"
    convert("toy", str(raw), out, OPTS, {"split": None}, workers=1, progress=False, limit_scenes=2)
    s = convert("toy", str(raw), out, OPTS, {"split": None}, workers=1, progress=False, limit_scenes=2,
                overwrite=True)
    assert s.converted == 2 and s.reused == 0


def test_partitions_need_their_own_folder_and_may_be_empty(raw, tmp_path):
    out = tmp_path / "p"
    convert("toy", str(raw), out, OPTS, {"split": None}, partition="0/2", workers=1, progress=False)
    with pytest.raises(GwdataError, match="partition 0/2; give each job"):
        convert("toy", str(raw), out, OPTS, {"split": None}, partition="1/2", workers=1, progress=False)
    assert gwdata.open_dataset(out).manifest["partition"] == "0/2"  # untouched
    # a SLURM array wider than the scene list: the idle shares write empty, mergeable manifests
    empty = tmp_path / "p7"
    s = convert("toy", str(raw), empty, OPTS, {"split": None}, partition="7/8", workers=1, progress=False)
    assert s.scenes == 0 and gwdata.open_dataset(empty).manifest["totals"]["clips"] == 0
    merged = merge_manifests([out, empty], tmp_path / "m")
    assert merged["totals"]["clips"] == len(gwdata.open_dataset(out))


def test_retry_failed_refuses_changed_options(raw, tmp_path):
    out = tmp_path / "o"
    convert("toy", str(raw), out, OPTS, {"split": None}, workers=1, progress=False, limit_scenes=1)
    with pytest.raises(GwdataError, match="--retry-failed only retries failed scenes"):
        convert("toy", str(raw), out, ClipOptions(width=84), {"split": None}, retry_failed=True, progress=False,
                limit_scenes=1)
    assert (out / "manifest.json").exists()  # the good dataset is untouched


def test_every_scene_failing_prints_each_error_and_exits_1(raw, tmp_path):
    root = _copy_raw(raw, tmp_path / "raw")
    for scene in ("scene-0", "scene-1", "scene-2"):
        (root / scene / "frames.json").write_bytes(b"")
    shutil.rmtree(root / "scene-short")
    r = subprocess.run(_cli(root, tmp_path / "out"), capture_output=True, text=True)
    assert r.returncode == 1, r.stderr
    assert r.stdout.count("error: scene-") == 3 and r.stdout.count("cannot read frames table") == 3
    assert "no dataset written" in r.stdout and not (tmp_path / "out" / "manifest.json").exists()
    assert len((tmp_path / "out" / "failures.jsonl").read_text().splitlines()) == 3


def test_size_options_exclude_each_other_and_default_to_518x294():
    with pytest.raises(GwdataError, match="exclude each other"):
        ClipOptions(size=(518, 294), native_res=True)
    with pytest.raises(GwdataError, match="--native-aspect"):
        ClipOptions(size=(518, 294), native_aspect=True)
    assert ClipOptions().output_size == (518, 294)  # every source's default: they mix without reconverting
    assert ClipOptions(width=112).output_size == (112, 56)
    assert ClipOptions(native_aspect=True).output_size is None


def test_ctrl_c_prints_one_line_exits_130_and_leaves_no_worker(raw, tmp_path):
    out = tmp_path / "out"
    env = dict(os.environ, TOY_LATER_SCENES_DELAY_S="60")
    # a terminal's foreground job has SIGINT at its default; a suite started in the background (nohup, `cmd &`)
    # hands its children SIGINT ignored, and Python then installs no KeyboardInterrupt handler at all
    p = subprocess.Popen(_cli(raw, out, "--workers", "2"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env=env, start_new_session=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    done = out / ".gwdata" / "done"
    _wait_for(lambda: p.poll() is not None or (done.exists() and any(done.iterdir())))
    assert p.poll() is None  # the first scene is done, the other three take 60 s each: still running
    os.killpg(p.pid, signal.SIGINT)  # what a terminal's Ctrl-C does: the whole foreground group
    stdout, stderr = p.communicate(timeout=60)
    assert p.returncode == 130
    assert stderr.strip() == "interrupted: rerun the same command to resume"
    assert "Traceback" not in stdout + stderr and "KeyboardInterrupt" not in stdout + stderr
    time.sleep(0.2)
    with pytest.raises(ProcessLookupError):  # no worker of that process group outlived the interrupt
        os.killpg(p.pid, 0)
    assert not (out / "manifest.json").exists()
    r = subprocess.run(_cli(raw, out, "--workers", "2"), capture_output=True, text=True)
    assert r.returncode == 0 and "already done" in r.stdout and not list(out.rglob("*.tmp-*"))


def test_out_and_root_may_not_hold_each_other(raw, tmp_path):
    root = _copy_raw(raw, tmp_path / "raw")
    for out, what in ((root, "is the --root folder itself"), (root / "converted", "--out lies inside --root"),
                      (tmp_path, "--root lies inside --out")):
        with pytest.raises(GwdataError, match=what):
            convert("toy", str(root), out, OPTS, {"split": None}, workers=1, progress=False)
    r = subprocess.run(_cli(root, root / "x"), capture_output=True, text=True)
    assert r.returncode == 2 and "--out lies inside --root" in r.stderr and r.stderr.count("\n") == 1


def test_another_job_in_out_says_what_overwrite_deletes(raw, tmp_path):
    out = tmp_path / "o"
    convert("toy", str(raw), out, OPTS, {"split": None}, workers=1, progress=False)
    with pytest.raises(GwdataError) as e:
        convert("toy", str(raw), out, OPTS, {"split": None}, partition="0/2", workers=1, progress=False)
    msg = str(e.value)
    assert "already holds a conversion of toy/all, all scenes" in msg and "\n" not in msg
    assert "--overwrite would delete its 15 clips in 3 shards" in msg and "the 4 finished scenes" in msg


def test_stale_temps_only_the_projects_own(raw, tmp_path):
    from gwdata.atomic import remove_stale_temps

    out = tmp_path / "o"
    dead = 2 ** 22 + 12345  # above the kernel's default pid_max: never a live process
    (out / "shards").mkdir(parents=True)
    (out / "mine").mkdir()
    ours = [out / f"manifest.json.tmp-{dead}", out / "shards" / f"toy-train-scene-0-000000.tar.tmp-{dead}"]
    theirs = [out / "mine" / f"data.tar.tmp-{dead}",     # not a folder the runner writes
              out / f"notes.txt.tmp-{dead}",             # not a name the runner writes
              out / "shards" / "x.tar.tmp-abc",          # not a pid suffix
              out / "shards" / f"y.tar.tmp-{os.getppid()}"]  # its writer is alive
    for f in ours + theirs:
        f.write_bytes(b"x")
    convert("toy", str(raw), out, OPTS, {"split": None}, workers=1, progress=False)
    assert not any(f.exists() for f in ours) and all(f.exists() for f in theirs)
    assert remove_stale_temps(out / "mine", ["*.tar"]) == [out / "mine" / f"data.tar.tmp-{dead}"]


def test_shards_are_hard_links_of_the_parts_or_copies_without_links(raw, converted, tmp_path, monkeypatch):
    out, _ = converted
    shard = next((out / "shards").iterdir())
    assert os.path.samefile(shard, out / ".gwdata" / "parts" / shard.name)  # stored once on disk

    def no_links(*_a, **_k):
        raise OSError("hard links not supported here")

    monkeypatch.setattr(os, "link", no_links)
    copied = tmp_path / "copied"
    convert("toy", str(raw), copied, OPTS, {"split": "train"}, workers=1, progress=False)
    _assert_same_output(out, copied)
    assert all(p.stat().st_nlink == 1 for p in (copied / "shards").iterdir())

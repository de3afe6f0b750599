"""Depth that the source has but that is (nearly) empty after the range cut is flagged, never stored as
available zeros (issue 11, item 2).

A frame like that is unavailable in ``meta.available.depth``, named in failures.jsonl as a ``warning`` and counted
in the summary; a scene whose every frame is like that fails ("depth looks like millimetres: median 8400 m").
Tested with the synthetic world's dense depth written in millimetres (the ParallelDomain writer's
``depth_scale`` fault option) and with LiDAR in millimetres.
"""

import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

import gwdata
from gwdata.assembly import SKIP_OBSERVED_MISSING, ClipOptions
from gwdata.convert import convert
from gwdata.sources import dgp, register
from gwdata.sources.base import FrameRecord, LidarRef, SceneData, SceneTask, Source, SourceInfo
from gwdata.synth.dgp_writer import write_paralleldomain, write_realdrivesim

MM = 1000.0
PARTIAL, ALL_MM = "scene_000000", "scene_000001"
LOST = 2  # the frame written in millimetres in the partial scenes
OPTS = dict(n_obs=2, n_fut=1)  # clips [0 1 | 2], [1 2 | 3], [2 3 | 4], [3 4 | 5]


def _failures(out):
    return [json.loads(x) for x in (Path(out) / "failures.jsonl").read_text().splitlines()]


def _clips(out):
    ds = gwdata.open_dataset(out, fields=["meta", "depth"])
    return [ds[i] for i in range(len(ds))]


def _check_partial_scene(out, summary, scene, lost_file, lost_token):
    """Frame LOST is flagged: two clips observing it are not written, the one holding it as future is flagged."""
    warn = [r for r in _failures(out) if r["kind"] == "warning"]
    assert len(warn) == 1 and summary.frame_warnings == 1
    (w,) = warn
    # named relative to --root, as by every source
    assert w["scene"] == scene and w["token"] == lost_token and not os.path.isabs(w["file"])
    assert str(lost_file).endswith(os.sep + w["file"]) and os.sep in w["file"]
    assert "depth empty after the range cut [1, 150] m" in w["reason"] and len(w["reason"].splitlines()) == 1
    assert len(w["clips"]) == 2 and len(w["flagged"]) == 1
    clips = sorted((c for c in _clips(out) if c["meta"]["scene"] == scene), key=lambda c: c["meta"]["timestamps_us"])
    assert [c["meta"]["available"]["depth"] for c in clips] == [[True, True, False], [True, True, True]]
    assert clips[0]["meta"]["key"] == w["flagged"][0]
    assert not clips[0]["depth"][2].any() and all(clips[0]["depth"][k].any() for k in (0, 1))
    rec = json.loads((Path(out) / ".gwdata" / "done" / f"{scene}.json").read_text())
    assert rec["clip_skips"] == {SKIP_OBSERVED_MISSING: 2}
    assert any("warning" in line or "quality" in line for line in summary.lines())


# ------------------------------------------------------------------------------------------------ dense (PD)


@pytest.fixture(scope="module")
def pd_mm(tmp_path_factory, world):
    root = str(tmp_path_factory.mktemp("pd_mm_raw"))
    info = write_paralleldomain(root, world, scale=0.125, scenes=[
        {"name": PARTIAL, "t0": 2.0, "n_frames": 6, "depth_scale": MM, "depth_scale_frames": (LOST,)},
        {"name": ALL_MM, "t0": 10.0, "n_frames": 6, "depth_scale": MM}])
    out = tmp_path_factory.mktemp("pd_mm_out")
    summary = convert("paralleldomain", root, out, ClipOptions(step_s=0.1, native_res=True, **OPTS),
                      {"split": None, "cameras": None}, workers=1, progress=False, echo=lambda *_: None)
    return {s["name"]: s for s in info}, out, summary


def test_dense_millimetre_frame_is_flagged_and_warned(pd_mm):
    info, out, summary = pd_mm
    s = info[PARTIAL]
    lost = os.path.join(s["dir"], "depth", "yaw-0", f"{s['stems'][LOST]}.npz")
    _check_partial_scene(out, summary, PARTIAL, lost, s["stems"][LOST])


def test_dense_millimetre_scene_is_an_error_naming_the_median(pd_mm):
    info, out, summary = pd_mm
    (err,) = [r for r in _failures(out) if r["kind"] == "error"]
    assert err["scene"] == ALL_MM and summary.failed == 1 and len(err["error"].splitlines()) == 1
    m = re.search(r"depth looks like millimetres: median ([0-9.e+]+) m", err["error"])
    assert m, err["error"]
    s = info[ALL_MM]
    # names the first such file, relative to --root
    assert err["error"].startswith(os.path.join(os.path.basename(s["dir"]), "depth", "yaw-0"))
    # the median the message quotes is that of the raw samples in view (sky included, as the source wrote it)
    medians = []
    for stem in s["stems"]:  # every frame is in some clip
        raw = dgp.read_depth_npz(os.path.join(s["dir"], "depth", "yaw-0", f"{stem}.npz"))
        medians.append(np.median(raw[np.isfinite(raw) & (raw > 0)]))
    assert float(m.group(1)) == pytest.approx(np.median(medians), rel=0.02)
    assert not [c for c in _clips(out) if c["meta"]["scene"] == ALL_MM]


def test_realdrivesim_millimetre_scene_is_an_error(world, tmp_path):
    root = str(tmp_path / "raw")
    write_realdrivesim(root, world, scale=0.0625, scenes=[{"name": "scene_000001", "n_frames": 4, "depth_scale": MM}])
    out = tmp_path / "out"
    summary = convert("realdrivesim", root, out, ClipOptions(native_res=True, **OPTS), {"cameras": None},
                      workers=1, progress=False, echo=lambda *_: None)
    (err,) = _failures(out)
    assert summary.failed == 1 and err["kind"] == "error" and "depth looks like millimetres: median" in err["error"]


# ------------------------------------------------------------------------------------------------ LiDAR


@register
class MillimetreLidarSource(Source):
    """ROOT/<scene>/<i>.npy: a wall of points 10 m ahead per frame (some written in mm), a grey image."""
    info = SourceInfo(name="quality_mm_lidar", version="1", ego_origin="rear_axle_ground", depth_kind="lidar",
                      default_camera="CAM", cameras=("CAM",))

    def list_scenes(self):
        return [SceneTask(p.name, str(p)) for p in sorted(Path(self.root).iterdir())]

    @classmethod
    def load_scene(cls, task, options):
        folder = task.payload
        K = np.array([[50.0, 0, 39.5], [0, 50.0, 29.5], [0, 0, 1]])
        frames = [FrameRecord(f"{task.scene}-{i}", i * 500_000, os.path.join(folder, "grey.png"), K, np.eye(4),
                              np.eye(4), (60, 80), None, [LidarRef(os.path.join(folder, f"{i}.npy"), np.eye(4))])
                  for i in range(6)]
        return SceneData(task.scene, {"CAM": frames})

    @classmethod
    def read_points(cls, path):
        return np.load(path).astype(np.float64)


@pytest.fixture(scope="module")
def lidar_root(tmp_path_factory):
    import cv2

    root = tmp_path_factory.mktemp("mm_lidar_raw")
    x, y = np.meshgrid(np.arange(-10, 10, 0.1), np.arange(-8, 8, 0.1))
    wall = np.stack([x.ravel(), y.ravel(), np.full(x.size, 10.0)], 1).astype(np.float32)
    for scene, mm_frames in ((PARTIAL, (LOST,)), (ALL_MM, range(6))):
        (root / scene).mkdir()
        cv2.imwrite(str(root / scene / "grey.png"), np.full((60, 80, 3), 128, np.uint8))
        for i in range(6):
            np.save(root / scene / f"{i}.npy", wall * (MM if i in mm_frames else 1.0))
    return root


def test_lidar_in_millimetres(lidar_root, tmp_path):
    out = tmp_path / "out"
    summary = convert("quality_mm_lidar", str(lidar_root), out, ClipOptions(size=(56, 42), **OPTS), {}, workers=1,
                      progress=False, echo=lambda *_: None)
    _check_partial_scene(out, summary, PARTIAL, lidar_root / PARTIAL / f"{LOST}.npy", f"{PARTIAL}-{LOST}")
    (err,) = [r for r in _failures(out) if r["kind"] == "error"]
    assert err["scene"] == ALL_MM
    assert "depth looks like millimetres: median 1e+04 m" in err["error"]
    assert err["error"].startswith(f"{ALL_MM}/0.npy: ")


def test_a_range_cut_below_the_scene_fails_it_with_the_reason(lidar_root, tmp_path):
    """--max-depth 5 in front of a wall 10 m away keeps nothing: not a unit error, said as such."""
    out = tmp_path / "out"
    summary = convert("quality_mm_lidar", str(lidar_root), out, ClipOptions(size=(56, 42), max_depth=5.0, **OPTS),
                      {}, workers=1, progress=False, limit_scenes=1, echo=lambda *_: None)
    (err,) = _failures(out)
    assert err["kind"] == "error" and summary.failed == 1
    assert "depth lies beyond --max-depth on all 6 frames: median 10 m" in err["error"]

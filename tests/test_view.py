"""`gwdata view`: the written .rrd read back through Rerun's own reader (rerun.chunk.RrdReader) and checked against
the clips it came from: entities, back-projected depth = point maps, trajectory, boxes, availability, predictions.

Skipped without the optional Rerun SDK (requirements-view.txt), except under CI=true, where it must be there."""

import os
from collections import defaultdict

import numpy as np
import pytest
from click.testing import CliRunner

import gwdata
from gwdata import geometry
from gwdata.commands import cli
from gwdata.manifest import DatasetWriter
from gwdata.view import entities as ent
from tests.clipfactory import make_clip

if os.environ.get("CI") == "true":
    import rerun  # noqa: F401  (CI installs the view extra: a missing SDK fails here)
else:
    pytest.importorskip("rerun", reason="no optional Rerun SDK (pip install -r requirements-view.txt)")

pytestmark = pytest.mark.usefixtures("one_torch_thread")


class Recording:
    """Every logged row of an .rrd: {entity path: [(frame index or None when static, {component: value})]}."""

    def __init__(self, path):
        from rerun.chunk import RrdReader

        self.rows = defaultdict(list)
        for chunk in RrdReader(path).stream().to_chunks():
            rb = chunk.to_record_batch()
            names = rb.schema.names
            frames = rb.column("frame").to_pylist() if "frame" in names else [None] * rb.num_rows
            for r in range(rb.num_rows):
                self.rows[chunk.entity_path].append(
                    (frames[r], {n: rb.column(n)[r].as_py() for n in names if ":" in n}))

    def get(self, entity, component, frame="any"):
        """The one value of ``component`` logged at ``entity`` (at ``frame``); None when there is none."""
        vals = [c[component] for f, c in self.rows.get(entity, ()) if component in c and (frame == "any" or f == frame)]
        assert len(vals) <= 1, (entity, component, frame, len(vals))
        return vals[0] if vals else None

    def texts(self, entity):
        return [c["TextLog:text"][0] for _, c in self.rows.get(entity, ()) if "TextLog:text" in c]


def mat3(col_major) -> np.ndarray:
    """Rerun stores 3x3 matrices column-major."""
    return np.asarray(col_major, np.float64).reshape(3, 3).T


def backproject(rec, key, t):
    """The logged depth of clip ``key``'s frame t unprojected with the logged Pinhole at Rerun's pixel centres
    (u + 0.5, v + 0.5) and mapped by the logged Transform3D: points (H, W, 3) in the clip frame, valid mask."""
    path = ent.frame_path(key, t)
    fmt = rec.get(f"{path}/depth", "DepthImage:format")[0]
    W, H = fmt["width"], fmt["height"]
    q = np.frombuffer(bytes(rec.get(f"{path}/depth", "DepthImage:buffer")[0]), np.uint16).reshape(H, W)
    z = q.astype(np.float64) / rec.get(f"{path}/depth", "DepthImage:meter")[0]
    K = mat3(rec.get(path, "Pinhole:image_from_camera")[0])
    assert rec.get(path, "Pinhole:resolution")[0] == [W, H]
    v, u = np.mgrid[0:H, 0:W].astype(np.float64) + 0.5
    cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], -1)
    R = mat3(rec.get(path, "Transform3D:mat3x3")[0])
    tr = np.asarray(rec.get(path, "Transform3D:translation")[0])
    return cam @ R.T + tr, z > 0


def view(args):
    r = CliRunner().invoke(cli, ["view", *map(str, args)], obj={})
    assert r.exit_code == 0, r.output
    return r.output


def test_rerun_pinhole_puts_pixel_corners_on_integers():
    """Rerun's own default principal point for a W x H image is (W/2, H/2), the image centre in its convention;
    in gwdata's (integer = pixel centre) that centre is ((W-1)/2, (H-1)/2): rerun_intrinsics adds the half pixel."""
    import rerun as rr

    W, H, f = 12, 8, 10.0
    rr_K = mat3(rr.Pinhole(focal_length=f, width=W, height=H).image_from_camera.pa_array.to_pylist()[0])
    ours = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]])
    np.testing.assert_array_equal(ent.rerun_intrinsics(ours), rr_K)
    np.testing.assert_array_equal(ent.gwdata_intrinsics(ent.rerun_intrinsics(ours)), ours)


@pytest.fixture(scope="module")
def converted_view(tiny_mix, tmp_path_factory):
    """The tiny mix's converted clips, 2 per source, written into one recording."""
    out = tmp_path_factory.mktemp("view") / "mix.rrd"
    printed = view([tiny_mix.mix, "--clips", 2, "--out", out])
    return out, printed, Recording(out)


def test_view_of_a_mix_logs_every_chosen_clip(converted_view, tiny_mix):
    out, printed, rec = converted_view
    assert f"rerun {out}" in printed
    for source, folder in tiny_mix.datasets.items():
        ds = gwdata.open_dataset(folder)
        for i in (0, len(ds) - 1):  # 2 evenly spaced clips: the first and the last
            c = ds[i]
            key, F = c["meta"]["key"], len(c["meta"]["frame_tokens"])
            # Rerun's axis codes: Up 1, Down 2, Right 3, Left 4, Forward 5, Back 6
            assert rec.get(ent.clip_root(key), "ViewCoordinates:xyz") == [[5, 4, 1]]  # FLU, static
            for t in range(F):
                path = ent.frame_path(key, t)
                assert rec.get(path, "Pinhole:camera_xyz", frame=t) == [[3, 2, 5]]  # RDF: OpenCV camera axes
                # the stored JPEG bytes, passed through
                blob = bytes(rec.get(f"{path}/image", "EncodedImage:blob", frame=t)[0])
                assert blob == ds.read_members(i)[f"f{t}.jpg"]
                pts, valid = backproject(rec, key, t)
                np.testing.assert_array_equal(valid, c["depth"][t] > 0)
                T = c["T_cur_ego"][t] @ c["T_ego_cam"][t]
                want = c["points"][t].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
                np.testing.assert_allclose(pts[valid], want[valid], rtol=1e-5, atol=2e-5 * np.abs(want).max())


def test_trajectory_boxes_and_status_equal_the_clip(converted_view, tiny_mix):
    _, _, rec = converted_view
    ds = gwdata.open_dataset(tiny_mix.datasets["openscene"])
    c = ds[0]
    meta = c["meta"]
    key, cur = meta["key"], meta["n_obs"] - 1
    root = ent.clip_root(key)
    assert meta["available"]["trajectory"] and meta["available"]["agents"]
    strip = np.asarray(rec.get(f"{root}/truth/trajectory", "LineStrips3D:strips", frame=cur)[0])
    np.testing.assert_allclose(strip[1:, :2], c["trajectory"][:, :2], rtol=1e-6)
    np.testing.assert_array_equal(strip[0], 0)
    arrows = np.asarray(rec.get(f"{root}/truth/trajectory/poses", "Arrows3D:vectors", frame=cur))
    np.testing.assert_allclose(np.arctan2(arrows[:, 1], arrows[:, 0]), c["trajectory"][:, 2], atol=1e-6)
    boxes, valid = c["agents"]["boxes"][0], c["agents"]["valid"][0]
    assert valid.any()
    b = boxes[valid]
    np.testing.assert_allclose(rec.get(f"{root}/truth/agents", "Boxes3D:centers", frame=cur), b[:, :3], rtol=1e-6)
    np.testing.assert_allclose(rec.get(f"{root}/truth/agents", "Boxes3D:half_sizes", frame=cur), b[:, 3:6] / 2,
                               rtol=1e-6)
    q = np.asarray(rec.get(f"{root}/truth/agents", "Boxes3D:quaternions", frame=cur))
    np.testing.assert_allclose(2 * np.arctan2(q[:, 2], q[:, 3]), b[:, 6], atol=1e-6)
    labels = rec.get(f"{root}/truth/agents", "Boxes3D:labels", frame=cur)
    assert [s.split()[0] for s in labels] == list(c["agents"]["categories"][valid])
    # nuPlan's Pacifica footprint, centred 1.461 m ahead of OpenScene's rear-axle origin
    assert meta["ego_origin"] == "rear_axle"
    np.testing.assert_allclose(rec.get(f"{root}/truth/ego", "Boxes3D:centers", frame=cur), [[1.461, 0, 0]], atol=1e-6)
    np.testing.assert_allclose(rec.get(f"{root}/truth/ego", "Boxes3D:half_sizes", frame=cur),
                               [[5.176 / 2, 2.297 / 2, 1.777 / 2]], atol=1e-6)
    path = np.asarray(rec.get(f"{root}/truth/ego_path", "LineStrips3D:strips", frame=cur)[0])
    np.testing.assert_allclose(path, c["T_cur_ego"][:, :3, 3], atol=1e-5)
    vx = rec.get(f"{root}/truth/ego_status/vx", "Scalars:scalars", frame=cur)
    np.testing.assert_allclose(vx, [c["ego_status"][0]], rtol=1e-6)
    assert rec.get(f"{root}/truth/ego_status/steering", "Scalars:scalars") is None  # unknown for OpenScene
    assert "ego status: steering unknown" in rec.texts(f"{root}/availability")


def test_unavailable_frames_are_marked_not_zero(tmp_path):
    clip = make_clip(key="gap", image_available=[True, True, False, True, True, True, True, True])
    clip["meta"]["available"]["depth"][5] = False
    clip["depth"][5] = 0
    clip["meta"]["available"]["trajectory"] = False
    clip["trajectory"][:] = np.nan
    folder = tmp_path / "toy"
    header = {"source": "toy", "split": "train", "converter": {"name": "toy", "version": "1"}, "options": {},
              "options_hash": "0" * 16}
    w = DatasetWriter(folder, header, prefix="toy-train")
    w.add(clip)
    w.close()
    out = tmp_path / "gap.rrd"
    view([folder, "--out", out])
    rec = Recording(out)
    root, key = ent.clip_root("gap"), "gap"
    texts = rec.texts(f"{root}/availability")
    assert "frame 2: image unavailable" in texts and "frame 5: depth unavailable" in texts
    assert "future trajectory unavailable" in texts
    assert rec.get(f"{ent.frame_path(key, 2)}/image", "EncodedImage:blob") is None  # no image, not a black one
    assert rec.get(f"{ent.frame_path(key, 5)}/depth", "DepthImage:buffer") is None
    assert rec.get(f"{ent.frame_path(key, 1)}/image", "EncodedImage:blob") is not None
    assert rec.get(f"{root}/truth/trajectory", "LineStrips3D:strips") is None
    # frame 2 is still placed (its depth and pose are known)
    pts, valid = backproject(rec, key, 2)
    assert valid.any()


def test_view_refuses_bad_input_in_one_line(tiny_mix, tmp_path):
    r = CliRunner().invoke(cli, ["view", str(tmp_path / "nothing")], obj={})
    assert r.exit_code == 2 and "no such dataset folder or mix manifest" in r.output
    r = CliRunner().invoke(cli, ["view", str(tiny_mix.mix), "--source", "kitti"], obj={})
    assert r.exit_code == 2 and "--source kitti" in r.output and len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(cli, ["view", str(tiny_mix.datasets["nuscenes"]), "--clip", "nope"], obj={})
    assert r.exit_code == 2 and "--clip nope" in r.output


def test_view_without_rerun_says_how_to_install(monkeypatch, tiny_mix, tmp_path):
    import sys

    monkeypatch.setitem(sys.modules, "rerun", None)  # import rerun -> ImportError
    r = CliRunner().invoke(cli, ["view", str(tiny_mix.mix), "--out", str(tmp_path / "x.rrd")], obj={})
    assert r.exit_code == 2 and "pip install -r requirements-view.txt" in r.output
    assert len(r.output.strip().splitlines()) == 1 and not (tmp_path / "x.rrd").exists()


@pytest.fixture(scope="module")
def tiny_checkpoint(tiny_mix, tmp_path_factory):
    """A tiny stage-3 run (world model and planner) of 1 step on the tiny mix's OpenScene clips."""
    from gwmodel.train.command import resolve_config
    from gwmodel.train.trainer import TrainSpec, train

    out = tmp_path_factory.mktemp("view_run") / "run"
    cfg = resolve_config("tiny", "3", 1, 2, None, None, None, None, ())
    assert train(TrainSpec(data=str(tiny_mix.datasets["openscene"]), stage="3", cfg=cfg, out=out, progress=False),
                 echo=lambda *a, **k: None) == 0
    return out


def test_checkpoint_predictions_are_logged_beside_the_truth(tiny_checkpoint, tiny_mix, tmp_path):
    from gwmodel.view_predictor import CheckpointPredictor

    folder = tiny_mix.datasets["openscene"]
    ds = gwdata.open_dataset(folder)
    key = ds.keys[0]
    out = tmp_path / "pred.rrd"
    printed = view([folder, "--clip", key, "--checkpoint", tiny_checkpoint, "--out", out])
    assert "stage 3 forward" in printed
    rec = Recording(out)
    c = ds[0]
    pred = CheckpointPredictor(tiny_checkpoint).predict([c])[0]
    n_obs = c["meta"]["n_obs"]
    assert pred["frames"] == n_obs and len(pred["future_depth"]) == c["meta"]["n_fut"]
    T_true = c["T_cur_ego"] @ c["T_ego_cam"]
    T_pred = T_true[0]
    for t in range(n_obs):
        path = ent.frame_path(key, t, "model")
        if t:
            T_pred = T_pred @ geometry.invert_se3(pred["rel_pose"][t])
        np.testing.assert_allclose(rec.get(path, "Transform3D:translation", frame=t)[0], T_pred[:3, 3],
                                   rtol=1e-5, atol=1e-5)
        fmt = rec.get(f"{path}/depth", "DepthImage:format", frame=t)[0]
        d = np.frombuffer(bytes(rec.get(f"{path}/depth", "DepthImage:buffer", frame=t)[0]), np.float32)
        np.testing.assert_allclose(d.reshape(fmt["height"], fmt["width"]), pred["depth"][t], rtol=1e-6)
        pts = np.asarray(rec.get(f"/clips/{key}/model/points/{t}", "Points3D:positions", frame=t))
        np.testing.assert_allclose(pts, pred["points"][t].reshape(-1, 3), rtol=1e-6)
    for k in range(c["meta"]["n_fut"]):
        path = ent.future_path(key, k)
        np.testing.assert_allclose(rec.get(path, "Transform3D:translation", frame=n_obs + k)[0],
                                   T_true[n_obs + k][:3, 3], rtol=1e-6, atol=1e-6)
        assert rec.get(f"{path}/depth", "DepthImage:buffer", frame=n_obs + k) is not None
    best = int(np.argmax(pred["scores"]))
    strip = np.asarray(rec.get(f"/clips/{key}/model/trajectory", "LineStrips3D:strips", frame=n_obs - 1)[0])
    np.testing.assert_allclose(strip[1:, :2], pred["trajectories"][best][:, :2], rtol=1e-5, atol=1e-6)
    labels = rec.get(f"/clips/{key}/model/proposals", "LineStrips3D:labels", frame=n_obs - 1)
    assert len(labels) == min(5, len(pred["scores"])) and labels[0] == f"p={pred['scores'][best]:.2f}"
    # the truth is still there beside the prediction
    assert rec.get(ent.frame_path(key, 0), "Pinhole:image_from_camera", frame=0) is not None


def test_demo_ends_by_printing_view_commands_that_parse(tmp_path):
    import shlex

    from gwdata.commands.demo import view_lines
    from tests.test_readme import parse_against_cli

    cmds = [shlex.split(ln.split("gwdata ", 1)[1]) for ln in view_lines(tmp_path) if "gwdata view" in ln]
    assert [c[1] for c in cmds] == [str(tmp_path / "manifests" / "demo.mix.json")] * 2
    assert "--checkpoint" in cmds[1]
    for c in cmds:
        assert parse_against_cli(c).name == "view"


def test_the_installed_rerun_is_the_pinned_release():
    """The reader above is written against one release's .rrd API: the pin, the extra and the install hint agree."""
    import tomllib
    from pathlib import Path

    import rerun

    from gwdata.view import INSTALL_HINT, RERUN_VERSION

    repo = Path(__file__).resolve().parents[1]
    assert rerun.__version__ == RERUN_VERSION and RERUN_VERSION in INSTALL_HINT
    assert f"rerun-sdk=={RERUN_VERSION}" in (repo / "requirements-view.txt").read_text().split()
    extras = tomllib.loads((repo / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    assert extras["view"] == [f"rerun-sdk=={RERUN_VERSION}"]

"""Pincushion undistortion leaves black corners: no depth there, and meta records the valid share (issue 11,
item 4).

A one-camera source whose LiDAR is a dense wall of points 10 m ahead, so that every output pixel would receive
depth if nothing stopped it; the image is a uniform grey, so the undistorted corners that the native image does
not cover come out black.
"""

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

import gwdata
from gwdata import imaging, undistorted_region
from gwdata.assembly import ClipOptions
from gwdata.convert import convert
from gwdata.sources import register
from gwdata.sources.base import FrameRecord, LidarRef, SceneData, SceneTask, Source, SourceInfo

NATIVE_HW = (120, 160)
K = np.array([[100.0, 0, 79.5], [0, 100.0, 59.5], [0, 0, 1]])
PINCUSHION = np.array([0.35, 0.08, 0.0, 0.0, 0.0])
BARREL = np.array([-0.30, 0.08, 0.0, 0.0, 0.0])
SIZE = (112, 84)  # 4:3 like the native image: no crop, so the corners are the undistortion's own


@register
class WallSource(Source):
    """ROOT/<scene>/ holds grey.png and wall.npy; the scene name picks the lens (pinhole, pincushion, barrel)."""
    info = SourceInfo(name="quality_wall", version="1", ego_origin="rear_axle_ground", depth_kind="lidar",
                      default_camera="CAM", cameras=("CAM",))

    def list_scenes(self):
        return [SceneTask(p.name, str(p)) for p in sorted(Path(self.root).iterdir())]

    @classmethod
    def load_scene(cls, task, options):
        d = {"pinhole": None, "pincushion": PINCUSHION, "barrel": BARREL}[task.scene]
        folder = task.payload
        frames = [FrameRecord(f"{task.scene}-{i}", i * 500_000, os.path.join(folder, "grey.png"), K, np.eye(4),
                              np.eye(4), NATIVE_HW, d, [LidarRef(os.path.join(folder, "wall.npy"), np.eye(4))])
                  for i in range(2)]
        return SceneData(task.scene, {"CAM": frames})

    @classmethod
    def read_points(cls, path):
        return np.load(path).astype(np.float64)


@pytest.fixture(scope="module")
def converted(tmp_path_factory):
    root = tmp_path_factory.mktemp("wall_raw")
    x, y = np.meshgrid(np.arange(-12, 12, 0.04), np.arange(-9, 9, 0.04))
    wall = np.stack([x.ravel(), y.ravel(), np.full(x.size, 10.0)], 1).astype(np.float32)
    for scene in ("pinhole", "pincushion", "barrel"):
        (root / scene).mkdir()
        cv2.imwrite(str(root / scene / "grey.png"), np.full(NATIVE_HW + (3,), 200, np.uint8))
        np.save(root / scene / "wall.npy", wall)
    out = tmp_path_factory.mktemp("wall_out")
    summary = convert("quality_wall", str(root), out, ClipOptions(n_obs=1, n_fut=1, size=SIZE), {}, workers=1,
                      progress=False, echo=lambda *_: None)
    assert summary.failed == 0
    ds = gwdata.open_dataset(out, fields=["meta", "images", "depth"])
    return {ds[i]["meta"]["scene"]: ds[i] for i in range(len(ds))}


def test_pincushion_corners_carry_no_depth(converted):
    c = converted["pincushion"]
    share = c["meta"]["valid_share"]
    assert len(share) == 2 and share[0] == share[1]
    assert 0.6 < share[0] < 0.98  # the corners are lost, most of the image is not
    for i in range(2):
        img, depth = c["images"][i].astype(int), c["depth"][i]
        black = img.max(axis=-1) < 40  # outside the native image: border black
        assert black[0, 0] and black[-1, -1] and not black[SIZE[1] // 2, SIZE[0] // 2]
        assert not (depth[black] > 0).any(), "depth on pixels that show nothing"
        has = depth > 0
        assert abs(has.mean() - share[i]) < 0.02  # the wall fills every valid pixel
        # the valid region is where the image is the full grey (up to JPEG ringing at its border)
        inner = cv2.erode(has.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        assert np.abs(img[inner] - 200).max() <= 12
        np.testing.assert_allclose(depth[has], 10.0, atol=1.0 / 256)


def test_pinhole_and_barrel_lose_nothing(converted):
    for scene in ("pinhole", "barrel"):
        c = converted[scene]
        assert c["meta"]["valid_share"] == [1.0, 1.0], scene
        assert (c["depth"] > 0).all(), scene  # every output pixel keeps its depth


def test_mask_matches_the_undistorter_remap():
    """The mask is exactly the output pixels into which the remap blends no border: undistort a white image."""
    plan = imaging.plan_output(K, NATIVE_HW, size=SIZE)
    white = np.full(NATIVE_HW + (3,), 255, np.uint8)
    out = imaging.Undistorter()(white, K, PINCUSHION, plan)
    mask = undistorted_region.valid_mask(K, PINCUSHION, plan, NATIVE_HW, imaging.Undistorter.OVERSAMPLE)
    assert mask.shape == plan.out_hw and 0 < mask.mean() < 1
    assert (out[mask] >= 254).all()  # inside: nothing black blended in (fixed-point remap: 1 grey level)
    # outside: black blended in, save a few border pixels whose taps sit within the remap's 1/32 px rounding of
    # the native edge (the mask keeps to the safe side)
    white_outside = ~mask & (out.min(axis=-1) >= 254)
    assert white_outside.sum() < 0.01 * (~mask).sum()
    assert not (white_outside & ~cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)).any()
    assert undistorted_region.share(mask) == round(float(mask.mean()), 6)


def test_mask_of_an_image_decoded_at_reduced_scale():
    """A JPEG decoded at 1/2 scale covers (r - 1) / 2 native pixels less at each border: the mask shrinks to match
    a remap into the reduced image (native x -> (x + 0.5) / r - 0.5)."""
    plan = imaging.plan_output(K, NATIVE_HW, size=SIZE)
    r = 2
    half = np.full((NATIVE_HW[0] // r, NATIVE_HW[1] // r), 255, np.uint8)
    K_out = plan.K_out
    mx, my = cv2.initUndistortRectifyMap(K, PINCUSHION, None, K_out, SIZE, cv2.CV_32FC1)
    out = cv2.remap(half, (mx + 0.5) / r - 0.5, (my + 0.5) / r - 0.5, cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT)
    mask = undistorted_region.valid_mask(K, PINCUSHION, plan, NATIVE_HW, oversample=1.0, reduce=r)
    full = undistorted_region.valid_mask(K, PINCUSHION, plan, NATIVE_HW, oversample=1.0)
    assert mask.sum() < full.sum() and not (mask & ~full).any()
    assert (out[mask] == 255).all()  # nothing black blended in where the mask says valid
    assert (out[~mask] < 255).mean() > 0.99

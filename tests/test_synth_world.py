"""The synthetic world is the truth behind every converter test, so it is checked against itself here:
determinism, LiDAR vs camera depth at one instant, ego state vs finite differences of the poses, agent tracks,
camera rigs and texture. Small (160 x 90) images keep the whole file fast."""

import math

import cv2
import numpy as np
import pytest

from gwdata.geometry import ego_motion_from_poses, invert_se3, transform_points, yaw_of
from gwdata.synth import (World, nuscenes_cameras, nuscenes_lidar_extrinsics, openscene_cameras,
                          paralleldomain_cameras, realdrivesim_camera)
from gwdata.synth import raycast


def _lidar_in_camera(world, cam, t, pts):
    """LiDAR points (LiDAR frame) -> camera frame; keep those in front that project inside the image."""
    T_cam_lidar = invert_se3(world.T_world_ego(t) @ cam.T_ego_cam) @ world.T_world_ego(t) @ nuscenes_lidar_extrinsics()
    pc = transform_points(T_cam_lidar, pts[:, :3].astype(np.float64))
    pc = pc[pc[:, 2] > 0.5]
    uvw = pc @ cam.K.T
    uv = uvw[:, :2] / uvw[:, 2:]
    inside = (uv[:, 0] >= 0) & (uv[:, 0] <= cam.width - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= cam.height - 1)
    return uv[inside], pc[inside, 2]


# ---- determinism ---------------------------------------------------------------------------------------------


def test_same_seed_identical_everything():
    a, b, c = World(seed=0), World(seed=0), World(seed=1)
    t = np.linspace(0, 40, 41)
    assert np.array_equal(a.T_world_ego(t), b.T_world_ego(t))
    cam = nuscenes_cameras(0.1)[0]
    rgb_a, d_a = a.render(cam, 12.3)
    rgb_b, d_b = b.render(cam, 12.3)
    assert np.array_equal(rgb_a, rgb_b) and np.array_equal(d_a, d_b)
    T = nuscenes_lidar_extrinsics()
    assert np.array_equal(a.lidar_sweep(T, 5.0, azimuth_steps=256), b.lidar_sweep(T, 5.0, azimuth_steps=256))
    for x, y in zip(a.agents(7.0), b.agents(7.0)):
        assert x.track_id == y.track_id and np.array_equal(x.center, y.center) and x.size == y.size
    assert not np.array_equal(c.render(cam, 12.3)[0], rgb_a)  # the seed changes the scenery


# ---- geometry self-consistency -------------------------------------------------------------------------------


@pytest.mark.parametrize("t", [10.0, 27.5])
def test_lidar_agrees_with_depth_at_pixels(world, t):
    pts = world.lidar_sweep(nuscenes_lidar_extrinsics(), t)
    n_checked = 0
    for cam in nuscenes_cameras(0.1):
        uv, z = _lidar_in_camera(world, cam, t, pts)
        dz = world.depth_at_pixels(cam, t, uv)
        # the camera ray through a LiDAR point reaches that surface point unless something is in front of it
        assert np.all(dz <= z + 0.01)
        agree = np.abs(dz - z) < 0.01
        assert agree.mean() > 0.9, cam.name  # the rest are points the camera sees occluded
        n_checked += agree.sum()
    assert n_checked > 10000


def test_render_depth_agrees_with_lidar_and_depth_at_pixels(world):
    t = 27.5
    pts = world.lidar_sweep(nuscenes_lidar_extrinsics(), t)
    cam = nuscenes_cameras(0.1)[0]
    rgb, depth = world.render(cam, t)
    assert rgb.shape == (90, 160, 3) and rgb.dtype == np.uint8 and depth.dtype == np.float32
    assert np.isinf(depth[0]).any() and np.isfinite(depth[-1]).all()  # sky on top, ground at the bottom
    # render samples pixel centres exactly
    v, u = np.mgrid[0:90:7, 0:160:9]
    uv = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
    np.testing.assert_allclose(world.depth_at_pixels(cam, t, uv), depth[v.ravel(), u.ravel()], rtol=1e-6)

    uv, z = _lidar_in_camera(world, cam, t, pts)
    dz = world.depth_at_pixels(cam, t, uv)
    visible = np.abs(dz - z) < 0.01
    uv, z = uv[visible], z[visible]
    ui, vi = np.rint(uv[:, 0]).astype(int), np.rint(uv[:, 1]).astype(int)
    pad = np.pad(depth.astype(np.float64), 2, constant_values=np.inf)
    # non-edge pixel: the 5 x 5 block around it is one plane, i.e. its inverse depth is affine in (u, v)
    block = np.stack([pad[vi + 2 + dv, ui + 2 + du] for dv in range(-2, 3) for du in range(-2, 3)], 1)
    block = block.reshape(-1, 5, 5)
    inv = 1 / block
    d2u, d2v = np.diff(inv, 2, axis=2), np.diff(inv, 2, axis=1)
    planar = np.isfinite(block).all((1, 2)) & (np.abs(d2u).max((1, 2)) < 1e-5) & (np.abs(d2v).max((1, 2)) < 1e-5)
    assert planar.sum() > 300
    # at the rounded pixel the depth differs from the point's by at most the half-pixel depth change
    centre = block[planar, 2, 2]
    slope = np.maximum(np.abs(np.diff(block[planar], axis=2)).max((1, 2)),
                       np.abs(np.diff(block[planar], axis=1)).max((1, 2)))
    assert np.all(np.abs(centre - z[planar]) <= 0.71 * slope + 0.01)
    # on a plane 1/depth is affine in pixel coordinates: a first-order expansion about the rounded pixel is exact
    g_u = (inv[planar, 2, 3] - inv[planar, 2, 1]) / 2
    g_v = (inv[planar, 3, 2] - inv[planar, 1, 2]) / 2
    inv_pred = inv[planar, 2, 2] + g_u * (uv[planar, 0] - ui[planar]) + g_v * (uv[planar, 1] - vi[planar])
    np.testing.assert_allclose(1 / inv_pred, z[planar], atol=0.01)


def test_distorted_render_uses_undistorted_rays(world):
    cam = openscene_cameras(0.1)[0]
    assert cam.is_distorted and (cam.width, cam.height) == (192, 108)
    t = 20.0
    _, depth = world.render(cam, t)
    v, u = np.mgrid[0:108:5, 0:192:7]
    pix = np.stack([u.ravel(), v.ravel()], 1).astype(np.float64)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-14)
    xy = cv2.undistortPointsIter(pix.reshape(-1, 1, 2), cam.K, cam.distortion, None, None, crit).reshape(-1, 2)
    # re-distorting the ray lands on the pixel centre
    proj, _ = cv2.projectPoints(np.c_[xy, np.ones(len(xy))], np.zeros(3), np.zeros(3), cam.K, cam.distortion)
    assert np.abs(proj.reshape(-1, 2) - pix).max() < 1e-6
    pinhole_uv = np.c_[xy, np.ones(len(xy))] @ cam.K.T
    expect = world.depth_at_pixels(cam, t, pinhole_uv[:, :2])
    got = depth[v.ravel(), u.ravel()]
    assert np.array_equal(np.isinf(expect), np.isinf(got))
    fin = np.isfinite(expect)
    np.testing.assert_allclose(got[fin], expect[fin], rtol=1e-5)
    # corners really are distorted: their rays differ from the pinhole rays of the same pixel
    assert np.abs(xy[0] - np.linalg.solve(cam.K, [0, 0, 1])[:2]).max() > 0.05


def test_cast_primitive(world):
    t = 15.0
    T = world.T_world_ego(t)
    o = T[:3, 3] + np.array([0.0, 0.0, 10.0])
    dist, sid = world.cast(np.stack([o, o]), np.array([[0, 0, -2.0], [0, 0, 1.0]]), t)
    assert dist[0] == pytest.approx(10.0, abs=1e-9) and sid[0] == raycast.GROUND
    assert np.isinf(dist[1]) and sid[1] == raycast.SKY
    # a ray from the ego towards each vehicle's centre hits that vehicle first (or something in front of it)
    boxes = world.boxes(t)
    n_static = len(world.static_boxes)
    for k, a in enumerate(world.agents(t)):
        origin = T[:3, 3] + np.array([0.0, 0.0, a.size[2] / 2])
        d, s = world.cast(origin, (a.center - origin)[None], t)
        rng_centre = np.linalg.norm(a.center - origin)
        assert d[0] < rng_centre
        if s[0] == n_static + k + 1:
            assert boxes[s[0] - 1].label == a.track_id
    # straight at the lead vehicle's back face: distance is exact
    lead = world.agents(t)[0]
    yaw = lead.yaw
    back = lead.center - 0.5 * lead.size[0] * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    origin = back - 3.0 * np.array([math.cos(yaw), math.sin(yaw), 0.0])
    d, s = world.cast(origin, (back - origin)[None], t)
    assert d[0] == pytest.approx(3.0, abs=1e-9) and boxes[s[0] - 1].label == "veh_lead"


def test_ray_boxes_against_brute_force():
    rng = np.random.default_rng(3)
    from gwdata.geometry import rotation_z
    c = rng.uniform(-20, 20, (6, 3))
    R = rotation_z(rng.uniform(-3, 3, 6))
    h = rng.uniform(0.5, 3, (6, 3))
    boxes = raycast.BoxArrays(c, R, h)
    o = rng.uniform(-40, 40, (3000, 3))
    # aim near the boxes so that a good share hits, some graze and some miss
    d = raycast.unit(c[rng.integers(6, size=3000)] + rng.normal(scale=3.0, size=(3000, 3)) - o)
    dist, sid, face = raycast.cast(o, d, boxes, ground=False, chunk=256)
    # brute force: march each ray finely and find the first sample inside a box
    steps = np.linspace(0, 120, 24001)
    hit = np.isfinite(dist)
    assert hit.sum() > 100
    for i in np.nonzero(hit)[0][:40]:
        p = o[i] + steps[:, None] * d[i]
        local = np.einsum("nbk,bkj->nbj", p[:, None] - c[None], R)
        inside = (np.abs(local) <= h[None]).all(-1).any(1)
        assert abs(steps[np.argmax(inside)] - dist[i]) < 0.006
        b = sid[i] - 1
        loc = (o[i] + dist[i] * d[i] - c[b]) @ R[b]
        ax = face[i] // 2
        assert abs(abs(loc[ax]) - h[b, ax]) < 1e-9 and np.sign(loc[ax]) == (1 if face[i] % 2 == 0 else -1)
    miss = np.nonzero(~hit)[0][:40]
    for i in miss:
        p = o[i] + steps[:, None] * d[i]
        local = np.einsum("nbk,bkj->nbj", p[:, None] - c[None], R)
        assert not (np.abs(local) <= h[None] - 1e-3).all(-1).any()


# ---- ego motion ----------------------------------------------------------------------------------------------


def test_ego_state_matches_finite_differences(world):
    h = 0.01
    for t in np.linspace(0.5, 39.5, 79):
        tt = np.array([t - h, t, t + h])
        m = ego_motion_from_poses(tt, world.T_world_ego(tt), 1)
        st = world.ego_state(float(t))
        assert m["vx"] == pytest.approx(st["vx"], abs=2e-3)
        assert m["vy"] == pytest.approx(st["vy"], abs=2e-3)
        assert m["yaw_rate"] == pytest.approx(st["yaw_rate"], abs=1e-4)
        assert m["ax"] == pytest.approx(st["ax"], abs=1e-2)
        assert m["ay"] == pytest.approx(st["ay"], abs=1e-2)
        T = world.T_world_ego(float(t))
        assert T[0, 3] == st["x"] and T[1, 3] == st["y"] and T[2, 3] == 0.0
        assert yaw_of(T) == pytest.approx(st["yaw"], abs=1e-12)
        assert st["steering"] == pytest.approx(math.atan(world.wheelbase * st["curvature"]))
        assert st["yaw_rate"] == pytest.approx(st["speed"] * st["curvature"])


def test_trajectory_has_straight_curve_stop_and_go(world):
    t = np.linspace(0, 40, 4001)
    st = world.ego_state(t)
    assert st["speed"].min() < 0.5 and st["speed"].max() > 8.0
    last_stopped = t[st["speed"] < 0.5].max()
    assert st["speed"][t > last_stopped + 7].min() > 8.0  # and back up to speed
    assert np.abs(st["yaw_rate"]).max() > 0.1
    assert (np.abs(st["curvature"][t < 7.0]) == 0).all()  # a straight start
    assert np.all(np.abs(st["ax"]) < 4.0)
    T = world.T_world_ego(t)
    assert T.shape == (4001, 4, 4) and world.T_world_ego(3.0).shape == (4, 4)
    assert np.all(T[:, 2, 3] == 0)
    tilt = np.degrees(np.arccos(np.clip(T[:, 2, 2], -1, 1)))
    assert tilt.max() <= 0.5 and tilt.max() > 0.1  # small but present roll / pitch
    with pytest.raises(ValueError):
        world.T_world_ego(-10.0)


# ---- agents --------------------------------------------------------------------------------------------------


def test_agents_move_along_their_tracks(world):
    a0 = world.agents(0.0)
    ids = [a.track_id for a in a0]
    assert len(set(ids)) == len(ids) and ids == [a.track_id for a in world.agents(30.0)]
    cats = [a.category for a in a0]
    assert 3 <= cats.count("vehicle") <= 5 and cats.count("pedestrian") == 1
    h = 0.01
    for t in (3.0, 16.0, 22.0, 28.0):
        before, now, after = world.agents(t - h), world.agents(t), world.agents(t + h)
        for b, a, n in zip(before, now, after):
            fd = (n.center - b.center) / (2 * h)
            np.testing.assert_allclose(fd, a.velocity, atol=1e-3)
            assert a.center[2] == pytest.approx(a.size[2] / 2)
            if np.linalg.norm(a.velocity) > 0.2:
                dyaw = math.atan2(a.velocity[1], a.velocity[0]) - a.yaw
                assert abs(math.remainder(dyaw, 2 * math.pi)) < 1e-9
    # tracks stay in their lanes (lateral offset from the ego's path) and really move
    for a, b in zip(world.agents(5.0), world.agents(15.0)):
        assert np.linalg.norm(b.center - a.center) > (8.0 if a.category == "vehicle" else 5.0)
    s, d = world.road_coordinates(np.array([a.center[:2] for a in world.agents(5.0)]))
    np.testing.assert_allclose(d[:3], [0.0, 0.0, -3.5], atol=1e-6)


# ---- cameras and appearance ----------------------------------------------------------------------------------


def test_camera_rigs():
    ns = nuscenes_cameras()
    assert [c.name for c in ns] == ["CAM_FRONT", "CAM_FRONT_RIGHT", "CAM_FRONT_LEFT", "CAM_BACK", "CAM_BACK_LEFT",
                                    "CAM_BACK_RIGHT"]
    assert all((c.width, c.height) == (1600, 900) for c in ns)
    assert ns[3].K[0, 0] == pytest.approx(809, abs=5) and ns[0].K[0, 0] == pytest.approx(1266, abs=5)
    for c, yaw in zip(ns, (0, -55, 55, 180, 110, -110)):
        R = c.T_ego_cam[:3, :3]
        y = math.radians(yaw)
        np.testing.assert_allclose(R[:, 2], [math.cos(y), math.sin(y), 0], atol=1e-12)  # optical axis
        np.testing.assert_allclose(R[:, 0], [math.sin(y), -math.cos(y), 0], atol=1e-12)  # image right
        np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)  # image down
        assert 1.4 < c.T_ego_cam[2, 3] < 1.7
    os_ = openscene_cameras()
    assert [c.name for c in os_] == ["CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0"]
    np.testing.assert_allclose(os_[0].K, [[1545, 0, 960], [0, 1545, 560], [0, 0, 1]])
    np.testing.assert_allclose(os_[0].T_ego_cam[:3, 3], [1.655, -0.012, 1.491])
    assert os_[0].distortion[0] == pytest.approx(-0.356123)
    pd = paralleldomain_cameras()
    assert [c.name for c in pd] == ["yaw-60", "yaw-0", "yaw-neg-60"] and pd[1].K[0, 2] == 319.5
    np.testing.assert_allclose(pd[1].T_ego_cam[:3, 3], [1.60 + World.rear_axle_to_centre, 0, 1.55])
    rds = realdrivesim_camera()
    assert (rds.width, rds.height) == (2048, 1024) and rds.K[1, 1] == pytest.approx(2265.30)


def test_scaled_camera_follows_pixel_centre_rule():
    cam = nuscenes_cameras()[0]
    small = cam.scaled(0.1)
    assert (small.width, small.height) == (160, 90)
    p = np.array([[0.7, -0.3, 12.0], [-2.0, 0.5, 30.0]])
    uv = p @ cam.K.T
    uv = uv[:, :2] / uv[:, 2:]
    uv_s = p @ small.K.T
    uv_s = uv_s[:, :2] / uv_s[:, 2:]
    np.testing.assert_allclose(uv_s, 0.1 * (uv + 0.5) - 0.5, atol=1e-9)
    assert np.array_equal(small.T_ego_cam, cam.T_ego_cam)


def test_rendered_image_has_real_texture(world):
    cam = nuscenes_cameras(0.1)[0]
    rgb, _ = world.render(cam, 10.0)
    flat = np.full_like(rgb, 128)
    png = len(cv2.imencode(".png", rgb)[1])
    jpg = len(cv2.imencode(".jpg", rgb)[1])
    assert png > 20 * len(cv2.imencode(".png", flat)[1]) and png > 0.25 * rgb.size
    assert jpg > 5 * len(cv2.imencode(".jpg", flat)[1])
    assert rgb.reshape(-1, 3).std(0).min() > 15


def test_lidar_sweep_format(world):
    pts = world.lidar_sweep(nuscenes_lidar_extrinsics(), 5.0, channels=16, azimuth_steps=512, max_range=60.0)
    assert pts.dtype == np.float32 and pts.shape[1] == 5 and 0 < len(pts) <= 16 * 512
    r = np.linalg.norm(pts[:, :3], axis=1)
    assert np.isfinite(pts).all() and r.max() <= 60.0
    assert pts[:, 3].min() >= 0 and pts[:, 3].max() <= 255 and pts[:, 3].std() > 5
    assert set(np.unique(pts[:, 4]).astype(int)) <= set(range(16))
    # nuScenes LIDAR_TOP axes: ground points lie 1.84 m below the sensor (z up)
    ring0 = pts[pts[:, 4] == 0]
    assert np.median(ring0[:, 2]) == pytest.approx(-1.84, abs=0.05)

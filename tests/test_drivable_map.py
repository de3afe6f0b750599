"""Drivable area from the nuPlan maps: the synthetic map.gpkg, the clip's map member, DAC in score targets,
evaluation and validation."""

import math
import shutil

import numpy as np
import pytest
import shapely

import gwdata
from gwdata import clip as clipfmt
from gwdata import drivable, geometry
from gwdata.assembly import ClipOptions
from gwdata.convert import convert
from gwdata.synth.openscene_writer import MAP_LOCATION, LogSpec, T0_US, write_nuplan_map, write_openscene
from gwmodel import score_targets as st
from tests.clipfactory import write_toy_dataset

LOG = "2021.05.12.22.00.38_veh-35_01008_01518"
OPTS = ClipOptions(size=(112, 56))
FRONT, REAR, HALF = st.EGO_FRONT, st.EGO_REAR, st.EGO_WIDTH / 2


def _opts(**kw):
    return {"split": None, "cameras": None, "scene_filter": None, **kw}


@pytest.fixture(scope="module")
def raw(tmp_path_factory, world):
    root = tmp_path_factory.mktemp("openscene_maps")
    # the car park (12 s) and the left curve lie within 100 m of this drive
    write_openscene(root, world, [LogSpec(LOG, t0=9.0, n_frames=14)], scale=0.08, render_cameras=("CAM_F0",))
    return root


@pytest.fixture(scope="module")
def converted(raw, tmp_path_factory):
    out = tmp_path_factory.mktemp("openscene_maps_out")
    summary = convert("openscene", str(raw), out, OPTS, _opts(maps=str(raw / "maps")), workers=1, progress=False,
                      echo=lambda *a, **k: None)
    assert not summary.errors, summary.lines()
    return out, summary, list(gwdata.open_dataset(out, fields=["meta", "trajectory", "map"]))


def test_map_gpkg_is_a_nuplan_geopackage(raw, world):
    import pyogrio

    gpkg = raw / "maps" / MAP_LOCATION / "9.15.1915" / "map.gpkg"
    layers = {str(n) for n, _ in pyogrio.list_layers(gpkg)}
    assert {"lane_groups_polygons", "intersections", "carpark_areas", "meta"} <= layers
    info = pyogrio.read_info(gpkg, layer="lane_groups_polygons")
    assert info["crs"] == "EPSG:4326"
    _, _, _, (keys, values) = pyogrio.raw.read(gpkg, layer="meta", read_geometry=False)
    assert dict(zip(keys, values))["projectedCoordSystem"] == "epsg:32611"
    _, _, geoms, _ = pyogrio.raw.read(gpkg, layer="carpark_areas")
    lon, lat = np.asarray(shapely.get_coordinates(shapely.from_wkb(geoms))).T
    assert -126 < lon.min() and lon.max() < -108 and abs(lat).max() < 1  # UTM 11N longitudes, near the equator
    # the world's polygons lie exactly on the road's edges, and the ego drives inside them
    polys = world.drivable_polygons()
    from gwdata.synth import render
    for name, edges in (("lane_groups_polygons", (render.ROAD_RIGHT, render.ROAD_LEFT)),
                        ("carpark_areas", (render.SIDEWALK_RIGHT, render.ROAD_RIGHT))):
        _, d = world.road_coordinates(np.concatenate(polys[name]))
        assert np.min(np.abs(d[:, None] - np.array(edges)[None]), axis=1).max() < 1e-6
    t = np.arange(0.0, world.duration_s, 0.1)
    s = world.ego_state(t)
    shp = [shapely.Polygon(p) for v in polys.values() for p in v]
    assert drivable.footprints_inside(shp, np.stack([s["x"], s["y"], s["yaw"]], 1), FRONT, REAR, HALF).all()


def _world_pose(world, meta):
    t = (meta["timestamps_us"][meta["n_obs"] - 1] - T0_US) / 1e6
    return geometry.se2_from_poses(world.T_world_ego(t), "pyquaternion")


def test_stored_polygons_match_the_world_road(converted, world):
    _, summary, clips = converted
    assert summary.map_clips == len(clips) > 0 and any("drivable-area map" in ln for ln in summary.lines())
    truth = world.drivable_polygons()
    layers_seen = set()
    for c in clips:
        m = c["map"]
        assert clipfmt.has_map(c["meta"]) and drivable.packed_problem(m) is None
        x, y, yaw = _world_pose(world, c["meta"])
        # exactly the world polygons that intersect +-100 m around the current ego position
        want = sorted((name, str(k + 1)) for name, ps in truth.items() for k, p in enumerate(ps)
                      if shapely.Polygon(p).intersects(shapely.box(x - 100, y - 100, x + 100, y + 100)))
        assert sorted(zip(m["layer"], m["id"])) == want
        for k, (name, pid) in enumerate(zip(m["layer"], m["id"])):
            ring = m["vertices"][m["ring_start"][k]:m["ring_start"][k + 1]].astype(np.float64)
            wx = x + math.cos(yaw) * ring[:, 0] - math.sin(yaw) * ring[:, 1]
            wy = y + math.sin(yaw) * ring[:, 0] + math.cos(yaw) * ring[:, 1]
            ref = truth[name][int(pid) - 1]
            # float32 storage in the ego frame (vertices up to ~300 m away) and the lon/lat round trip
            np.testing.assert_allclose(np.stack([wx, wy], 1), ref, atol=1e-4, rtol=0)
            layers_seen.add(name)
    assert layers_seen == {"lane_groups_polygons", "intersections", "carpark_areas"}


def test_maps_missing_or_malformed(raw, tmp_path, world):
    root = tmp_path / "raw"
    shutil.copytree(raw, root, ignore=shutil.ignore_patterns("maps"))
    other = tmp_path / "maps_other"
    write_nuplan_map(other, world, location="sg-one-north")  # the log's map is not there
    s = convert("openscene", str(root), tmp_path / "a", OPTS, _opts(maps=str(other)), workers=1, progress=False,
                echo=lambda *a, **k: None)
    assert s.manifest is not None and s.map_clips == 0 and not s.errors
    assert any("scenes without a map: 1" in ln and MAP_LOCATION in ln for ln in s.lines())
    assert all(not clipfmt.has_map(c["meta"]) and c["map"] is None
               for c in gwdata.open_dataset(tmp_path / "a", fields=["meta", "map"]))
    bad = tmp_path / "maps_bad"
    gpkg = write_nuplan_map(bad, world, layers={"lane_groups_polygons": world.drivable_polygons()
                                                ["lane_groups_polygons"]})
    s = convert("openscene", str(root), tmp_path / "b", OPTS, _opts(maps=str(bad)), workers=1, progress=False,
                echo=lambda *a, **k: None)
    assert len(s.errors) == 1 and str(gpkg) in s.errors[0] and "carpark_areas" in s.errors[0]
    assert "\n" not in s.errors[0]
    noproj = tmp_path / "maps_noproj"
    gpkg = write_nuplan_map(noproj, world, crs=None)
    s = convert("openscene", str(root), tmp_path / "c", OPTS, _opts(maps=str(noproj)), workers=1, progress=False,
                echo=lambda *a, **k: None)
    assert len(s.errors) == 1 and str(gpkg) in s.errors[0] and "projectedCoordSystem" in s.errors[0]


def test_old_datasets_read_without_a_map(tmp_path):
    write_toy_dataset(tmp_path / "toy", n_clips=3)
    ds = gwdata.open_dataset(tmp_path / "toy", fields=["meta", "map"])
    assert all(c["map"] is None and not clipfmt.has_map(c["meta"]) and "map" not in c["meta"]["available"]
               for c in ds)


# ------------------------------------------------------------------------------------------------ DAC


def _map_of(*polygons):
    """Packed map of shapely polygons (holes kept)."""
    rings, owner = [], []
    for k, p in enumerate(polygons):
        for r in [p.exterior, *p.interiors]:
            rings.append(np.asarray(r.coords)[:-1])
            owner.append(k)
    return drivable.pack(rings, owner, ["lane_groups_polygons"] * len(polygons), [str(k) for k in
                                                                                   range(len(polygons))])


def _batch(expert, maps):
    B = len(maps)
    return {"trajectory": np.repeat(np.asarray(expert, np.float32)[None], B, 0),
            "agents": {"boxes": np.zeros((B, 9, 0, 7), np.float32), "valid": np.zeros((B, 9, 0), bool)},
            "meta": [{"ego_origin": "rear_axle"}] * B, "map": list(maps)}


def _straight(speed, y_end=0.0):
    t = np.arange(1, 9) * 0.5
    return np.stack([speed * t, y_end * t / 4.0, np.zeros(8)], axis=-1)


def test_dac_against_hand_computed_footprints():
    road = shapely.box(-10.0, -2.0, 60.0, 2.0)
    stay, drift = _straight(10.0), _straight(10.0, y_end=1.0)  # drift: the left corners reach y = 2.1485 > 2
    out = st.score_targets(np.stack([stay, drift])[None], _batch(stay, [_map_of(road)]))
    assert out["dac"].tolist() == [[1.0, 0.0]]
    assert out["score"][0, 1] == 0.0 and out["score"][0, 0] > 0  # DAC multiplies the score
    # a corner just outside: the footprint's half width is 1.1485 m
    for half, want in ((1.1500, 1.0), (1.1480, 0.0)):
        lane = shapely.box(-10.0, -half, 60.0, half)
        assert st.score_targets(stay[None, None], _batch(stay, [_map_of(lane)]))["dac"][0, 0] == want, half
    # the front corner at 60 - 4.049 m: a road ending 0.01 m before the last pose's bumper
    short = shapely.box(-10.0, -2.0, 40.0 + FRONT - 0.01, 2.0)
    assert st.score_targets(stay[None, None], _batch(stay, [_map_of(short)]))["dac"][0, 0] == 0.0
    # every corner inside some polygon, each in a different one: two lanes side by side are drivable together
    halves = [shapely.box(-10.0, 0.0, 60.0, 2.0), shapely.box(-10.0, -2.0, 60.0, 0.0)]
    assert st.score_targets(stay[None, None], _batch(stay, [_map_of(*halves)]))["dac"][0, 0] == 1.0
    # a 0.2 m hole where the front-left corner passes at 0.7 s (x = 7 m), between the 0.5 s waypoints: only the
    # 10 Hz interpolation finds it
    cx, cy = 7.0 + FRONT, HALF
    holed = shapely.Polygon(road.exterior.coords, [shapely.box(cx - 0.1, cy - 0.1, cx + 0.1, cy + 0.1).exterior.coords])
    corners = drivable.footprint_corners(st.with_current_pose(stay[None])[0], FRONT, REAR, HALF)
    assert drivable.points_inside([holed], corners).all()  # at the waypoints themselves: inside
    assert st.score_targets(stay[None, None], _batch(stay, [_map_of(holed)]))["dac"][0, 0] == 0.0


def test_clip_without_a_map_keeps_dac_one_and_is_flagged():
    road = shapely.box(-10.0, -2.0, 60.0, 2.0)
    off = _straight(10.0, y_end=8.0)
    batch = _batch(off, [_map_of(road), None])
    out = st.score_targets(np.repeat(off[None, None], 2, 0), batch)
    assert out["dac"][:, 0].tolist() == [0.0, 1.0]
    assert st.map_flags(batch).tolist() == [True, False]
    del batch["map"]
    assert st.map_flags(batch).tolist() == [False, False]
    assert st.score_targets(np.repeat(off[None, None], 2, 0), batch)["dac"][:, 0].tolist() == [1.0, 1.0]


# ------------------------------------------------------------------------------------------------ evaluate


def test_evaluate_reports_map_based_dac(converted):
    from gwmodel.evaluate import report, runner

    out, _, clips = converted
    srcs = runner.resolve_sources(out)
    srcs[0].indices = list(range(len(clips)))
    res = runner.evaluate(None, None, "1", srcs, batch_size=4)
    assert res["map_clips"] == {"openscene": len(clips)}
    pl = res["sources"]["openscene"]["planning"]
    assert pl["expert"]["dac"] == 1.0  # the human drive stays on the synthetic world's road
    md = report.markdown(dict(res, checkpoint=None, data=str(out)))
    assert f"per source: openscene {len(clips)}" in md and f"DAC from the drivable-area map of all {len(clips)}" in md
    # the same plans with the map moved 10 m to the left: the expert now leaves the road
    ds = gwdata.open_dataset(out)
    batch = gwdata.mix.collate([ds[i] for i in range(len(ds))])
    for m in batch["map"]:
        m["vertices"] = m["vertices"] + np.float32([0.0, 10.0])
    dac = st.pdm_subscores(st.clip_inputs(batch)["trajectory"][:, None], st.clip_inputs(batch))["dac"]
    assert (dac == 0.0).all()


# ------------------------------------------------------------------------------------------------ validation


def _moved(m, rotate=0.0, shift=(0.0, 0.0)):
    c, s = math.cos(rotate), math.sin(rotate)
    v = m["vertices"].astype(np.float64) @ np.array([[c, s], [-s, c]]) + np.asarray(shift)
    return dict(m, vertices=v.astype(np.float32))


def test_validation_drivable_area_check(converted):
    from gwdata.validate import drivable_area, validate
    from gwdata.validate.catalog import new_checks
    from gwdata.validate.findings import FAIL, PASS
    from gwdata.validate.thresholds import thresholds_for

    out, _, clips = converted
    run = validate(out, workers=1, progress=False)
    chk = run.sources[0].result.checks["geometry.drivable_area"]
    assert chk.status == PASS and chk.counts[PASS] == len(clips) and chk.worst == 1.0
    th = thresholds_for("lidar")
    for bad in (dict(rotate=math.pi / 2), dict(shift=(0.0, 10.0)), dict(shift=(0.0, -10.0))):
        checks = new_checks(th)
        for c in clips:
            drivable_area.check_clip(dict(c, map=_moved(c["map"], **bad)), th, checks)
        assert checks["geometry.drivable_area"].status == FAIL, bad


def test_lateral_contact_is_at_fault_off_road_only():
    # the ego drifts left to y = 2 at 4 s; a car driving alongside at y = 3.6 (moving, not behind, not on the
    # bumper) is touched laterally at the end. On a 4 m road the ego is then off road (at fault), on a 20 m road not
    ego = _straight(10.0, y_end=2.0)
    ego[:, 2] = math.atan2(2.0 / 4.0, 10.0)
    car = np.zeros((1, 9, 1, 7), np.float32)
    for k in range(9):
        car[0, k, 0] = [10.0 * 0.5 * k + 1.0, 3.6, 0.8, 4.5, 2.0, 1.6, 0.0]
    for width, nc in ((2.0, 0.0), (10.0, 1.0)):
        batch = _batch(ego, [_map_of(shapely.box(-10.0, -width, 60.0, width))])
        batch["agents"] = {"boxes": car, "valid": np.ones((1, 9, 1), bool)}
        sub = st.pdm_subscores(ego[None, None], st.clip_inputs(batch))
        assert sub["collision"][0, 0] and sub["nc"][0, 0] == nc, width
    batch["map"] = [None]
    assert st.pdm_subscores(ego[None, None], st.clip_inputs(batch))["nc"][0, 0] == 1.0


@pytest.mark.parametrize("fault", ["rotated", "shifted"])
def test_validation_fails_on_a_map_read_in_the_wrong_frame(raw, tmp_path, monkeypatch, world, fault):
    """The map read rotated by 90 degrees (about the centre of the log's route) or shifted 10 m across the road
    (at the log's first pose; along it, a straight road would hide the shift), at its origin: the source's
    reader, in an in-process conversion."""
    from shapely import affinity

    from gwdata.sources import nuplan_maps
    from gwdata.validate import validate
    from gwdata.validate.findings import FAIL

    real = nuplan_maps.load_drivable
    yaw = world.ego_state(9.0)["yaw"]
    across = 10.0 * np.array([-math.sin(yaw), math.cos(yaw)])

    def wrong(path, bbox_xy, margin_m=nuplan_maps.QUERY_HALF_SIZE_M):
        area = real(path, bbox_xy, margin_m)
        x0, y0 = (bbox_xy[0] + bbox_xy[2]) / 2, (bbox_xy[1] + bbox_xy[3]) / 2
        moved = [affinity.rotate(p, 90.0, origin=(x0, y0)) if fault == "rotated" else affinity.translate(p, *across)
                 for p in area.polygons]
        return drivable.DrivableArea(moved, area.layers, area.ids, area.half_size)

    monkeypatch.setattr(nuplan_maps, "load_drivable", wrong)
    out = tmp_path / "out"
    s = convert("openscene", str(raw), out, OPTS, _opts(maps=str(raw / "maps")), workers=1, progress=False,
                echo=lambda *a, **k: None)
    assert s.map_clips > 0 and not s.errors
    chk = validate(out, workers=1, progress=False).sources[0].result.checks["geometry.drivable_area"]
    assert chk.status == FAIL and chk.worst < 0.5, (chk.counts, chk.worst)

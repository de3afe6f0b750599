"""The nuPlan maps (``NUPLAN_MAPS_ROOT``): the drivable area NAVSIM scores against, read from the GeoPackages.

Layout (nuplan-devkit ``GPKGMapsDB``: the version JSON is ``<map_root>/<map_version>.json``, and
``_get_gpkg_file_path`` gives ``<location>/<version>/map.gpkg`` with the version from ``metadata[location]
["version"]``)::

    MAPS_ROOT/nuplan-maps-v1.0.json               {"<location>": {"version": "9.15.1915", ...}, ...}
    MAPS_ROOT/<location>/<version>/map.gpkg       one GeoPackage per location

What is read, as the code named confirms it (motional/nuplan-devkit, autonomousvision/navsim):

- The drivable set: NAVSIM's ``PDMDrivableMap.from_simulation`` queries ROADBLOCK, ROADBLOCK_CONNECTOR,
  INTERSECTION and CARPARK_AREA objects intersecting a square of +-map_radius around the ego (nuPlan's
  ``get_proximal_map_objects`` builds ``geom.box(x - r, y - r, x + r, y + r)``; the metric cache uses
  map_radius = 100 m), and ``PDMScorer._calculate_ego_area`` counts ROADBLOCK, INTERSECTION, DRIVABLE_AREA and
  CARPARK_AREA polygons as drivable, so roadblock connectors (and ``generic_drivable_areas``, never queried) are
  not. nuplan_map.py maps those layers to the GeoPackage tables ``lane_groups_polygons``, ``intersections`` and
  ``carpark_areas``; a map object's id is the table's feature id (``fid``).
- Coordinates: ``GPKGMapsDB.load_vector_layer`` reads the ``meta`` table (columns ``key``, ``value``), takes
  the row ``projectedCoordSystem`` and reprojects every layer with ``to_crs`` into it, so the layers carry their
  own CRS and the ego poses are in the projected one. That the stored CRS is WGS 84 longitude/latitude is what
  readers of the real files report (unverified here: no real map.gpkg was opened); this reader transforms from
  whatever CRS each layer declares, with pyproj, and refuses a file whose ``meta`` names no projected system.
- Unverified: the spelling of the real ``projectedCoordSystem`` values (``epsg:32611`` is what the issue
  quotes; any string pyproj parses as a projected CRS is accepted) and the other keys of the version JSON.

A log loads only the polygons near its route (a bounding box of its poses, grown by the query radius) through
the GeoPackage's spatial index, once per log.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from ..drivable import DrivableArea
from ..errors import BadInput, GwdataError

VERSION_FILE = "nuplan-maps-v1.0.json"
MAP_FILE = "map.gpkg"
DRIVABLE_LAYERS = ("lane_groups_polygons", "intersections", "carpark_areas")
META_LAYER = "meta"
PROJECTED_KEY = "projectedCoordSystem"
QUERY_HALF_SIZE_M = 100.0  # NAVSIM's metric cache: map_radius = 100


class NuplanMaps:
    """The maps root and its version JSON, parsed on construction: once in the parent, to refuse a bad root before
    any scene runs, and once per log in the worker that loads it (a small file; workers get only the path)."""

    def __init__(self, root):
        self.root = Path(root)
        path = self.root / VERSION_FILE
        try:
            data = json.loads(path.read_bytes())
        except FileNotFoundError:
            raise GwdataError(f"no {VERSION_FILE} here (is this NAVSIM's NUPLAN_MAPS_ROOT?)", self.root) from None
        except (OSError, ValueError, UnicodeDecodeError) as e:
            raise GwdataError(f"is not readable JSON ({type(e).__name__})", path) from None
        if not isinstance(data, dict) or not all(isinstance(v, dict) and "version" in v for v in data.values()):
            raise GwdataError('is not a nuPlan map version file ({"<location>": {"version": ...}, ...})', path)
        self.versions = {str(k): str(v["version"]) for k, v in data.items()}
        self.digest = hashlib.sha256(json.dumps(self.versions, sort_keys=True).encode()).hexdigest()[:16]

    def gpkg(self, location: str) -> Path:
        return self.root / location / self.versions[location] / MAP_FILE

    def missing(self, location: str):
        """Why ``location`` has no map here (one line), or None when its GeoPackage exists."""
        if location not in self.versions:
            return f"map {location!r} is not listed in {self.root / VERSION_FILE}"
        p = self.gpkg(location)
        if not p.is_file():
            return f"map {location!r} is listed but {p} is missing"
        return None


def _projected_crs(path: Path):
    import pyogrio
    import pyproj

    try:
        _, _, _, (keys, values) = pyogrio.raw.read(path, layer=META_LAYER, read_geometry=False,
                                                  columns=["key", "value"])
    except Exception as e:  # pyogrio raises its own DataSourceError / DataLayerError / FieldError
        raise BadInput(f"has no readable {META_LAYER!r} table with key/value columns ({' '.join(str(e).split())})",
                       path) from None
    found = [str(v) for k, v in zip(keys, values) if str(k) == PROJECTED_KEY]
    if not found or not found[0].strip():
        raise BadInput(f"its {META_LAYER!r} table names no {PROJECTED_KEY}: the projected frame of the ego poses "
                       "is unknown", path)
    try:
        crs = pyproj.CRS.from_user_input(found[0])
    except pyproj.exceptions.CRSError:
        raise BadInput(f"{PROJECTED_KEY} {found[0]!r} is not a coordinate system pyproj knows", path) from None
    if not crs.is_projected:
        raise BadInput(f"{PROJECTED_KEY} {found[0]!r} is not a projected coordinate system", path)
    return crs


def load_drivable(path, bbox_xy, margin_m: float = QUERY_HALF_SIZE_M) -> DrivableArea:
    """The drivable polygons of a nuPlan ``map.gpkg`` within ``margin_m`` of the projected-frame box ``bbox_xy``
    (x0, y0, x1, y1), reprojected into the ``meta`` table's projected system (metres, float64).

    Raises BadInput naming the file when its layers do not match the nuPlan schema.
    """
    import pyogrio
    import pyproj
    import shapely

    path = Path(path)
    try:
        listed = {str(n) for n, _ in pyogrio.list_layers(path)}
    except Exception as e:
        raise BadInput(f"is not a readable GeoPackage ({' '.join(str(e).split())})", path) from None
    lacking = [n for n in DRIVABLE_LAYERS + (META_LAYER,) if n not in listed]
    if lacking:
        raise BadInput(f"lacks the nuPlan map layer(s) {', '.join(lacking)} (has {', '.join(sorted(listed))})", path)
    projected = _projected_crs(path)
    x0, y0, x1, y1 = (float(v) for v in bbox_xy)
    x0, y0, x1, y1 = x0 - margin_m, y0 - margin_m, x1 + margin_m, y1 + margin_m
    polygons, layers, ids = [], [], []
    for layer in DRIVABLE_LAYERS:
        info = pyogrio.read_info(path, layer=layer)
        if info.get("crs") is None:
            raise BadInput(f"layer {layer!r} declares no coordinate system", path)
        if str(info.get("geometry_type")) not in ("Polygon", "MultiPolygon", "Unknown", "None"):
            raise BadInput(f"layer {layer!r} holds {info.get('geometry_type')} geometries, not polygons", path)
        to_layer = pyproj.Transformer.from_crs(projected, info["crs"], always_xy=True)
        to_projected = pyproj.Transformer.from_crs(info["crs"], projected, always_xy=True)
        # the query box in the layer's CRS: the bounds of the projected box's densified outline
        bx, by = to_layer.transform(*_outline(x0, y0, x1, y1))
        if not (np.isfinite(bx).all() and np.isfinite(by).all()):
            raise BadInput(f"the route's box does not map into layer {layer!r}'s coordinate system", path)
        _, fids, geoms, _ = pyogrio.raw.read(path, layer=layer, bbox=(min(bx), min(by), max(bx), max(by)),
                                            return_fids=True, columns=[])
        if geoms is None or len(geoms) == 0:
            continue
        g = shapely.from_wkb(geoms)
        kinds = set(shapely.get_type_id(g).tolist()) - {3, 6}  # Polygon, MultiPolygon
        if kinds:
            raise BadInput(f"layer {layer!r} holds non-polygon geometries", path)
        g = shapely.transform(g, lambda xy: np.stack(to_projected.transform(xy[:, 0], xy[:, 1]), axis=1))
        keep = shapely.intersects(g, shapely.box(x0, y0, x1, y1))
        polygons += list(g[keep])
        layers += [layer] * int(keep.sum())
        ids += [str(int(f)) for f in np.asarray(fids)[keep]]
    return DrivableArea(polygons, layers, ids, half_size=QUERY_HALF_SIZE_M)


def _outline(x0, y0, x1, y1, n: int = 16):
    """Points along the edges of a box (a reprojected box's extremes may lie between its corners)."""
    t = np.linspace(0.0, 1.0, n)
    xs = np.concatenate([x0 + (x1 - x0) * t, np.full(n, x1), x1 - (x1 - x0) * t, np.full(n, x0)])
    ys = np.concatenate([np.full(n, y0), y0 + (y1 - y0) * t, np.full(n, y1), y1 - (y1 - y0) * t])
    return xs, ys


def route_box(xy) -> tuple:
    """(x0, y0, x1, y1) of positions (N, 2)."""
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    if not len(xy) or not np.isfinite(xy).all():
        raise ValueError("no finite ego positions to load the map around")
    return float(xy[:, 0].min()), float(xy[:, 1].min()), float(xy[:, 0].max()), float(xy[:, 1].max())



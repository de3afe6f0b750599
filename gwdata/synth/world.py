"""Synthetic ground-truth driving world: camera rigs, the ego's route and motion, agents, static scene.

The world is exact by construction. The ego's speed v(t) and path curvature kappa(s) are closed-form cosine
ramps; s(t) = int v dt is integrated (trapezoid, 1 ms) and the path x(s), y(s), heading(s) = int kappa ds
(trapezoid, 1 cm), both interpolated with cubic Hermite splines whose node slopes are the exact derivatives.
Those interpolants ARE the truth: T_world_ego(t) = path(s(t)) with a small known roll/pitch oscillation.

Frames: world z up (metres, float64; the route starts far from the origin so float32 misuse shows up); ego FLU
with its origin at the rear-axle centre on the ground (z = 0 always); cameras OpenCV. ``T_a_b`` maps b -> a.
Surface ids returned by :meth:`World.cast`: -1 sky, 0 ground, k >= 1 the (k-1)-th entry of
:meth:`World.boxes` (static boxes first, then the agents in :meth:`World.agents` order).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from scipy.interpolate import CubicHermiteSpline
from scipy.spatial import cKDTree

from gwdata.geometry import make_se3, rotation_z, scale_intrinsics, wrap_angle
from gwdata.synth import raycast, render

# --------------------------------------------------------------------------------------------------------------
# Cameras

# cam x -> ego -y, cam y -> ego -z, cam z -> ego +x (columns are the camera axes in ego coordinates)
_R_EGO_CAM0 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(eq=False)
class PinholeCamera:
    """A calibrated camera. K (3, 3) float64, image width x height pixels, T_ego_cam (4, 4) float64 (ego = the
    World's rear-axle FLU frame), distortion (5,) OpenCV [k1, k2, p1, p2, k3] (zeros = ideal pinhole)."""

    name: str
    K: np.ndarray
    width: int
    height: int
    T_ego_cam: np.ndarray
    distortion: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self):
        self.K = np.array(self.K, dtype=np.float64).reshape(3, 3)
        self.T_ego_cam = np.array(self.T_ego_cam, dtype=np.float64).reshape(4, 4)
        self.distortion = np.array(self.distortion, dtype=np.float64).reshape(5)
        self.width, self.height = int(self.width), int(self.height)

    @property
    def is_distorted(self) -> bool:
        return bool(np.any(self.distortion != 0))

    def scaled(self, factor: float) -> "PinholeCamera":
        """The same camera for the image resized by ``factor``: f' = s f, c' = s (c + 0.5) - 0.5, sizes rounded.

        Distortion coefficients act on normalised coordinates, so they are unchanged.
        """
        s = float(factor)
        return PinholeCamera(self.name, scale_intrinsics(self.K, s, s), int(round(self.width * s)),
                             int(round(self.height * s)), self.T_ego_cam.copy(), self.distortion.copy())


def camera_rotation(yaw_deg: float) -> np.ndarray:
    """R_ego_cam (3, 3) of a level camera whose optical axis points at ``yaw_deg`` (0 = ego +x, + = left)."""
    return rotation_z(math.radians(yaw_deg)) @ _R_EGO_CAM0


def make_camera(name, fx, fy, cx, cy, width, height, xyz, yaw_deg, distortion=None, scale=1.0) -> PinholeCamera:
    """Level camera at ego position ``xyz`` looking along ``yaw_deg``, optionally scaled for a resized image."""
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    cam = PinholeCamera(name, K, width, height, make_se3(camera_rotation(yaw_deg), xyz),
                        np.zeros(5) if distortion is None else distortion)
    return cam if scale == 1.0 else cam.scaled(scale)


def nuscenes_cameras(scale: float = 1.0) -> list:
    """The six nuScenes cameras (1600 x 900 at scale 1), calibration close to the real rig."""
    spec = [  # name, fx=fy, cx, cy, position (ego), yaw
        ("CAM_FRONT", 1266.42, 816.27, 491.51, (1.70, 0.016, 1.51), 0.0),
        ("CAM_FRONT_RIGHT", 1260.85, 807.97, 495.33, (1.55, -0.49, 1.50), -55.0),
        ("CAM_FRONT_LEFT", 1272.60, 826.62, 479.75, (1.52, 0.49, 1.51), 55.0),
        ("CAM_BACK", 809.22, 829.22, 481.77, (0.03, 0.008, 1.57), 180.0),
        ("CAM_BACK_LEFT", 1256.75, 817.79, 451.95, (1.04, 0.48, 1.56), 110.0),
        ("CAM_BACK_RIGHT", 1259.51, 807.25, 501.20, (1.08, -0.49, 1.60), -110.0),
    ]
    return [make_camera(n, f, f, cx, cy, 1600, 900, p, y, scale=scale) for n, f, cx, cy, p, y in spec]


OPENSCENE_DISTORTION = np.array([-0.356123, 0.172545, -0.00213, 0.000464, -0.05231])


def openscene_cameras(scale: float = 1.0) -> list:
    """The eight OpenScene / nuPlan cameras (1920 x 1080, shared K and radial-tangential distortion)."""
    spec = [
        ("CAM_F0", (1.655, -0.012, 1.491), 0.0),
        ("CAM_L0", (1.490, 0.502, 1.495), 54.9),
        ("CAM_L1", (0.420, 0.585, 1.490), 111.4),
        ("CAM_L2", (-0.265, 0.470, 1.500), 140.6),
        ("CAM_R0", (1.488, -0.510, 1.493), -55.5),
        ("CAM_R1", (0.415, -0.592, 1.488), -112.0),
        ("CAM_R2", (-0.270, -0.478, 1.502), -141.4),
        ("CAM_B0", (-0.520, 0.004, 1.530), 179.5),
    ]
    return [make_camera(n, 1545.0, 1545.0, 960.0, 560.0, 1920, 1080, p, y, OPENSCENE_DISTORTION, scale)
            for n, p, y in spec]


def paralleldomain_cameras(scale: float = 1.0) -> list:
    """Parallel Domain style rig: yaw-60, yaw-0, yaw-neg-60, 640 x 480 pinholes, 90 deg horizontal FOV.

    T_ego_cam is in the World's rear-axle ego frame, like every rig here. PD's own ego origin is the bottom
    centre of the ego box, where the forward camera sits at (1.60, 0, 1.55); writers convert with
    T_egoBox_cam = inv(T_egoRA_egoBox) @ T_ego_cam, T_egoRA_egoBox = translation(World.rear_axle_to_centre, 0, 0).
    """
    w, h = 640, 480
    f = (w / 2) / math.tan(math.radians(45.0))
    off = World.rear_axle_to_centre
    spec = [("yaw-60", (1.50 + off, 0.25, 1.55), 60.0), ("yaw-0", (1.60 + off, 0.0, 1.55), 0.0),
            ("yaw-neg-60", (1.50 + off, -0.25, 1.55), -60.0)]
    return [make_camera(n, f, f, (w - 1) / 2, (h - 1) / 2, w, h, p, y, scale=scale) for n, p, y in spec]


def realdrivesim_camera(scale: float = 1.0) -> PinholeCamera:
    """RealDriveSim's front camera CS_FRONT (2048 x 1024) at ego (1.10, 0.20, 1.25)."""
    return make_camera("CS_FRONT", 2262.52, 2265.30, 1096.98, 513.137, 2048, 1024, (1.10, 0.20, 1.25), 0.0,
                       scale=scale)


def nuscenes_lidar_extrinsics() -> np.ndarray:
    """T_ego_lidar (4, 4) of a nuScenes-style LIDAR_TOP: x right, y forward, z up, 1.84 m above the ground."""
    R = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # columns: lidar x, y, z in ego
    return make_se3(R, (0.94, 0.0, 1.84))


# --------------------------------------------------------------------------------------------------------------
# Closed-form profiles


class _Ramps:
    """f(x) = base + sum_k delta_k * g((x - x0_k) / (x1_k - x0_k)), g the cosine ramp 0 -> 1; exact f'(x)."""

    def __init__(self, base: float, ramps):
        self.base = float(base)
        self.ramps = [(float(a), float(b), float(c)) for a, b, c in ramps]

    def value(self, x):
        x = np.asarray(x, dtype=np.float64)
        out = np.full(x.shape, self.base)
        for x0, x1, dv in self.ramps:
            tau = np.clip((x - x0) / (x1 - x0), 0.0, 1.0)
            out = out + dv * 0.5 * (1 - np.cos(np.pi * tau))
        return out

    def deriv(self, x):
        x = np.asarray(x, dtype=np.float64)
        out = np.zeros(x.shape)
        for x0, x1, dv in self.ramps:
            inside = (x > x0) & (x < x1)
            tau = (x - x0) / (x1 - x0)
            out = out + np.where(inside, dv * 0.5 * np.pi * np.sin(np.pi * tau) / (x1 - x0), 0.0)
        return out


def _cumtrapz(y, dx, i0):
    """Cumulative trapezoid integral of samples y with spacing dx, zero at index i0."""
    c = np.concatenate([[0.0], np.cumsum(0.5 * (y[1:] + y[:-1]) * dx)])
    return c - c[i0]


# --------------------------------------------------------------------------------------------------------------
# Route: speed profile, s(t), curvature, path, road field (depends only on the duration, shared by seeds)

START_XY = (412.0, 1187.0)  # world position of the ego at t = 0 (far from 0 on purpose)
START_YAW = 2.1  # rad; the left curve takes the heading across +-pi
TIME_PAD = 5.0  # the world is defined on [-TIME_PAD, duration + TIME_PAD]


@dataclass(frozen=True)
class _Track:
    """An agent's motion in path coordinates: s(t) (arc length) and d(t) (lateral offset, left +)."""

    track_id: str
    category: str
    size: tuple
    mode: str  # 'follow': s = S(t + lag) + offset;  'const': s = s0 + u (t - t0)
    a: float  # lag or s0
    b: float  # offset or t0
    u: float = 0.0
    d0: float = 0.0
    dd: float = 0.0  # lane change d0 -> d0 + dd over [ta, tb]
    ta: float = 0.0
    tb: float = 1.0
    amp: float = 0.0  # lateral wobble amp * sin(omega t + phase)
    omega: float = 0.0
    phase: float = 0.0
    sign: int = 1  # +1 drives towards increasing s, -1 oncoming


class _Route:
    DT = 1e-3
    DS = 1e-2

    def __init__(self, duration_s: float, start_xy=START_XY):
        D = float(duration_s)
        if not D > 0:
            raise ValueError("duration_s must be positive")
        self.duration = D
        # speed: 8 -> 9.5 m/s, cruise, brake to a full stop, stand, go to 9 m/s
        self.speed = _Ramps(8.0, [(0.0, 0.15 * D, 1.5), (0.55 * D, 0.675 * D, -9.5), (0.7375 * D, 0.875 * D, 9.0)])
        self.t_stop = (0.675 * D, 0.7375 * D)
        pad = TIME_PAD + 5.0  # followers look 2 s around; keep margin
        n0, n1 = int(round(pad / self.DT)), int(round((D + pad) / self.DT))
        t = np.arange(-n0, n1 + 1) * self.DT
        v = self.speed.value(t)
        self.S = CubicHermiteSpline(t, _cumtrapz(v, self.DT, n0), v)

        # curvature: a 90 deg left curve (capped at kappa 0.03 for short durations) and a gentle right bend
        ramps = []
        for f0, f1, angle, kmax in ((0.2, 0.45, math.pi / 2, 0.03), (0.85, 0.98, -math.pi / 9, 0.02)):
            s0, s1 = float(self.S(f0 * D)), float(self.S(f1 * D))
            ramp = 0.25 * (s1 - s0)
            k = math.copysign(min(abs(angle), kmax * (s1 - s0 - ramp)), angle) / (s1 - s0 - ramp)
            ramps += [(s0, s0 + ramp, k), (s1 - ramp, s1, -k)]
        self.kappa = _Ramps(0.0, ramps)
        self.tracks = self._tracks()

        # arc-length range covering the ego and every agent over the public time range, plus scenery margin
        tt = np.linspace(-TIME_PAD, D + TIME_PAD, 200)
        ss = [self.S(tt)] + [self.track_sd(tr, tt)[0] for tr in self.tracks]
        s_lo, s_hi = min(x.min() for x in ss) - 200.0, max(x.max() for x in ss) + 250.0
        m0, m1 = int(math.floor(s_lo / self.DS)), int(math.ceil(s_hi / self.DS))
        s = np.arange(m0, m1 + 1) * self.DS
        k = self.kappa.value(s)
        th = START_YAW + _cumtrapz(k, self.DS, -m0)
        c, sn = np.cos(th), np.sin(th)
        x = start_xy[0] + _cumtrapz(c, self.DS, -m0)
        y = start_xy[1] + _cumtrapz(sn, self.DS, -m0)
        self.s_range = (float(s[0]), float(s[-1]))
        self.path = CubicHermiteSpline(s, np.stack([x, y, th], 1), np.stack([c, sn, k], 1))
        # polyline every 0.5 m for nearest-point queries (chord error < 1 mm at kappa 0.03)
        self.poly_s = np.arange(s[0], s[-1], 0.5)
        self.poly_xy = self.path(self.poly_s)[:, :2]
        self.kdtree = cKDTree(self.poly_xy)
        s_stop = float(self.S(self.t_stop[0]))
        self.crosswalks = [(s_stop + 6.0, s_stop + 10.0)]
        # the drivable map (World.drivable_polygons): a junction just past the crosswalk where the ego stops, and
        # a car park on the right of the road, 12 s into the drive (path coordinates s0, s1, d0, d1)
        self.junctions = [(s_stop + 12.0, s_stop + 32.0, render.ROAD_RIGHT, render.ROAD_LEFT)]
        s_park = float(self.S(min(12.0, 0.3 * D)))
        self.carparks = [(s_park, s_park + 30.0, render.ROAD_RIGHT - CARPARK_DEPTH, render.ROAD_RIGHT)]
        self._field = None

    def _tracks(self):
        D = self.duration
        S = self.S
        return [
            _Track("veh_lead", "vehicle", (4.5, 1.85, 1.55), "follow", 1.5, 14.0),
            _Track("veh_follow", "vehicle", (4.8, 1.95, 1.75), "follow", -2.0, -12.0),
            _Track("veh_overtake", "vehicle", (4.3, 1.8, 1.45), "const", -30.0, 0.0, u=11.5, d0=-3.5),
            _Track("veh_oncoming", "vehicle", (4.6, 1.85, 1.5), "const", float(S(0.3 * D)), 0.3 * D, u=-10.0,
                   d0=3.5, sign=-1),
            _Track("truck_oncoming", "vehicle", (8.0, 2.5, 3.2), "const", float(S(0.75 * D)), 0.75 * D, u=-8.0,
                   d0=7.0, dd=-3.5, ta=0.5 * D, tb=0.6 * D, sign=-1),
            _Track("ped_0", "pedestrian", (0.55, 0.6, 1.75), "const", float(S(0.68 * D)) + 18.0, 0.68 * D, u=1.3,
                   d0=-6.2, amp=0.25, omega=0.6, phase=0.4),
        ]

    def track_sd(self, tr: _Track, t):
        """(s, ds/dt, d, dd/dt) of a track at times t (arrays)."""
        t = np.asarray(t, dtype=np.float64)
        if tr.mode == "follow":
            s, sd = self.S(t + tr.a) + tr.b, self.speed.value(t + tr.a)
        else:
            s, sd = tr.a + tr.u * (t - tr.b), np.full(t.shape, tr.u)
        lc = _Ramps(tr.d0, [(tr.ta, tr.tb, tr.dd)]) if tr.dd else _Ramps(tr.d0, [])
        d = lc.value(t) + tr.amp * np.sin(tr.omega * t + tr.phase)
        dd = lc.deriv(t) + tr.amp * tr.omega * np.cos(tr.omega * t + tr.phase)
        return s, sd, d, dd

    def frame_at(self, s):
        """Path point (..., 2), heading (...), curvature (...) at arc length s; raises outside the path."""
        s = np.asarray(s, dtype=np.float64)
        if np.any(s < self.s_range[0]) or np.any(s > self.s_range[1]):
            raise ValueError("arc length outside the synthetic route")
        p = self.path(s)
        return p[..., :2], p[..., 2], self.kappa.value(s)

    def nearest_distance(self, xy) -> np.ndarray:
        """Distance (N,) from points (N, 2) to the path polyline (error < 1 mm)."""
        d, i = self.kdtree.query(np.asarray(xy, dtype=np.float64))
        return self.project(np.asarray(xy, dtype=np.float64), i)[2]

    def coordinates(self, xy, iterations: int = 3):
        """Exact path coordinates (s, d) of points (N, 2): polyline projection, then Newton steps on the spline
        (a chord's direction is off the tangent by up to kappa * 0.25 m, which moves s by d times that)."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        _, i = self.kdtree.query(xy)
        return self.refine(xy, self.project(xy, i)[0], iterations)

    def refine(self, xy, s, iterations: int = 3):
        """Newton steps s <- s + (p - q(s)).t / (1 - kappa d) from an initial arc length s (N,); returns (s, d)."""
        d = np.zeros_like(s)
        for _ in range(iterations):
            s = np.clip(s, *self.s_range)
            q, th, k = self.frame_at(s)
            r = xy - q
            t_hat = np.stack([np.cos(th), np.sin(th)], 1)
            d = r[:, 1] * t_hat[:, 0] - r[:, 0] * t_hat[:, 1]
            s = s + (r * t_hat).sum(1) / (1 - k * d)
        return s, d

    def project(self, xy, i):
        """Project points (N, 2) onto the polyline segments around vertex i (N,): (s, d signed left, |dist|)."""
        n = len(self.poly_s)
        best = None
        for j0 in (np.maximum(i - 1, 0), np.minimum(i, n - 2)):
            a, b = self.poly_xy[j0], self.poly_xy[j0 + 1]
            ab = b - a
            L = np.linalg.norm(ab, axis=1)
            tau = np.clip(((xy - a) * ab).sum(1) / L ** 2, 0.0, 1.0)
            q = a + tau[:, None] * ab
            dist = np.linalg.norm(xy - q, axis=1)
            lat = (ab[:, 0] * (xy[:, 1] - a[:, 1]) - ab[:, 1] * (xy[:, 0] - a[:, 0])) / L
            cand = (self.poly_s[j0] + tau * L, lat, dist)
            if best is None:
                best = cand
            else:
                better = cand[2] < best[2]
                best = tuple(np.where(better, c, b_) for c, b_ in zip(cand, best))
        return best

    @property
    def field(self):
        """RoadField: (s, d) path coordinates on a grid around the road, built on first use."""
        if self._field is None:
            self._field = RoadField(self)
        return self._field


class RoadField:
    """Path coordinates (s, d) of ground points, tabulated on a 1 m grid within 20 m of the path.

    ``sample(x, y)`` -> (s, d, valid) by bilinear interpolation (d error < 4 mm where kappa <= 0.03; this is
    appearance only, geometry never uses it). Points farther than 20 m or beyond the ends of the route are not valid (rendered as grass).
    """

    CELL = 1.0
    REACH = 20.0

    def __init__(self, route: _Route):
        lo = route.poly_xy.min(0) - self.REACH - 2
        hi = route.poly_xy.max(0) + self.REACH + 2
        nx, ny = (np.ceil((hi - lo) / self.CELL).astype(int) + 1)
        gx, gy = np.meshgrid(lo[0] + self.CELL * np.arange(nx), lo[1] + self.CELL * np.arange(ny))
        xy = np.stack([gx.reshape(-1), gy.reshape(-1)], 1)
        dist, i = route.kdtree.query(xy, distance_upper_bound=self.REACH + 1)
        ok = np.isfinite(dist)
        s = np.zeros(len(xy))
        d = np.zeros(len(xy))
        sp, _, _ = route.project(xy[ok], i[ok])
        sp, dp = route.refine(xy[ok], sp, iterations=2)
        s[ok], d[ok] = sp, dp
        ok[ok] = (sp > route.poly_s[0] + 1) & (sp < route.poly_s[-1] - 1)
        grid = np.stack([s, d, ok.astype(np.float64)], 1).reshape(ny, nx, 3)
        self.origin = lo
        self.s_offset = float(route.poly_s[0])  # store s relative to the start so float32 keeps 0.1 mm
        grid[..., 0] -= self.s_offset
        self.grid = grid.astype(np.float32)
        self.crosswalks = route.crosswalks
        self.carparks = route.carparks

    def sample(self, x, y):
        # plain numpy bilinear: cv2.remap quantises weights to 1/32 cell (3 cm here), too coarse for paint edges
        col = (np.asarray(x, dtype=np.float64).reshape(-1) - self.origin[0]) / self.CELL
        row = (np.asarray(y, dtype=np.float64).reshape(-1) - self.origin[1]) / self.CELL
        ny, nx = self.grid.shape[:2]
        inside = (col >= 0) & (col <= nx - 1) & (row >= 0) & (row <= ny - 1)
        c0 = np.clip(np.floor(col), 0, nx - 2).astype(np.int64)
        r0 = np.clip(np.floor(row), 0, ny - 2).astype(np.int64)
        fc = np.clip(col - c0, 0, 1)[:, None]
        fr = np.clip(row - r0, 0, 1)[:, None]
        g = self.grid
        v = ((g[r0, c0] * (1 - fc) + g[r0, c0 + 1] * fc) * (1 - fr)
             + (g[r0 + 1, c0] * (1 - fc) + g[r0 + 1, c0 + 1] * fc) * fr)
        return v[:, 0] + self.s_offset, v[:, 1], inside & (v[:, 2] > 0.999)


# the car park takes the sidewalk's width beside the road (a parking strip): buildings keep off it as off the
# sidewalk, so views of the world change only by its paint and the sidewalk props it replaces
CARPARK_DEPTH = render.ROAD_RIGHT - render.SIDEWALK_RIGHT
ROADBLOCK_LENGTH = 50.0  # m of road per roadblock polygon of the map
MAP_VERTEX_SPACING = 0.5  # m between polygon vertices along the road (chord error < 2 mm at kappa 0.03)

UTM_START_XY = (4_000_412.0, 1_187.0)  # nuPlan-like map coordinates: float32 steps are 0.25-0.5 m here


@lru_cache(maxsize=4)
def _route(duration_s: float, start_xy=START_XY) -> _Route:
    return _Route(duration_s, tuple(float(v) for v in start_xy))


# --------------------------------------------------------------------------------------------------------------
# Scene objects


@dataclass(eq=False)
class AgentState:
    """An agent at one instant: box centre (3,) world (z = height / 2), size (length, width, height), yaw (world,
    along the velocity), velocity (3,) world m/s."""

    track_id: str
    category: str
    center: np.ndarray
    size: tuple
    yaw: float
    velocity: np.ndarray

    @property
    def T_world_box(self) -> np.ndarray:
        return make_se3(rotation_z(self.yaw), self.center)


@dataclass(eq=False)
class SceneBox:
    """One box of the scene (static or agent): label, render kind, centre (3,) world, size (l, w, h), yaw."""

    label: str
    kind: int
    center: np.ndarray
    size: tuple
    yaw: float
    color: np.ndarray


_BUILDING_COLORS = np.array([[0.45, 0.20, 0.14], [0.62, 0.55, 0.42], [0.42, 0.42, 0.44], [0.70, 0.68, 0.62],
                             [0.36, 0.26, 0.18], [0.55, 0.36, 0.25], [0.30, 0.36, 0.40]])
_PROP_TYPES = [("pole", (0.25, 0.25, 5.0), (0.35, 0.35, 0.37)), ("bin", (0.9, 0.7, 1.2), (0.10, 0.30, 0.12)),
               ("kiosk", (2.5, 1.5, 2.6), (0.55, 0.10, 0.08)), ("bollard", (0.3, 0.3, 0.9), (0.75, 0.70, 0.10)),
               ("bench", (1.8, 0.6, 0.5), (0.30, 0.20, 0.12))]


def _footprint(center, size, yaw):
    c, s = math.cos(yaw), math.sin(yaw)
    hl, hw = size[0] / 2, size[1] / 2
    pts = np.array([[hl, hw], [hl, -hw], [-hl, -hw], [-hl, hw], [hl, 0], [-hl, 0], [0, hw], [0, -hw]])
    return center[:2] + pts @ np.array([[c, s], [-s, c]])


def _rects_overlap(a, b) -> bool:
    """Separating-axis test of two footprints (corner rows 0..3 of :func:`_footprint`)."""
    for poly in (a, b):
        for k in range(2):
            e = poly[k + 1] - poly[k]
            ax = np.array([-e[1], e[0]])
            pa, pb = a[:4] @ ax, b[:4] @ ax
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _build_statics(route: _Route, rng) -> list:
    """Buildings along both sides and small props on the sidewalks, none intruding on the road."""
    out, prints = [], []
    s_lo, s_hi = route.s_range[0] + 20, route.s_range[1] - 20

    def place(label, kind, s_c, d_c, size, color, min_clear):
        (xy,), (th,), _ = route.frame_at(np.array([s_c]))
        n = np.array([-math.sin(th), math.cos(th)])
        center = np.array([*(xy + d_c * n), size[2] / 2])
        fp = _footprint(center, size, th)
        if route.nearest_distance(fp).min() < min_clear:
            return False
        if route.carparks:  # nothing stands on the car park (only sidewalk props can: buildings keep off it)
            fs, fd = route.coordinates(fp)
            if any(np.any((fs > s0) & (fs < s1) & (fd > d0) & (fd < d1)) for s0, s1, d0, d1 in route.carparks):
                return False
        if any(_rects_overlap(fp, q) for q in prints if np.linalg.norm(q[4:6].mean(0) - fp[4:6].mean(0)) < 60):
            return False
        prints.append(fp)
        out.append(SceneBox(label, kind, center, tuple(float(v) for v in size), float(th), np.asarray(color)))
        return True

    for side in (1, -1):
        near_base = 12.6 if side > 0 else 9.0  # just beyond each sidewalk
        s = s_lo
        while s < s_hi:
            length, gap = rng.uniform(10, 24), rng.uniform(1.5, 7)
            depth, height = rng.uniform(8, 16), rng.choice([rng.uniform(5, 10), rng.uniform(10, 24)])
            near = near_base + rng.uniform(0, 2.5)
            color = _BUILDING_COLORS[rng.integers(len(_BUILDING_COLORS))] * rng.uniform(0.85, 1.15)
            if rng.uniform() > 0.1:  # a few empty lots keep sight lines open
                for L in (length, 0.5 * length):  # on the inside of the curve a shorter block may still fit
                    if place(f"building_{len(out):03d}", render.KIND_BUILDING, s + L / 2, side * (near + depth / 2),
                             (L, depth, height), color, near_base - 0.4):
                        break
            s += length + gap
    for side in (1, -1):
        d_c = 10.4 if side > 0 else -7.9
        s = s_lo + rng.uniform(0, 10)
        while s < s_hi:
            name, size, color = _PROP_TYPES[rng.integers(len(_PROP_TYPES))]
            size = (size[0], size[1], size[2] * rng.uniform(0.85, 1.15))
            place(f"{name}_{len(out):03d}", render.KIND_PROP, s, d_c, size, np.array(color) * rng.uniform(0.8, 1.2),
                  abs(d_c) - 1.0)
            s += rng.uniform(12, 30)
    return out


# --------------------------------------------------------------------------------------------------------------
# The world


def _rot_x(a):
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(np.shape(a) + (3, 3))
    R[..., 0, 0], R[..., 1, 1], R[..., 1, 2], R[..., 2, 1], R[..., 2, 2] = 1, c, -s, s, c
    return R


def _rot_y(a):
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(np.shape(a) + (3, 3))
    R[..., 0, 0], R[..., 0, 2], R[..., 1, 1], R[..., 2, 0], R[..., 2, 2] = c, s, 1, -s, c
    return R


_KIND_OF = {"vehicle": render.KIND_VEHICLE, "pedestrian": render.KIND_PEDESTRIAN, "bicycle": render.KIND_BICYCLE}


class World:
    """A seeded synthetic driving world with exact geometry and ego/agent motion.

    ``World(seed=0, duration_s=40.0)``: same seed (and duration) -> identical everything. Times are seconds since
    the world start; queries are valid on [-5, duration_s + 5]. The ego route (speed profile, path) depends only
    on the duration; the seed changes buildings, props, colours, textures and agent sizes. ``start_xy`` moves
    the whole world (the ego's position at t = 0): :data:`UTM_START_XY` puts it at nuPlan-like coordinates
    (~4e6 m), where a world pose rounded through float32 is off by up to 0.25 m.
    """

    ego_length = 4.6
    ego_width = 1.85
    ego_height = 1.6
    wheelbase = 2.8
    rear_overhang = 0.9
    rear_axle_to_centre = ego_length / 2 - rear_overhang  # 1.4 m: T_egoRA_egoBox = translation(1.4, 0, 0)
    roll_amplitude = math.radians(0.35)
    pitch_amplitude = math.radians(0.30)

    def __init__(self, seed: int = 0, duration_s: float = 40.0, start_xy=START_XY):
        self.seed = int(seed)
        self.duration_s = float(duration_s)
        self._route = _route(self.duration_s, tuple(float(v) for v in start_xy))
        rng = np.random.default_rng([self.seed, 0x60DA7A])
        self.static_boxes = _build_statics(self._route, rng)
        self._agent_size = {tr.track_id: tuple(float(x) * rng.uniform(0.96, 1.04) for x in tr.size)
                            for tr in self._route.tracks}
        self._agent_color = {tr.track_id: rng.uniform(0.05, 0.75, 3) for tr in self._route.tracks}
        self.textures = render.Textures(self.seed)
        b = self.static_boxes
        self._static_arrays = (
            np.array([x.center for x in b]).reshape(-1, 3),
            rotation_z(np.array([x.yaw for x in b])).reshape(-1, 3, 3),
            np.array([x.size for x in b]).reshape(-1, 3) / 2,
        )

    @property
    def ego_box(self) -> dict:
        """Ego box: length, width, height (m), rear_axle_to_centre (m) and T_egoRA_egoBox (4, 4), the box's
        bottom-centre frame (PD-style ego origin) in the rear-axle ego frame."""
        return dict(length=self.ego_length, width=self.ego_width, height=self.ego_height,
                    rear_axle_to_centre=self.rear_axle_to_centre,
                    T_egoRA_egoBox=make_se3(np.eye(3), (self.rear_axle_to_centre, 0.0, 0.0)))

    # ---- time handling ------------------------------------------------------------------------------------------

    def _check_t(self, t):
        t = np.asarray(t, dtype=np.float64)
        if np.any(~np.isfinite(t)) or np.any(t < -TIME_PAD) or np.any(t > self.duration_s + TIME_PAD):
            raise ValueError(f"time outside the synthetic world's range [{-TIME_PAD}, {self.duration_s + TIME_PAD}]")
        return t

    @property
    def stop_interval(self) -> tuple:
        """(t0, t1) during which the ego stands still (speed exactly 0)."""
        return self._route.t_stop

    # ---- ego ----------------------------------------------------------------------------------------------------

    def _roll_pitch(self, t):
        roll = self.roll_amplitude * np.sin(2 * np.pi * t / 3.7 + 0.3)
        pitch = self.pitch_amplitude * np.sin(2 * np.pi * t / 2.9 + 1.1)
        return roll, pitch

    def T_world_ego(self, t) -> np.ndarray:
        """Ego pose(s): (4, 4) for scalar t, (N, 4, 4) for t of shape (N,). R = Rz(yaw) Ry(pitch) Rx(roll)."""
        t = self._check_t(t)
        xy, yaw, _ = self._route.frame_at(self._route.S(t))
        roll, pitch = self._roll_pitch(t)
        R = rotation_z(yaw) @ _rot_y(pitch) @ _rot_x(roll)
        pos = np.concatenate([xy, np.zeros(t.shape + (1,))], axis=-1)
        return make_se3(R, pos)

    def ego_state(self, t) -> dict:
        """Exact ego state: x, y (world m), yaw (world rad, wrapped), speed, vx, vy (m/s), ax, ay (m/s^2),
        yaw_rate (rad/s), steering (rad, + left, bicycle model atan(wheelbase * kappa)), curvature (1/m).

        Velocities and accelerations are of the ego origin in the heading (yaw-only) frame: vx = speed, vy = 0
        (no slip at the rear axle), ax = dv/dt, ay = v^2 kappa. The roll/pitch oscillation (< 0.5 deg) tilts the
        full 3-D ego axes by < 1e-4 relative against these. Floats for scalar t, arrays otherwise.
        """
        t = self._check_t(t)
        r = self._route
        s = r.S(t)
        xy, yaw, k = r.frame_at(s)
        v = r.speed.value(t)
        out = dict(x=xy[..., 0], y=xy[..., 1], yaw=wrap_angle(yaw), speed=v, vx=v, vy=np.zeros_like(v),
                   ax=r.speed.deriv(t), ay=v * v * k, yaw_rate=v * k, steering=np.arctan(self.wheelbase * k),
                   curvature=k)
        if t.ndim == 0:
            out = {key: float(val) for key, val in out.items()}
        return out

    # ---- agents and boxes ---------------------------------------------------------------------------------------

    def agents(self, t) -> list:
        """Agent states at scalar time t, in a fixed order (stable track ids)."""
        t = float(self._check_t(t))
        out = []
        for tr in self._route.tracks:
            s, sd, d, dd = (float(x) for x in self._route.track_sd(tr, np.array(t)))
            (xy, th, k) = self._route.frame_at(np.array(s))
            tang = np.array([math.cos(th), math.sin(th)])
            nrm = np.array([-math.sin(th), math.cos(th)])
            along = sd * (1 - float(k) * d)  # a curve offset by d has speed factor (1 - kappa d)
            vel = along * tang + dd * nrm
            yaw = float(th) + math.atan2(tr.sign * dd, tr.sign * along) + (math.pi if tr.sign < 0 else 0.0)
            size = self._agent_size[tr.track_id]
            center = np.array([*(xy + d * nrm), size[2] / 2])
            out.append(AgentState(tr.track_id, tr.category, center, size, float(wrap_angle(yaw)),
                                  np.array([vel[0], vel[1], 0.0])))
        return out

    def boxes(self, t) -> list:
        """All boxes at time t: static boxes then agents. Surface id k >= 1 refers to boxes(t)[k - 1]."""
        agents = [SceneBox(a.track_id, _KIND_OF[a.category], a.center, a.size, a.yaw, self._agent_color[a.track_id])
                  for a in self.agents(t)]
        return list(self.static_boxes) + agents

    def scene(self, t) -> render.Scene:
        """Geometry and materials at time t (what the ray caster and the shader consume)."""
        agents = self.agents(t)
        c, R, h = self._static_arrays
        if agents:
            c = np.concatenate([c, [a.center for a in agents]])
            R = np.concatenate([R, rotation_z(np.array([a.yaw for a in agents]))])
            h = np.concatenate([h, np.array([a.size for a in agents]) / 2])
        kinds = [x.kind for x in self.static_boxes] + [_KIND_OF[a.category] for a in agents]
        colors = [x.color for x in self.static_boxes] + [self._agent_color[a.track_id] for a in agents]
        n = len(kinds)
        seeds = np.arange(n) + 7919 * self.seed
        off = np.stack([render.hash01(seeds, 1, 3), render.hash01(seeds, 2, 3)], 1) * 512
        return render.Scene(raycast.BoxArrays(c, R, h), np.array(kinds, np.int64), np.array(colors).reshape(-1, 3),
                            off, seeds, self._route.field, self.textures)

    # ---- sensing ------------------------------------------------------------------------------------------------

    def cast(self, origins_world, dirs_world, t):
        """Rays (N, 3) world (origins may be one (3,) point) at time t -> (distance (N,) metres along the ray,
        inf for a miss; surface id (N,) int64: -1 sky, 0 ground, k >= 1 box boxes(t)[k - 1])."""
        dist, sid, _ = raycast.cast(origins_world, dirs_world, self.scene(float(self._check_t(t))).boxes)
        return dist, sid

    def T_world_cam(self, camera: PinholeCamera, t) -> np.ndarray:
        return self.T_world_ego(t) @ camera.T_ego_cam

    def render(self, camera: PinholeCamera, t):
        """(rgb uint8 (H, W, 3) RGB, depth float32 (H, W) planar camera z, +inf for sky) at time t.

        Pixel centres are sampled exactly (no anti-aliasing), so depth[v, u] is the true depth along the ray of
        pixel (u, v): K^-1 [u, v, 1] for a pinhole, the undistorted direction for a distorted camera.
        """
        return render.render_camera(self.scene(float(self._check_t(t))), camera, self.T_world_cam(camera, t))

    def depth_at_pixels(self, camera: PinholeCamera, t, uv) -> np.ndarray:
        """Planar depth (N,) at sub-pixel pinhole coordinates uv (N, 2) (distortion ignored); inf for a miss."""
        return render.depth_at_pixels(self.scene(float(self._check_t(t))), camera, self.T_world_cam(camera, t), uv)

    def lidar_sweep(self, T_ego_lidar, t, channels: int = 32, azimuth_steps: int = 1024,
                    elevation_deg=(-30.0, 10.0), max_range: float = 120.0) -> np.ndarray:
        """Instantaneous spinning-LiDAR sweep: float32 (N, 5) x, y, z (LiDAR frame), intensity 0-255, ring."""
        T = self.T_world_ego(t) @ np.asarray(T_ego_lidar, dtype=np.float64)
        return render.lidar_sweep(self.scene(float(t)), T, channels, azimuth_steps, elevation_deg, max_range)

    def drivable_polygons(self) -> dict:
        """The world's drivable area as nuPlan map layers: {layer: [(N, 2) float64 world x, y vertices]}.

        ``lane_groups_polygons`` (roadblocks): the road, d in [ROAD_RIGHT, ROAD_LEFT] of the ego's path, cut into
        pieces of about :data:`ROADBLOCK_LENGTH` m; ``intersections``: the junction's stretch of road between
        them; ``carpark_areas``: the car park beside the road. Each polygon follows the road's curve with
        vertices every :data:`MAP_VERTEX_SPACING` m exactly on its edges (d constant), counter-clockwise, not
        closed. The ego and every vehicle drive inside their union (pedestrians walk on the sidewalk).
        """
        r = self._route
        lo, hi = r.s_range[0] + 1.0, r.s_range[1] - 1.0  # RoadField's valid range
        cuts = sorted({lo, hi} | {v for j in r.junctions for v in j[:2]})
        blocks = []
        for a, b in zip(cuts[:-1], cuts[1:]):
            if any(j[0] <= a and b <= j[1] for j in r.junctions):
                continue
            n = max(1, int(round((b - a) / ROADBLOCK_LENGTH)))
            edges = np.linspace(a, b, n + 1)
            blocks += [(e0, e1, render.ROAD_RIGHT, render.ROAD_LEFT) for e0, e1 in zip(edges[:-1], edges[1:])]
        return {"lane_groups_polygons": [self._strip(*b) for b in blocks],
                "intersections": [self._strip(*j) for j in r.junctions],
                "carpark_areas": [self._strip(*c) for c in r.carparks]}

    def _strip(self, s0, s1, d0, d1) -> np.ndarray:
        """Polygon (N, 2) of path coordinates [s0, s1] x [d0, d1]: the d0 edge forwards, the d1 edge back."""
        s = np.linspace(s0, s1, max(2, int(math.ceil((s1 - s0) / MAP_VERTEX_SPACING)) + 1))
        xy, th, _ = self._route.frame_at(s)
        n = np.stack([-np.sin(th), np.cos(th)], axis=1)
        return np.concatenate([xy + d0 * n, (xy + d1 * n)[::-1]])

    def road_coordinates(self, xy):
        """Path coordinates (s arc length, d lateral offset left +) of world points (N, 2), by projection."""
        return self._route.coordinates(xy)

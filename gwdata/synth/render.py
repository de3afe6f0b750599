"""Appearance of the synthetic world: procedural textures, materials, shading, camera images and LiDAR sweeps.

Geometry comes only from :mod:`gwdata.synth.raycast`; this module turns hits into colours. Everything is a
deterministic function of the scene (seeded noise tiles, integer hashes), so a seed reproduces every pixel.

Frames: world (z up, metres, float64), camera (OpenCV: x right, y down, z forward), LiDAR frame as given by the
caller's T_world_lidar.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from gwdata.synth import raycast

KIND_BUILDING, KIND_PROP, KIND_VEHICLE, KIND_PEDESTRIAN, KIND_BICYCLE = 0, 1, 2, 3, 4

SUN = raycast.unit([0.35, -0.45, 0.82])  # world direction towards the sun
HORIZON = np.array([0.78, 0.84, 0.92])  # linear RGB of the sky at the horizon (also the haze colour)
ZENITH = np.array([0.22, 0.40, 0.78])

# Road cross-section in path coordinates (d = lateral offset from the ego's path, metres, left positive).
ROAD_RIGHT, ROAD_LEFT = -5.25, 8.75
SIDEWALK_RIGHT, SIDEWALK_LEFT = -8.5, 12.0
WHITE_SOLID = (ROAD_RIGHT, ROAD_LEFT)
WHITE_DASHED = (-1.75, 5.25)
YELLOW_DOUBLE = (1.75 - 0.12, 1.75 + 0.12)
DASH_PERIOD, DASH_ON = 9.0, 3.0

# --------------------------------------------------------------------------------------------------------------
# Sampling helpers


def sample_grid(grid, col, row, wrap: bool) -> np.ndarray:
    """Bilinear samples of a float32 grid (Hg, Wg[, C]) at fractional (col, row) texel coordinates (N,).

    Texel centres are the integer coordinates. ``wrap`` tiles the grid; otherwise samples outside read 0.
    Returns (N,) or (N, C) float32. Uses cv2.remap on maps reshaped to rows of 1024 (cv2 limits map sizes).
    """
    col = np.asarray(col, dtype=np.float64).reshape(-1)
    row = np.asarray(row, dtype=np.float64).reshape(-1)
    n = col.shape[0]
    hg, wg = grid.shape[:2]
    if wrap:  # reduce in float64 so the float32 maps keep sub-texel precision far from the origin
        col, row = np.mod(col, wg), np.mod(row, hg)
    width = 1024
    rows = max(1, -(-n // width))
    mx = np.zeros(rows * width, np.float32)
    my = np.zeros(rows * width, np.float32)
    mx[:n], my[:n] = col, row
    border = cv2.BORDER_WRAP if wrap else cv2.BORDER_CONSTANT
    out = cv2.remap(grid, mx.reshape(rows, width), my.reshape(rows, width), cv2.INTER_LINEAR,
                    borderMode=border, borderValue=0)
    return out.reshape((rows * width,) + grid.shape[2:])[:n]


def hash01(a, b, c) -> np.ndarray:
    """Deterministic integer hash of three int arrays -> float64 in [0, 1). Wrapping uint32 arithmetic."""
    a, b, c = np.broadcast_arrays(*(np.asarray(x, dtype=np.float64).astype(np.int64) for x in (a, b, c)))
    shape = a.shape
    a, b, c = (x.reshape(-1).astype(np.uint32) for x in (a, b, c))  # 1-D: array maths wraps silently
    with np.errstate(over="ignore"):
        h = a * np.uint32(0x8DA6B343) ^ b * np.uint32(0xD8163841) ^ c * np.uint32(0xCB1AB31F)
        h ^= h >> np.uint32(15)
        h *= np.uint32(0x2C1B3C6D)
        h ^= h >> np.uint32(12)
        h *= np.uint32(0x297A2D39)
        h ^= h >> np.uint32(15)
    return (h.astype(np.float64) / 2.0 ** 32).reshape(shape)


class Textures:
    """Seeded periodic noise tiles (zero mean, unit std, 1/f spectrum) sampled by world-metre coordinates."""

    def __init__(self, seed: int, size: int = 512):
        rng = np.random.default_rng([int(seed), 0x5E7])
        self.seed = int(seed)
        self.tiles = []
        for beta in (1.0, 1.6):  # a grainy tile and a smoother, blotchy one
            white = rng.standard_normal((size, size))
            f = np.fft.fftfreq(size)
            fr = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
            fr[0, 0] = 1.0
            spec = np.fft.fft2(white) / fr ** beta
            spec[0, 0] = 0.0
            tile = np.real(np.fft.ifft2(spec))
            self.tiles.append(((tile - tile.mean()) / tile.std()).astype(np.float32))

    def noise(self, x, y, texel: float, which: int = 0, offset=(0.0, 0.0)) -> np.ndarray:
        """Noise at metre coordinates (x, y) (N,), ``texel`` metres per texel. Returns (N,) float64."""
        ox, oy = offset
        return sample_grid(self.tiles[which], np.asarray(x) / texel + ox, np.asarray(y) / texel + oy,
                           wrap=True).astype(np.float64)


# --------------------------------------------------------------------------------------------------------------
# Scene description handed over by the world


@dataclass
class Scene:
    """Everything needed to shade one instant.

    boxes: geometry (surface id k >= 1 is box k - 1). kind: (B,) KIND_*; color: (B, 3) linear RGB albedo;
    tex_offset: (B, 2) texel offsets decorrelating boxes; box_seed: (B,) ints for per-box hashes.
    road: object with ``sample(x, y) -> (s, d, valid)`` path coordinates of world points and ``crosswalks``,
    a list of (s0, s1) arc-length intervals. textures: :class:`Textures`.
    """

    boxes: raycast.BoxArrays
    kind: np.ndarray
    color: np.ndarray
    tex_offset: np.ndarray
    box_seed: np.ndarray
    road: object
    textures: Textures


# --------------------------------------------------------------------------------------------------------------
# Materials


def _near(d, centre, half_width):
    return np.abs(d - centre) <= half_width


def ground_albedo(scene: Scene, x, y) -> np.ndarray:
    """Linear RGB albedo (N, 3) of ground points (x, y) world: asphalt, paint, sidewalk, grass."""
    tx = scene.textures
    n1 = tx.noise(x, y, 0.02, 0)
    n2 = tx.noise(x, y, 0.25, 1)
    n3 = tx.noise(x, y, 0.13, 0, offset=(137.0, 291.0))
    s, d, valid = scene.road.sample(x, y)
    road = valid & (d >= ROAD_RIGHT - 0.075) & (d <= ROAD_LEFT + 0.075)
    lot = np.zeros(x.shape, bool)  # car parks: asphalt without paint
    for s0, s1, d0, d1 in getattr(scene.road, "carparks", ()):
        lot |= valid & (s >= s0) & (s <= s1) & (d >= d0) & (d <= d1)
    side = valid & ~road & ~lot & (d >= SIDEWALK_RIGHT) & (d <= SIDEWALK_LEFT)
    out = np.empty(x.shape + (3,))
    # grass / dirt everywhere first
    g = np.clip(1 + 0.25 * n1 + 0.2 * n2, 0.2, 2.0)
    out[:] = np.array([0.20, 0.30, 0.12])
    out *= g[:, None]
    # asphalt
    a = np.clip(0.20 * (1 + 0.22 * n1 + 0.12 * n2 + 0.10 * n3), 0.02, 0.6)
    out[road] = a[road, None] * np.array([0.97, 1.0, 1.04])
    out[lot] = a[lot, None] * np.array([0.97, 1.0, 1.04])
    # sidewalk with 1.5 m slabs and a lighter kerb stone next to the road
    c = np.clip(0.42 * (1 + 0.10 * n1 + 0.08 * n2), 0.05, 0.9)
    seam = (np.mod(s, 1.5) < 0.03) | (np.mod(d, 1.5) < 0.03)
    kerb = (np.abs(d - ROAD_RIGHT) < 0.25) | (np.abs(d - ROAD_LEFT) < 0.25)
    c = np.where(seam, 0.6 * c, np.where(kerb, 1.3 * c, c))
    out[side] = c[side, None] * np.array([1.0, 0.97, 0.92])
    # paint
    dash = np.mod(s, DASH_PERIOD) < DASH_ON
    white = np.zeros(x.shape, bool)
    for dl in WHITE_SOLID:
        white |= _near(d, dl, 0.075)
    for dl in WHITE_DASHED:
        white |= _near(d, dl, 0.075) & dash
    for s0, s1 in scene.road.crosswalks:
        white |= (s >= s0) & (s <= s1) & (d > ROAD_RIGHT + 0.4) & (d < ROAD_LEFT - 0.4) & (np.mod(d, 1.0) < 0.5)
    yellow = np.zeros(x.shape, bool)
    for dl in YELLOW_DOUBLE:
        yellow |= _near(d, dl, 0.06)
    white &= road
    yellow &= road & ~white
    wear = np.clip(1 + 0.06 * n1, 0.5, 1.2)[:, None]
    out[white] = (0.80 * wear[white]) * np.ones(3)
    out[yellow] = wear[yellow] * np.array([0.80, 0.60, 0.10])
    return out


def _face_uv(local, face, half):
    """Face-plane coordinates (a along the face's horizontal axis, z height above the box bottom) in metres."""
    a = np.where(face < 2, local[:, 1], local[:, 0])
    a = np.where(face >= 4, local[:, 0], a)
    z = local[:, 2] + half[:, 2]
    half_a = np.where(face < 2, half[:, 1], half[:, 0])
    return a, z, half_a


def box_albedo(scene: Scene, sid, face, local) -> np.ndarray:
    """Linear RGB albedo (M, 3) at box hits: box index sid - 1, face 0..5, hit point in box coordinates (M, 3)."""
    b = sid - 1
    half = scene.boxes.half[b]
    kind = scene.kind[b]
    base = scene.color[b].copy()
    off = scene.tex_offset[b]
    a, z, half_a = _face_uv(local, face, half)
    horiz = face < 4
    tx = scene.textures
    # per-face tint so that adjacent faces differ even before lighting
    tint = 0.9 + 0.2 * hash01(scene.box_seed[b], face, 7)
    n1 = tx.noise(a + 0.37 * face, np.where(horiz, z, local[:, 1]), 0.02, 0, offset=(off[:, 0], off[:, 1]))
    n2 = tx.noise(a, np.where(horiz, z, local[:, 1]), 0.25, 1, offset=(off[:, 1], off[:, 0]))
    out = base * (tint * np.clip(1 + 0.12 * n1 + 0.10 * n2, 0.3, 2.0))[:, None]

    # buildings: window grid on the walls, darker roofs
    bld = kind == KIND_BUILDING
    col = np.floor((a + half_a) / 2.8)
    row = np.floor(z / 3.2)
    ca = np.mod(a + half_a, 2.8)
    cz = np.mod(z, 3.2)
    win = bld & horiz & (ca > 0.6) & (ca < 2.2) & (cz > 1.0) & (cz < 2.4) & (z > 0.8) & \
        (z < 2 * half[:, 2] - 0.6) & (np.abs(a) < half_a - 0.4)
    glow = hash01(col + 1000 * face, row, scene.box_seed[b])
    glass = np.array([0.06, 0.08, 0.12]) + (0.35 * glow ** 3)[:, None] * np.array([0.9, 0.85, 0.6])
    out[win] = glass[win] * (1 + 0.05 * n1[win, None])
    roof = bld & (face == 4)
    out[roof] = (0.18 * np.clip(1 + 0.2 * n1[roof] + 0.1 * n2[roof], 0.2, 2))[:, None] * np.ones(3)

    # vehicles: dark lower band (wheels), glass band, head / tail lights
    veh = kind == KIND_VEHICLE
    hz = 2 * half[:, 2]
    lower = veh & horiz & (z < 0.3 * hz)
    out[lower] = 0.05
    band = veh & horiz & (z > 0.55 * hz) & (z < 0.88 * hz) & (np.abs(a) < half_a - 0.15)
    out[band] = np.array([0.05, 0.07, 0.10]) * (1 + 0.1 * n2[band, None])
    lamp = veh & (face < 2) & (z > 0.35 * hz) & (z < 0.5 * hz) & (np.abs(a) > 0.5 * half_a) & \
        (np.abs(a) < 0.9 * half_a)
    front = lamp & (face == 0)
    back = lamp & (face == 1)
    out[front] = np.array([0.95, 0.95, 0.85])
    out[back] = np.array([0.75, 0.05, 0.04])

    # pedestrians and cyclists: head, clothing colour (the box colour), trousers
    ped = (kind == KIND_PEDESTRIAN) | (kind == KIND_BICYCLE)
    head = ped & (z > 0.87 * hz)
    legs = ped & (z < 0.45 * hz)
    out[head] = np.array([0.62, 0.45, 0.35])
    out[legs] = np.array([0.08, 0.08, 0.16]) * (1 + 0.1 * n1[legs, None])
    return np.clip(out, 0.0, 1.0)


def box_normals(scene: Scene, sid, face) -> np.ndarray:
    """World unit normals (M, 3) of box faces."""
    R = scene.boxes.rotations[sid - 1]
    axis = face // 2
    sign = np.where(face % 2 == 0, 1.0, -1.0)
    return np.take_along_axis(R, axis[:, None, None].repeat(3, 1), 2)[..., 0] * sign[:, None]


def surface_albedo_normal(scene: Scene, points, sid, face):
    """Albedo (N, 3) and world normal (N, 3) at hit points (N, 3) world with surface ids sid >= 0."""
    n = points.shape[0]
    alb = np.zeros((n, 3))
    nrm = np.zeros((n, 3))
    g = sid == raycast.GROUND
    if np.any(g):
        alb[g] = ground_albedo(scene, points[g, 0], points[g, 1])
        nrm[g] = (0.0, 0.0, 1.0)
    bx = sid >= 1
    if np.any(bx):
        s, f = sid[bx], face[bx]
        b = s - 1
        local = np.einsum("nk,nkj->nj", points[bx] - scene.boxes.centers[b], scene.boxes.rotations[b])
        alb[bx] = box_albedo(scene, s, f, local)
        nrm[bx] = box_normals(scene, s, f)
    return alb, nrm


def sky_color(dirs) -> np.ndarray:
    """Linear RGB (N, 3) of the sky along unit world directions: horizon-to-zenith gradient."""
    el = np.arcsin(np.clip(dirs[:, 2], -1, 1))
    w = np.clip(el / 0.6, 0, 1) ** 0.6
    return HORIZON * (1 - w[:, None]) + ZENITH * w[:, None]


def shade(scene: Scene, origin, dirs, dist, sid, face) -> np.ndarray:
    """Linear RGB (N, 3) seen along unit world rays given their hits (sky where sid == -1)."""
    out = np.empty(dirs.shape)
    hit = sid >= 0
    out[~hit] = sky_color(dirs[~hit])
    if np.any(hit):
        origin = np.asarray(origin, dtype=np.float64)
        o = origin if origin.ndim == 1 else origin[hit]
        p = o + dirs[hit] * dist[hit, None]
        alb, nrm = surface_albedo_normal(scene, p, sid[hit], face[hit])
        light = 0.45 + 0.75 * np.clip(nrm @ SUN, 0, None)
        col = alb * light[:, None]
        haze = 1 - np.exp(-dist[hit] / 700.0)
        out[hit] = col * (1 - haze[:, None]) + HORIZON * haze[:, None]
    return out


_SRGB_LUT = np.rint((np.arange(4096) / 4095.0) ** (1 / 2.2) * 255).astype(np.uint8)


def to_srgb8(linear) -> np.ndarray:
    """Linear RGB in [0, 1] -> uint8 with a 2.2 gamma (via a 4096-entry table)."""
    return _SRGB_LUT[np.rint(np.clip(linear, 0, 1) * 4095).astype(np.int32)]


# --------------------------------------------------------------------------------------------------------------
# Cameras


@lru_cache(maxsize=8)
def _pixel_rays_cached(width: int, height: int, k_bytes: bytes, dist_bytes: bytes, tile: int):
    K = np.frombuffer(k_bytes, dtype=np.float64).reshape(3, 3)
    dist = np.frombuffer(dist_bytes, dtype=np.float64)
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    uv = np.stack([u.reshape(-1), v.reshape(-1)], axis=-1)
    if np.any(dist != 0):
        # the default cv2.undistortPoints stops after 5 iterations (~1 px error in strong barrel corners); iterate
        # to convergence so that re-distorting each ray lands on its pixel centre to << 1e-6 px
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-14)
        xy = cv2.undistortPointsIter(uv.reshape(-1, 1, 2), K, dist, None, None, crit).reshape(-1, 2)
        rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    else:
        rays = np.concatenate([uv, np.ones((uv.shape[0], 1))], axis=1) @ np.linalg.inv(K).T
    rays = raycast.unit(rays)
    # ray order by image tile: each chunk of the caster covers a compact patch of the view
    tiles = (v.reshape(-1) // tile) * (-(-width // tile)) + (u.reshape(-1) // tile)
    order = np.argsort(tiles.astype(np.int64), kind="stable")
    rays.setflags(write=False)
    order.setflags(write=False)
    return rays, order


def pixel_rays(camera, tile: int = 64):
    """Unit ray directions (H*W, 3) in the camera frame for every pixel centre, row-major, and a tile order.

    A distorted camera's ray is the undistorted direction of the pixel (inverse of OpenCV's distortion model).
    Cached per (size, K, distortion).
    """
    K = np.ascontiguousarray(camera.K, dtype=np.float64)
    dist = np.ascontiguousarray(camera.distortion, dtype=np.float64)
    return _pixel_rays_cached(int(camera.width), int(camera.height), K.tobytes(), dist.tobytes(), tile)


def render_camera(scene: Scene, camera, T_world_cam):
    """RGB uint8 (H, W, 3) and planar depth float32 (H, W) (camera z, +inf for sky) of one camera."""
    rays_cam, order = pixel_rays(camera)
    T = np.asarray(T_world_cam, dtype=np.float64)
    dirs = rays_cam @ T[:3, :3].T
    origin = T[:3, 3]
    dist, sid, face = raycast.cast(origin, dirs, scene.boxes, order=order)
    depth = (dist * rays_cam[:, 2]).astype(np.float32)
    rgb = to_srgb8(shade(scene, origin, dirs, dist, sid, face))
    H, W = int(camera.height), int(camera.width)
    return rgb.reshape(H, W, 3), depth.reshape(H, W)


def depth_at_pixels(scene: Scene, camera, T_world_cam, uv) -> np.ndarray:
    """Planar depth (N,) along pinhole rays K^-1 [u, v, 1] of sub-pixel coords uv (N, 2); inf for a miss."""
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    rays = np.concatenate([uv, np.ones((uv.shape[0], 1))], axis=1) @ np.linalg.inv(camera.K).T
    rays = raycast.unit(rays)
    T = np.asarray(T_world_cam, dtype=np.float64)
    dist, _, _ = raycast.cast(T[:3, 3], rays @ T[:3, :3].T, scene.boxes)
    return dist * rays[:, 2]


# --------------------------------------------------------------------------------------------------------------
# LiDAR


def lidar_sweep(scene: Scene, T_world_lidar, channels: int, azimuth_steps: int, elevation_deg, max_range: float):
    """Points (N, 5) float32 = x, y, z (LiDAR frame), intensity 0-255, ring; all rays at one instant.

    Ring r has elevation linspace(elevation_deg[0], elevation_deg[1], channels)[r] (ring 0 = lowest); azimuth
    k * 360 / azimuth_steps degrees from the LiDAR's +x towards +y. Points are ordered azimuth-major. Misses and
    hits beyond max_range are dropped. Intensity = 255 * albedo luminance * (0.3 + 0.7 |cos incidence|) * 1.5,
    clipped: paint is bright, asphalt dark.
    """
    el = np.deg2rad(np.linspace(elevation_deg[0], elevation_deg[1], channels))
    az = 2 * np.pi * np.arange(azimuth_steps) / azimuth_steps
    A, E = np.meshgrid(az, el, indexing="ij")  # (steps, channels): azimuth-major
    ring = np.broadcast_to(np.arange(channels), A.shape).reshape(-1)
    dl = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], axis=-1).reshape(-1, 3)
    T = np.asarray(T_world_lidar, dtype=np.float64)
    dw = dl @ T[:3, :3].T
    dist, sid, face = raycast.cast(T[:3, 3], dw, scene.boxes)
    keep = np.isfinite(dist) & (dist <= max_range)
    dist, sid, face, dw, dl, ring = dist[keep], sid[keep], face[keep], dw[keep], dl[keep], ring[keep]
    p_world = T[:3, 3] + dw * dist[:, None]
    alb, nrm = surface_albedo_normal(scene, p_world, sid, face)
    lum = alb @ np.array([0.2126, 0.7152, 0.0722])
    cos_inc = np.abs((nrm * dw).sum(axis=1))
    inten = np.clip(255 * lum * (0.3 + 0.7 * cos_inc) * 1.5, 0, 255)
    out = np.empty((dist.shape[0], 5), np.float32)
    out[:, :3] = dl * dist[:, None]
    out[:, 3] = np.rint(inten)
    out[:, 4] = ring
    return out

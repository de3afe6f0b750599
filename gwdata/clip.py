"""Clip format v2: what one clip holds, how its members are encoded and how they decode.

A clip is one camera over F = n_obs + n_fut frames at a fixed step; frame c = n_obs - 1 is the current frame.
Decoded, it is a dict with exactly the keys of :data:`CLIP_KEYS` (shapes in docs/clip-format.md).

A clip's members, as this module encodes and decodes them (names inside the clip):

- ``meta.json``          the ``meta`` dict (canonical JSON).
- ``geom.npz``           small arrays (intrinsics, poses, encodings, trajectory, ego status, agents); a
                         deterministic zip of ``.npy`` members, readable with ``np.load(allow_pickle=False)``.
- ``f<i>.jpg``           frame i's RGB image, JPEG quality 95; absent when the image is unavailable.
- ``f<i>.depth.png``     frame i's depth as 16-bit PNG in 1/256 m (0 = unknown, at most 255.996 m); absent
                         when depth is unavailable.
- ``map.npz``            optional: the drivable-area polygons around the current ego pose, in the current ego
                         frame (:mod:`gwdata.drivable`'s packed arrays); present only when ``meta.available.map``
                         is true (a clip without it, e.g. converted before maps existed, has no ``map`` flag).

In the shards these members live inside segments (:mod:`gwdata.segment`): each frame is stored once and the
per-clip index maps the clip's member names onto the segment's. Point maps are not stored: they are the stored
depth unprojected with the stored intrinsics. No member is a pickle.
"""

from __future__ import annotations

import io
import json
import re
import struct
import zlib

import cv2
import numpy as np

from . import geometry

SCHEMA_VERSION = "gwdata.clip/2"
V1_SCHEMA_VERSION = "gwdata.clip/1"  # every frame stored in every clip; no longer read (reconvert)
CLIP_KEYS = ("meta", "images", "depth", "points", "intrinsics", "T_ego_cam", "rel_pose", "pose_enc",
             "T_cur_ego", "trajectory", "ego_status", "ego_status_valid", "agents", "map")
MAP_MEMBER = "map.npz"
MAP_ARRAYS = ("vertices", "ring_start", "ring_polygon", "layer", "id")  # gwdata.drivable's packed layout
PER_FRAME_FIELDS = ("images", "depth", "points")
GEOM_ARRAYS = ("intrinsics", "T_ego_cam", "rel_pose", "pose_enc", "T_cur_ego", "trajectory", "ego_status",
               "ego_status_valid", "agents_boxes", "agents_valid", "agents_track_ids", "agents_categories")
AGENT_CATEGORIES = ("vehicle", "pedestrian", "cyclist", "unknown")
EGO_STATUS_NAMES = ("vx", "vy", "ax", "ay", "steering", "yaw_rate", "cmd_left", "cmd_straight", "cmd_right",
                    "cmd_unknown")
TRAJECTORY_POSES = 8
TRAJECTORY_STEP_S = 0.5  # NAVSIM: the trajectory's poses, and the agent boxes after the current frame, 0.5 s apart
DEPTH_SCALE = 256.0
MAX_STORED_DEPTH = 65535 / DEPTH_SCALE
JPEG_QUALITY = 95

# Round-trip tolerances of the stored representation, tested in tests/test_clip_format.py.
DEPTH_TOLERANCE_M = 0.5 / DEPTH_SCALE
IMAGE_MEAN_ABS_TOLERANCE = 3.0


def sanitize_key(key: str) -> str:
    """A webdataset-safe key: webdataset splits a member name at its first dot, so only [A-Za-z0-9_-] remain."""
    out = "".join(c if (c.isascii() and (c.isalnum() or c in "-_")) else "_" for c in str(key))
    if not out:
        raise ValueError("empty clip key")
    return out


def has_map(meta: dict) -> bool:
    """Whether a clip holds its drivable area (``available.map``; absent means false)."""
    return bool((meta.get("available") or {}).get("map", False))


def image_member(i: int) -> str:
    return f"f{i}.jpg"


def depth_member(i: int) -> str:
    return f"f{i}.depth.png"


_FRAME_MEMBER = re.compile(r"^f(\d+)\.(?:jpg|depth\.png)$")


def frame_index(name: str):
    """The frame index of a frame member name (``f3.jpg``, ``f3.depth.png`` -> 3); None for other members."""
    m = _FRAME_MEMBER.match(name)
    return int(m.group(1)) if m else None


# --------------------------------------------------------------------------------------------------------------
# Encoding


def encode_depth_png(depth) -> bytes:
    """(H, W) metres -> 16-bit PNG at 1/256 m; non-finite and non-positive values are stored as 0 (unknown)."""
    d = np.asarray(depth)
    if d.dtype != np.float32:  # float32 stays float32: scaling by 256 and rounding are exact in it
        d = d.astype(np.float64)
    if d.size and 0 <= d.min() and d.max() <= MAX_STORED_DEPTH:  # the converters' maps: no NaN (it fails both)
        q = d * DEPTH_SCALE
    else:
        above = d > MAX_STORED_DEPTH + 1e-9  # NaN compares False; +inf lands here and is stored as 0
        if above.any() and np.isfinite(d[above]).any():
            raise ValueError(f"depth above {MAX_STORED_DEPTH:.3f} m cannot be stored; cap it first")
        q = np.where((d > 0) & ~above, d, 0) * DEPTH_SCALE
    q = np.rint(q, out=q).astype(np.uint16)
    ok, buf = cv2.imencode(".png", q, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return buf.tobytes()


def decode_depth_png(data: bytes) -> np.ndarray:
    q = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if q is None or q.dtype != np.uint16 or q.ndim != 2:
        raise ValueError("depth member is not a 16-bit single-channel PNG")
    return np.multiply(q, np.float32(1.0 / DEPTH_SCALE), dtype=np.float32)  # 1/256 is exact: the same as dividing


def encode_jpeg(rgb) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG bytes at JPEG_QUALITY."""
    return encode_jpeg_bgr(cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2BGR))


def encode_jpeg_bgr(bgr) -> bytes:
    """(H, W, 3) uint8 BGR (OpenCV's order, as the clip assembly works) -> the same JPEG bytes as encode_jpeg
    of the RGB image, without a channel swap."""
    ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """JPEG bytes -> (H, W, 3) uint8 RGB (the inverse of encode_jpeg)."""
    # cvtColor, not a reversed-view copy: 0.02 ms against 2 ms for a 518x294 frame
    return cv2.cvtColor(decode_jpeg_bgr(data), cv2.COLOR_BGR2RGB)


def decode_jpeg_bgr(data: bytes) -> np.ndarray:
    """JPEG bytes -> (H, W, 3) uint8 BGR, as OpenCV decodes it (the inverse of encode_jpeg_bgr)."""
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("image member is not a decodable JPEG")
    return bgr


def decode_jpeg_grey(data: bytes) -> np.ndarray:
    """JPEG bytes -> (H, W) uint8 grey: libjpeg's luma channel, within a grey level of BGR2GRAY of the colour
    decode, in half its time (no chroma upsampling or colour conversion)."""
    grey = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if grey is None:
        raise ValueError("image member is not a decodable JPEG")
    return grey


_NPY_HEADERS = {}
_DOS_DATE = (0 << 9) | (1 << 5) | 1  # 1980-01-01, the zip epoch: fixed so identical arrays give identical bytes


def _npy_bytes(arr: np.ndarray) -> bytes:
    """``.npy`` bytes of a C-contiguous, non-object array (format 1.0, as np.save writes it); headers are cached
    by (dtype, shape), since every clip repeats the same few."""
    key = (arr.dtype.str, arr.shape)
    head = _NPY_HEADERS.get(key)
    if head is None:
        buf = io.BytesIO()
        np.lib.format.write_array_header_1_0(buf, np.lib.format.header_data_from_array_1_0(arr))
        head = _NPY_HEADERS[key] = buf.getvalue()
    return head + arr.tobytes()


def encode_npz(arrays: dict) -> bytes:
    """Deterministic .npz: members in the given order, fixed timestamps, no compression, no pickles.

    A plain stored zip (the layout ``np.load`` reads), written directly: ``zipfile`` and ``np.save`` cost more
    per clip than the rest of its small members together.
    """
    local, central, pos = [], [], 0
    for name, arr in arrays.items():
        arr = np.asarray(arr)
        if not arr.flags.c_contiguous:  # not np.ascontiguousarray alone: it turns a 0-d array into shape (1,)
            arr = np.ascontiguousarray(arr)
        if arr.dtype.hasobject:
            raise TypeError(f"{name}: object arrays would need pickles")
        data = _npy_bytes(arr)
        fname = f"{name}.npy".encode()
        crc = zlib.crc32(data)
        head = struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, 0, 0, _DOS_DATE, crc, len(data), len(data),
                           len(fname), 0)
        central.append(struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, (3 << 8) | 20, 20, 0, 0, 0, _DOS_DATE, crc,
                                   len(data), len(data), len(fname), 0, 0, 0, 0, 0o644 << 16, pos) + fname)
        local += [head, fname, data]
        pos += len(head) + len(fname) + len(data)
    cd = b"".join(central)
    end = struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(central), len(central), len(cd), pos, 0)
    return b"".join(local) + cd + end


def decode_npz(data: bytes) -> dict:
    """.npz bytes -> {name: array} (the inverse of encode_npz; any other npz is read by ``np.load``).

    The layout encode_npz writes (stored members without extra fields, .npy 1.0 headers) is parsed directly,
    with each member's CRC checked and the .npy headers parsed once per distinct header: ``np.load`` spends
    most of a clip's geometry decode in zipfile and in evaluating every header.
    """
    try:
        return _decode_own_npz(data)
    except _NotOwnLayout:
        pass
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


class _NotOwnLayout(Exception):
    pass


_NPY_SPECS = {}  # .npy header bytes -> (shape, dtype)
_LOCAL = struct.Struct("<IHHHHHIIIHH")


def _decode_own_npz(data: bytes) -> dict:
    out, pos, view = {}, 0, memoryview(data)
    try:
        while data[pos:pos + 4] == b"PK\x03\x04":
            _, _, flags, method, _, _, crc, csize, usize, nlen, elen = _LOCAL.unpack_from(data, pos)
            start = pos + _LOCAL.size + nlen
            end = start + csize
            name = bytes(view[pos + _LOCAL.size:start]).decode()
            if flags or method or elen or csize != usize or end > len(data) or not name.endswith(".npy") \
                    or zlib.crc32(view[start:end]) != crc or bytes(view[start:start + 8]) != b"\x93NUMPY\x01\x00":
                raise _NotOwnLayout
            body = start + 10 + struct.unpack_from("<H", data, start + 8)[0]
            head = bytes(view[start:body])
            spec = _NPY_SPECS.get(head)
            if spec is None:
                shape, fortran, dtype = np.lib.format.read_array_header_1_0(io.BytesIO(head[8:]))
                if fortran or dtype.hasobject:
                    raise _NotOwnLayout
                spec = _NPY_SPECS[head] = (shape, dtype)
            shape, dtype = spec
            count = int(np.prod(shape, dtype=np.int64))
            if body + count * dtype.itemsize != end:
                raise _NotOwnLayout
            # a copy: np.load's arrays are writable and own their memory, and so are these
            out[name[:-4]] = np.frombuffer(data, dtype, count=count, offset=body).reshape(shape).copy() if count \
                else np.empty(shape, dtype)
            pos = end
    except (struct.error, UnicodeDecodeError, ValueError):
        raise _NotOwnLayout from None
    if not out or data[pos:pos + 4] != b"PK\x01\x02":
        raise _NotOwnLayout
    return out


def _check(name, arr, shape, dtype):
    arr = np.asarray(arr)
    if arr.shape != tuple(shape):
        raise ValueError(f"clip field {name}: shape {arr.shape}, expected {tuple(shape)}")
    return arr.astype(dtype, copy=False)


def encode_clip(clip: dict) -> dict:
    """Clip dict (the decoded layout, ``points`` not required) -> ordered {member name: bytes}.

    ``images``/``depth`` rows of frames whose meta availability flag is False are not stored.
    """
    meta = clip["meta"]
    F = meta["n_obs"] + meta["n_fut"]
    H, W = meta["image_hw"]
    avail = meta["available"]
    images = [encode_jpeg(_check("images", clip["images"][i], (H, W, 3), np.uint8)) if avail["image"][i]
              else None for i in range(F)]
    depths = [encode_depth_png(_check("depth", clip["depth"][i], (H, W), np.float32)) if avail["depth"][i]
              else None for i in range(F)]
    return assemble_members(meta, clip, images, depths)


def assemble_members(meta: dict, arrays: dict, jpegs: list, depth_pngs: list) -> dict:
    """Members of one clip from its meta, its small arrays and already-encoded frame bytes (None = absent).

    The clip assembly calls this directly so each source frame is encoded once however many clips hold it.
    """
    F = meta["n_obs"] + meta["n_fut"]
    if len(jpegs) != F or len(depth_pngs) != F:
        raise ValueError(f"expected {F} frames of image and depth bytes")
    for i in range(F):
        if (jpegs[i] is not None) != bool(meta["available"]["image"][i]) or \
                (depth_pngs[i] is not None) != bool(meta["available"]["depth"][i]):
            raise ValueError(f"frame {i}: stored members disagree with the availability flags")
    geom = {
        "intrinsics": _check("intrinsics", arrays["intrinsics"], (F, 3, 3), np.float32),
        "T_ego_cam": _check("T_ego_cam", arrays["T_ego_cam"], (F, 4, 4), np.float64),
        "rel_pose": _check("rel_pose", arrays["rel_pose"], (F, 4, 4), np.float64),
        "pose_enc": _check("pose_enc", arrays["pose_enc"], (F, 9), np.float32),
        "T_cur_ego": _check("T_cur_ego", arrays["T_cur_ego"], (F, 4, 4), np.float64),
        "trajectory": _check("trajectory", arrays["trajectory"], (TRAJECTORY_POSES, 3), np.float32),
        "ego_status": _check("ego_status", arrays["ego_status"], (10,), np.float32),
        "ego_status_valid": _check("ego_status_valid", arrays["ego_status_valid"], (10,), bool),
    }
    agents = arrays.get("agents") or empty_agents()
    n = np.asarray(agents["track_ids"]).shape[0]
    geom["agents_boxes"] = _check("agents.boxes", agents["boxes"], (TRAJECTORY_POSES + 1, n, 7), np.float32)
    geom["agents_valid"] = _check("agents.valid", agents["valid"], (TRAJECTORY_POSES + 1, n), bool)
    geom["agents_track_ids"] = np.asarray(agents["track_ids"], dtype=str).reshape(n)
    cats = np.asarray(agents.get("categories", ["unknown"] * n), dtype=str).reshape(n)
    bad = sorted(set(cats) - set(AGENT_CATEGORIES))
    if bad:
        raise ValueError(f"agent categories {bad} not in {AGENT_CATEGORIES}")
    geom["agents_categories"] = cats
    members = {"meta.json": json.dumps(meta, sort_keys=True, separators=(",", ":"), allow_nan=False).encode(),
               "geom.npz": encode_npz(geom)}
    drivable = arrays.get("map")
    if (drivable is not None) != has_map(meta):
        raise ValueError("the map member disagrees with meta.available.map")
    if drivable is not None:
        members[MAP_MEMBER] = encode_npz(_map_arrays(drivable))
    for i in range(F):
        if jpegs[i] is not None:
            members[image_member(i)] = jpegs[i]
    for i in range(F):
        if depth_pngs[i] is not None:
            members[depth_member(i)] = depth_pngs[i]
    return members


def _map_arrays(m: dict) -> dict:
    """The packed map's arrays with their stored dtypes, checked for the layout (gwdata.drivable)."""
    from .drivable import packed_problem

    problem = packed_problem(m)
    if problem:
        raise ValueError(f"clip field map: {problem}")
    return {"vertices": np.asarray(m["vertices"], np.float32).reshape(-1, 2),
            "ring_start": np.asarray(m["ring_start"], np.int32),
            "ring_polygon": np.asarray(m["ring_polygon"], np.int32),
            "layer": np.asarray(m["layer"], dtype=str), "id": np.asarray(m["id"], dtype=str)}


def empty_agents() -> dict:
    return {"boxes": np.zeros((TRAJECTORY_POSES + 1, 0, 7), np.float32),
            "valid": np.zeros((TRAJECTORY_POSES + 1, 0), bool),
            "track_ids": np.zeros((0,), dtype="<U1"), "categories": np.zeros((0,), dtype="<U1")}


# --------------------------------------------------------------------------------------------------------------
# Decoding


def check_frames(frames) -> dict:
    """Validate a ``frames`` argument: {per-frame field: 'all'|'obs'|'fut'|[int indices]}; returns a copy."""
    out = dict(frames or {})
    for field, spec in out.items():
        if field not in PER_FRAME_FIELDS:
            raise ValueError(f"frames: {field!r} is not a per-frame field ({', '.join(PER_FRAME_FIELDS)})")
        if isinstance(spec, str):
            if spec not in ("all", "obs", "fut"):
                raise ValueError(f"frames[{field!r}] = {spec!r}: use 'all', 'obs', 'fut' or a list of indices")
        elif spec is not None and not (hasattr(spec, "__iter__") and all(isinstance(i, (int, np.integer))
                                                                        for i in spec)):
            raise ValueError(f"frames[{field!r}] = {spec!r}: use 'all', 'obs', 'fut' or a list of indices")
    return out


def frame_selection(spec, meta) -> list:
    """Frame indices for a per-frame field: 'all', 'obs', 'fut', or an explicit list of indices."""
    n_obs, F = meta["n_obs"], meta["n_obs"] + meta["n_fut"]
    if spec is None or spec == "all":
        return list(range(F))
    if spec == "obs":
        return list(range(n_obs))
    if spec == "fut":
        return list(range(n_obs, F))
    idx = [int(i) for i in spec]
    if any(i < 0 or i >= F for i in idx):
        raise ValueError(f"frame selection {spec!r} outside 0..{F - 1}")
    return idx


def normalize_fields(fields) -> tuple:
    if fields is None:
        return CLIP_KEYS
    fields = tuple(fields)
    unknown = [f for f in fields if f not in CLIP_KEYS]
    if unknown:
        raise ValueError(f"unknown clip fields {unknown}; known: {', '.join(CLIP_KEYS)}")
    return tuple(k for k in CLIP_KEYS if k in fields or k == "meta")


def needs_geom(fields) -> bool:
    """Whether decoding ``fields`` reads geom.npz (everything but meta, images, depth and map; points need K)."""
    return any(f not in ("meta", "images", "depth", "map") for f in fields)


def member_filter(fields, frames, meta_or_counts):
    """A predicate on member names: True for the members a decode of ``fields``/``frames`` reads.

    ``meta_or_counts`` is a clip meta or {"n_obs": .., "n_fut": ..}; frame selections follow
    :func:`frame_selection`, so e.g. observed-only images never read the future JPEGs.
    """
    fields = normalize_fields(fields)
    frames = frames or {}
    want = {"meta.json"}
    if needs_geom(fields):
        want.add("geom.npz")
    if "map" in fields:
        want.add(MAP_MEMBER)
    if "images" in fields:
        want.update(image_member(i) for i in frame_selection(frames.get("images"), meta_or_counts))
    depth_frames = set()
    for f in ("depth", "points"):
        if f in fields:
            depth_frames.update(frame_selection(frames.get(f), meta_or_counts))
    want.update(depth_member(i) for i in depth_frames)
    return want.__contains__


def cached(cache, kind, data, fn, *extra):
    """fn(data, *extra), remembered in ``cache`` by the identity of ``data`` (which the cache keeps alive)."""
    if cache is None:
        return fn(data, *extra)
    k = (kind, id(data)) + tuple(x.tobytes() for x in extra)
    hit = cache.get(k)
    if hit is None:
        hit = cache[k] = (data, fn(data, *extra))
    return hit[1]


def decode_clip(members: dict, fields=None, frames=None, cache=None) -> dict:
    """{member name: bytes} -> clip dict holding ``fields`` (all by default; ``meta`` always).

    Args:
        members: raw member bytes keyed by the clip's member names (``meta.json``, ``f0.jpg``...).
        fields: clip keys to decode; others are left out of the result.
        frames: optional {field: 'all'|'obs'|'fut'|[indices]} for the per-frame fields images/depth/points;
            the returned array then holds only those frames, in that order.
        cache: optional dict shared by the clips of one segment: a frame member passed as the same bytes object
            to several clips is then decoded (and unprojected) once. The returned arrays are never shared.
    """
    fields = normalize_fields(fields)
    frames = frames or {}
    meta = json.loads(members["meta.json"])
    out = {"meta": meta}
    H, W = meta["image_hw"]
    geom = decode_npz(members["geom.npz"]) if needs_geom(fields) else None
    for name in ("intrinsics", "T_ego_cam", "rel_pose", "pose_enc", "T_cur_ego", "trajectory", "ego_status",
                 "ego_status_valid"):
        if name in fields:
            out[name] = geom[name]
    if "agents" in fields:
        out["agents"] = {"boxes": geom["agents_boxes"], "valid": geom["agents_valid"],
                         "track_ids": geom["agents_track_ids"], "categories": geom["agents_categories"]}
    if "map" in fields:  # None: the clip carries no drivable area (meta.available.map false or absent)
        data = members.get(MAP_MEMBER)
        out["map"] = decode_npz(data) if data is not None else None
    if "images" in fields:
        sel = frame_selection(frames.get("images"), meta)
        imgs = np.zeros((len(sel), H, W, 3), np.uint8)
        for j, i in enumerate(sel):
            data = members.get(image_member(i))
            if data is not None:
                imgs[j] = cached(cache, "jpg", data, decode_jpeg)
        out["images"] = imgs
    if "depth" in fields or "points" in fields:
        depth_cache = {}

        def depth_of(i):
            if i not in depth_cache:
                data = members.get(depth_member(i))
                depth_cache[i] = cached(cache, "png", data, decode_depth_png) if data is not None \
                    else np.zeros((H, W), np.float32)
            return depth_cache[i]

        if "depth" in fields:
            sel = frame_selection(frames.get("depth"), meta)
            out["depth"] = np.stack([depth_of(i) for i in sel]) if sel else np.zeros((0, H, W), np.float32)
        if "points" in fields:
            sel = frame_selection(frames.get("points"), meta)
            pts = np.zeros((len(sel), H, W, 3), np.float32)
            for j, i in enumerate(sel):
                data = members.get(depth_member(i))
                K = geom["intrinsics"][i]
                if data is not None:  # unprojected once per (frame, K) when a segment shares the frame
                    pts[j] = cached(cache, "points", data, lambda _d, K: geometry.unproject_depth(depth_of(i), K), K)
                else:
                    pts[j] = geometry.unproject_depth(depth_of(i), K)
            out["points"] = pts
    return {k: out[k] for k in CLIP_KEYS if k in out}


def undecodable_member(members: dict):
    """The name of the first of a clip's raw members that does not decode on its own (None when each does):
    names the damaged member after :func:`decode_clip` failed."""
    decoders = (("meta.json", json.loads), ("geom.npz", decode_npz), (MAP_MEMBER, decode_npz),
                (".depth.png", decode_depth_png), (".jpg", decode_jpeg))
    for suffix, fn in decoders:
        for name, data in members.items():
            if name.endswith(suffix):
                try:
                    fn(data)
                except Exception:  # noqa: BLE001 - any failure locates the member; decode_clip said why
                    return name
    return None


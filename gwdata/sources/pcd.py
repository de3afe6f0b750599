"""Reader of binary PCD v0.7 point clouds (nuPlan / OpenScene ``MergedPointCloud/*.pcd``).

The layout is taken from the header, never from fixed offsets: FIELDS / SIZE / TYPE / COUNT give a packed
little-endian record (e.g. ``F F F F F F`` x 4 bytes, or the mixed ``F F F U U U`` with ``SIZE 4 4 4 1 1 1``),
POINTS records follow the ``DATA binary`` line, and bytes after ``itemsize * POINTS`` are ignored (as nuPlan's
parser does). ``DATA ascii`` is read too; ``binary_compressed`` is refused with a clear error.
"""

from __future__ import annotations

import numpy as np

from ..errors import BadInput
from .base import read_bytes

_HEADER_KEYS = ("version", "fields", "size", "type", "count", "width", "height", "viewpoint", "points", "data")
_KINDS = {"F": "f", "I": "i", "U": "u"}
_MAX_HEADER_BYTES = 1 << 16


def parse_header(data: bytes, path="<pcd>"):
    """Parse the ASCII header. Returns (header dict of lower-case key -> list of str tokens, data offset)."""
    header, pos = {}, 0
    while True:
        end = data.find(b"\n", pos)
        if end < 0 or pos > _MAX_HEADER_BYTES:
            raise BadInput("PCD header has no DATA line (file truncated or not a PCD)", path)
        line = data[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *values = line.split()
        key = key.lower()
        if key not in _HEADER_KEYS:
            raise BadInput(f"PCD header has an unknown line {line[:40]!r}", path)
        header[key] = values
        if key == "data":
            break
    missing = [k for k in ("fields", "size", "type", "points", "data") if k not in header]
    if missing:
        raise BadInput(f"PCD header lacks {', '.join(k.upper() for k in missing)}", path)
    return header, pos


def record_dtype(header: dict, path="<pcd>") -> np.dtype:
    """Packed little-endian structured dtype of one record, from FIELDS / SIZE / TYPE / COUNT."""
    fields, sizes, types = header["fields"], header["size"], header["type"]
    counts = header.get("count", ["1"] * len(fields))
    if not (len(fields) == len(sizes) == len(types) == len(counts)):
        raise BadInput("PCD header FIELDS/SIZE/TYPE/COUNT lengths differ", path)
    if len(set(fields)) != len(fields):
        raise BadInput("PCD header repeats a field name", path)
    spec = []
    for name, size, kind, count in zip(fields, sizes, types, counts):
        kind = kind.upper()
        try:
            size, count = int(size), int(count)
        except ValueError:
            raise BadInput(f"PCD field {name}: SIZE/COUNT are not integers", path) from None
        if kind not in _KINDS or size not in ((2, 4, 8) if kind == "F" else (1, 2, 4, 8)) or count < 1:
            raise BadInput(f"PCD field {name}: unsupported TYPE {kind} SIZE {size} COUNT {count}", path)
        spec.append((name, f"<{_KINDS[kind]}{size}") if count == 1 else (name, f"<{_KINDS[kind]}{size}", (count,)))
    return np.dtype(spec)  # packed: numpy structured dtypes have no padding unless align=True


def read_pcd(path) -> np.ndarray:
    """All records of a PCD file as a structured array (N,) with the header's field names (writable copy)."""
    return parse_pcd(read_bytes(path), path).copy()


def parse_pcd(data: bytes, path="<pcd>") -> np.ndarray:
    """Records of PCD bytes as a structured array (N,); for binary data a read-only view of ``data``."""
    header, offset = parse_header(data, path)
    dtype = record_dtype(header, path)
    try:
        n = int(header["points"][0])
    except (ValueError, IndexError):
        raise BadInput("PCD header POINTS is not an integer", path) from None
    if "width" in header and "height" in header:
        try:
            wh = int(header["width"][0]) * int(header["height"][0])
        except (ValueError, IndexError):
            raise BadInput("PCD header WIDTH/HEIGHT are not integers", path) from None
        if wh != n:
            raise BadInput(f"PCD header WIDTH x HEIGHT = {wh} but POINTS = {n}", path)
    mode = header["data"][0].lower() if header["data"] else ""
    if mode == "binary":
        need = dtype.itemsize * n
        if len(data) - offset < need:
            raise BadInput(f"PCD is truncated: {len(data) - offset} data bytes, {n} points of "
                           f"{dtype.itemsize} bytes need {need}", path)
        return np.frombuffer(data, dtype=dtype, count=n, offset=offset)
    if mode == "ascii":
        rows = data[offset:].decode("ascii", errors="replace").split("\n")
        rows = [r for r in rows if r.strip()][:n]
        if len(rows) < n:
            raise BadInput(f"PCD is truncated: {len(rows)} of {n} ascii points", path)
        try:
            flat = np.array(" ".join(rows).split(), dtype=np.float64)
        except ValueError:
            raise BadInput("PCD ascii data holds a non-number", path) from None
        width = sum(int(np.prod(dtype[k].shape)) or 1 for k in dtype.names)
        if flat.size != n * width:
            raise BadInput(f"PCD ascii data has {flat.size} values, expected {n * width}", path)
        flat = flat.reshape(n, width)
        out = np.zeros(n, dtype=dtype)
        col = 0
        for k in dtype.names:
            w = int(np.prod(dtype[k].shape)) or 1
            out[k] = flat[:, col:col + w].reshape(out[k].shape)
            col += w
        return out
    raise BadInput(f"PCD DATA {mode or '(empty)'} is not supported (binary or ascii only)", path)


def read_pcd_xyz(path) -> np.ndarray:
    """(N, 3) float64 x, y, z of a PCD file; non-finite points are dropped."""
    rec = parse_pcd(read_bytes(path), path)
    for k in ("x", "y", "z"):
        if rec.dtype.names is None or k not in rec.dtype.names:
            raise BadInput(f"PCD has no field {k!r} (fields: {', '.join(rec.dtype.names or ())})", path)
    xyz = np.empty((rec.shape[0], 3), dtype=np.float64)
    ok = None
    for i, k in enumerate(("x", "y", "z")):
        col = rec[k]
        xyz[:, i] = col
        fin = np.isfinite(col)  # per field at the stored dtype: cheaper than a row-wise reduction
        ok = fin if ok is None else ok & fin
    return xyz if ok.all() else xyz[ok]

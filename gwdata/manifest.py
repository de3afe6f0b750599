"""Dataset folders: ``manifest.json`` (shards with checksums, totals, format) and ``index.parquet`` (per clip).

A converted dataset is one folder::

    manifest.json      schema version, source, split, options, format, shards [{path, clips, bytes, sha256}]
    index.parquet      one row per clip: key, shard, member names/offsets/sizes, scene, timestamps, flags
    shards/*.tar       webdataset shards

Shard paths are relative to the manifest, so a folder can be moved, and merged manifests can point into other
folders. Everything here is deterministic: identical clips give identical bytes.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from . import clip as clipfmt
from .atomic import atomic_open, canonical_json, write_bytes_atomic
from .errors import GwdataError
from .shards import ShardInfo, ShardSetWriter, file_sha256

MANIFEST_SCHEMA = "gwdata.manifest/1"
MANIFEST_NAME = "manifest.json"
INDEX_NAME = "index.parquet"

INDEX_SCHEMA = pa.schema([
    ("key", pa.string()),
    ("shard", pa.string()),
    ("member_names", pa.list_(pa.string())),
    ("member_offsets", pa.list_(pa.int64())),
    ("member_sizes", pa.list_(pa.int64())),
    ("source", pa.string()),
    ("split", pa.string()),
    ("scene", pa.string()),
    ("camera", pa.string()),
    ("current_token", pa.string()),
    ("timestamps_us", pa.list_(pa.int64())),
    ("image_available", pa.list_(pa.bool_())),
    ("depth_available", pa.list_(pa.bool_())),
    ("pose_available", pa.list_(pa.bool_())),
    ("trajectory_available", pa.bool_()),
    ("ego_status_available", pa.bool_()),
    ("agents_available", pa.bool_()),
])


def index_row(meta: dict, shard: str, entry) -> dict:
    a = meta["available"]
    return {"key": entry.key, "shard": shard, "member_names": list(entry.names),
            "member_offsets": list(entry.offsets), "member_sizes": list(entry.sizes),
            "source": meta["source"], "split": meta["split"], "scene": meta["scene"], "camera": meta["camera"],
            "current_token": meta["current_token"], "timestamps_us": list(meta["timestamps_us"]),
            "image_available": list(a["image"]), "depth_available": list(a["depth"]),
            "pose_available": list(a["pose"]), "trajectory_available": bool(a["trajectory"]),
            "ego_status_available": bool(a["ego_status"]), "agents_available": bool(a["agents"])}


def clip_format_of(metas) -> dict:
    """The clip-format summary shared by all clips of a dataset; fields that differ are reported as 'mixed'."""
    keys = ("schema_version", "n_obs", "n_fut", "step_s", "image_hw", "depth_kind", "ego_origin")
    out = {}
    for k in keys:
        vals = {json.dumps(m[k]) for m in metas}
        out[k] = json.loads(vals.pop()) if len(vals) == 1 else ("mixed" if vals else None)
    return out


def write_index(path, rows) -> str:
    table = pa.Table.from_pylist(list(rows), schema=INDEX_SCHEMA)
    with atomic_open(path, "wb") as f:
        pq.write_table(table, f, compression="zstd")
    return file_sha256(path)


def write_manifest(folder, header: dict, shards, rows, clip_format: dict, extra=None) -> dict:
    """Write ``index.parquet`` then ``manifest.json`` (the manifest last, so its presence means complete)."""
    folder = Path(folder)
    rows = list(rows)
    index_sha = write_index(folder / INDEX_NAME, rows)
    manifest = {
        "schema_version": MANIFEST_SCHEMA,
        **header,
        "clip_format": clip_format,
        "shards": [{"path": s.path, "clips": s.clips, "bytes": s.bytes, "sha256": s.sha256} for s in shards],
        "index": {"path": INDEX_NAME, "sha256": index_sha, "rows": len(rows)},
        "totals": {"clips": len(rows), "shards": len(shards), "bytes": sum(s.bytes for s in shards),
                   "scenes": len({r["scene"] for r in rows})},
    }
    if extra:
        manifest.update(extra)
    write_bytes_atomic(folder / MANIFEST_NAME, canonical_json(manifest))
    return manifest


class DatasetWriter:
    """Write clip dicts (or encoded member dicts) into a dataset folder: shards, index and manifest.

    Args:
        folder: output dataset folder.
        header: manifest fields describing the dataset (source, split, converter, options, options_hash).
        prefix: shard name prefix.
    """

    def __init__(self, folder, header: dict, prefix: str, max_clips: int = 1000, max_bytes: int = 1 << 30):
        self.folder = Path(folder)
        self.header = header
        self._shards = ShardSetWriter(self.folder, prefix, max_clips=max_clips, max_bytes=max_bytes)
        self._rows = []
        self._metas = []
        self._keys = set()

    @property
    def clips(self) -> int:
        return len(self._rows)

    def add(self, clip: dict):
        self.add_encoded(clipfmt.encode_clip(clip))

    def add_encoded(self, members: dict):
        meta = json.loads(members["meta.json"])
        key = meta["key"]
        if key != clipfmt.sanitize_key(key):
            raise ValueError(f"clip key {key!r} is not sanitised")
        if key in self._keys:
            raise ValueError(f"duplicate clip key {key!r}")
        self._keys.add(key)
        shard, entry = self._shards.add_clip(key, members)
        self._rows.append(index_row(meta, shard, entry))
        self._metas.append(meta)

    def close(self, extra=None) -> dict:
        shards = self._shards.close()
        return write_manifest(self.folder, self.header, shards, self._rows, clip_format_of(self._metas), extra)

    def abort(self):
        self._shards.abort()


# --------------------------------------------------------------------------------------------------------------
# Reading


def resolve_manifest_path(path) -> Path:
    p = Path(path)
    if p.is_dir():
        p = p / MANIFEST_NAME
    if not p.exists():
        raise GwdataError("no manifest.json here (is this a converted dataset folder?)", p)
    return p


def load_manifest(path) -> dict:
    """Read and check a manifest; returns the dict with ``_path`` (its resolved path) added."""
    p = resolve_manifest_path(path)
    try:
        m = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise GwdataError(f"manifest is not valid JSON ({e})", p) from None
    if not isinstance(m, dict) or m.get("schema_version") != MANIFEST_SCHEMA:
        raise GwdataError(f"not a {MANIFEST_SCHEMA} manifest (schema_version "
                          f"{m.get('schema_version') if isinstance(m, dict) else None!r})", p)
    for k in ("source", "split", "shards", "index", "clip_format"):
        if k not in m:
            raise GwdataError(f"manifest lacks {k!r}", p)
    m["_path"] = str(p.resolve())
    return m


def load_index(manifest: dict) -> pa.Table:
    folder = Path(manifest["_path"]).parent
    p = folder / manifest["index"]["path"]
    try:
        table = pq.read_table(p)
    except (OSError, pa.ArrowInvalid) as e:
        raise GwdataError(f"clip index cannot be read ({e})", p) from None
    if table.num_rows != manifest["index"]["rows"]:
        raise GwdataError(f"clip index has {table.num_rows} rows, manifest says {manifest['index']['rows']}", p)
    return table


def verify_checksums(manifest: dict) -> list:
    """Check every shard's and the index's sha256; returns a list of one-line problems (empty when all match)."""
    folder = Path(manifest["_path"]).parent
    problems = []
    items = [(s["path"], s["sha256"]) for s in manifest["shards"]]
    items.append((manifest["index"]["path"], manifest["index"]["sha256"]))
    for rel, want in items:
        p = folder / rel
        try:
            got = file_sha256(p)
        except GwdataError as e:
            problems.append(str(e))
            continue
        if got != want:
            problems.append(f"{p}: sha256 {got[:12]}… does not match the manifest's {want[:12]}…")
    return problems


def merge_manifests(paths, out_folder) -> dict:
    """Join several dataset folders (e.g. ``--partition i/n`` outputs) into one manifest in ``out_folder``.

    Shards stay where they are; the merged manifest points at them relative to itself. Every checksum is
    verified first, and the parts must agree on source, split, converter and options.
    """
    out_folder = Path(out_folder).resolve()
    parts = [load_manifest(p) for p in paths]
    if not parts:
        raise GwdataError("nothing to merge")
    for m in parts:
        if Path(m["_path"]).parent == out_folder:
            raise GwdataError("--out is one of the folders being merged; merge into a new folder", out_folder)
    problems = [msg for m in parts for msg in verify_checksums(m)]
    if problems:
        raise GwdataError("checksum mismatch: " + "; ".join(problems))
    ref = parts[0]
    for m in parts[1:]:
        for k in ("source", "split", "converter", "options_hash"):
            if m.get(k) != ref.get(k):
                raise GwdataError(f"cannot merge: {k} differs ({ref.get(k)!r} vs {m.get(k)!r})", m["_path"])
    shards, rows, seen = [], [], set()
    for m in parts:
        folder = Path(m["_path"]).parent
        index = load_index(m).to_pylist()
        relmap = {}
        for s in m["shards"]:
            rel = os.path.relpath(folder / s["path"], out_folder)
            relmap[s["path"]] = rel
            shards.append(ShardInfo(rel, s["clips"], s["bytes"], s["sha256"]))
        for r in index:
            if r["key"] in seen:
                raise GwdataError(f"cannot merge: clip key {r['key']!r} appears twice", m["_path"])
            seen.add(r["key"])
            r["shard"] = relmap[r["shard"]]
            rows.append(r)
    # empty parts (idle shares of a partitioned job) have no format of their own
    formats = {json.dumps(m["clip_format"], sort_keys=True) for m in parts if m["index"]["rows"]} or \
        {json.dumps(ref["clip_format"], sort_keys=True)}
    clip_format = json.loads(next(iter(formats))) if len(formats) == 1 else \
        {"mixed": [json.loads(f) for f in sorted(formats)]}
    header = {k: ref[k] for k in ("source", "split", "converter", "options", "options_hash") if k in ref}
    failed = sorted({s for m in parts for s in m.get("failed_scenes", [])})
    extra = {"merged_from": [os.path.relpath(Path(m["_path"]), out_folder) for m in parts]}
    if failed:
        extra["failed_scenes"] = failed
    out_folder.mkdir(parents=True, exist_ok=True)
    return write_manifest(out_folder, header, shards, rows, clip_format, extra)

"""Dataset folders: ``manifest.json`` (shards with checksums, totals, format) and ``index.parquet`` (per clip).

A converted dataset is one folder::

    manifest.json      schema version, source, split, options, format, shards [{path, clips, bytes, sha256}]
    index.parquet      one row per clip: key, shard, its segment, the byte range and CRC32 of every member the
                       clip needs, scene, timestamps, availability flags
    shards/*.tar       webdataset shards of segments (gwdata.segment)

Shard paths are relative to the manifest, so a folder can be moved, and merged manifests can point into other
folders. Everything here is deterministic: identical clips give identical bytes. Writing is incremental: the
index goes out in fixed-size row groups and the manifest is streamed, so memory does not grow with the clips.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from . import clip as clipfmt
from .atomic import atomic_open
from .errors import GwdataError
from .paths import inside, relative
from .segment import MAX_SEGMENT_FRAMES, SEGMENT_MEMBER, SegmentBuilder
from .shards import ShardInfo, ShardSetWriter, file_sha256

MANIFEST_SCHEMA = "gwdata.manifest/2"
V1_MANIFEST_SCHEMA = "gwdata.manifest/1"
MANIFEST_NAME = "manifest.json"
INDEX_NAME = "index.parquet"
ROW_GROUP_ROWS = 4096  # index rows held in memory before a row group is written (a few MB)

INDEX_SCHEMA = pa.schema([
    ("key", pa.string()),
    ("shard", pa.string()),
    ("segment", pa.string()),
    ("segment_start", pa.int32()),
    ("segment_offset", pa.int64()),
    ("segment_size", pa.int64()),
    ("segment_crc32", pa.uint32()),
    ("member_names", pa.list_(pa.string())),
    ("member_offsets", pa.list_(pa.int64())),
    ("member_sizes", pa.list_(pa.int64())),
    ("member_crc32", pa.list_(pa.uint32())),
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


def index_rows(segment, shard: str, entry) -> list:
    """Index rows of the clips of one written segment (``entry``: its SampleEntry in ``shard``)."""
    where = {n: (o, z, c) for n, o, z, c in zip(entry.names, entry.offsets, entry.sizes, entry.crc32)}
    seg_off, seg_size, seg_crc = where[SEGMENT_MEMBER]
    rows = []
    for n, meta in enumerate(segment.clip_metas):
        names = list(segment.clip_members(n).items())
        a = meta["available"]
        rows.append({
            "key": meta["key"], "shard": shard, "segment": segment.key, "segment_start": meta["segment_start"],
            "segment_offset": seg_off, "segment_size": seg_size, "segment_crc32": seg_crc,
            "member_names": [local for local, _ in names],
            "member_offsets": [where[stored][0] for _, stored in names],
            "member_sizes": [where[stored][1] for _, stored in names],
            "member_crc32": [where[stored][2] for _, stored in names],
            "source": meta["source"], "split": meta["split"], "scene": meta["scene"], "camera": meta["camera"],
            "current_token": meta["current_token"], "timestamps_us": list(meta["timestamps_us"]),
            "image_available": list(a["image"]), "depth_available": list(a["depth"]),
            "pose_available": list(a["pose"]), "trajectory_available": bool(a["trajectory"]),
            "ego_status_available": bool(a["ego_status"]), "agents_available": bool(a["agents"])})
    return rows


FORMAT_KEYS = ("schema_version", "n_obs", "n_fut", "step_s", "image_hw", "depth_kind", "ego_origin")


class FormatSummary:
    """The clip-format summary shared by all clips of a dataset, accumulated clip by clip (or from other
    summaries' ``values``); fields that differ are reported as 'mixed'."""

    def __init__(self, values=None):
        self.values = {k: set(values.get(k, ())) if values else set() for k in FORMAT_KEYS}

    def add(self, meta: dict):
        for k in FORMAT_KEYS:
            v = self.values[k]
            if len(v) < 2:  # 'mixed' needs two values at most: memory stays constant
                v.add(json.dumps(meta[k]))

    def merge(self, values: dict):
        for k in FORMAT_KEYS:
            self.values[k].update(values.get(k, ()))

    def as_values(self) -> dict:
        """JSON-able form for done records, read back by :meth:`merge`."""
        return {k: sorted(v) for k, v in self.values.items()}

    def result(self) -> dict:
        return {k: (json.loads(next(iter(v))) if len(v) == 1 else ("mixed" if v else None))
                for k, v in self.values.items()}


def clip_format_of(metas) -> dict:
    s = FormatSummary()
    for m in metas:
        s.add(m)
    return s.result()


class IndexWriter:
    """Write ``index.parquet`` incrementally: rows buffer until ROW_GROUP_ROWS, then go out as one row group.

    Row groups hold exactly ROW_GROUP_ROWS rows (the last fewer), whatever the chunks rows arrive in, so the
    same rows give the same bytes. The file is published atomically on :meth:`close`.
    """

    def __init__(self, path, row_group_rows: int = ROW_GROUP_ROWS):
        self.path = Path(path)
        self.rows = 0
        self._group = row_group_rows
        self._ctx = atomic_open(self.path, "wb")
        self._f = self._ctx.__enter__()
        self._writer = pq.ParquetWriter(self._f, INDEX_SCHEMA, compression="zstd")
        self._buf, self._buffered = [], 0
        self.scenes = set()

    def add_rows(self, rows: list):
        if rows:
            self.add_table(pa.Table.from_pylist(rows, schema=INDEX_SCHEMA))

    def add_table(self, table: pa.Table):
        if table.num_rows == 0:
            return
        if table.schema != INDEX_SCHEMA:
            table = table.select(INDEX_SCHEMA.names).cast(INDEX_SCHEMA)
        self.scenes.update(table.column("scene").unique().to_pylist())
        self._buf.append(table)
        self._buffered += table.num_rows
        self.rows += table.num_rows
        if self._buffered >= self._group:
            self._flush(final=False)

    def _flush(self, final: bool):
        t = pa.concat_tables(self._buf).combine_chunks() if self._buf else None
        self._buf, self._buffered = [], 0
        if t is None:
            return
        start = 0
        while t.num_rows - start >= self._group or (final and start < t.num_rows):
            n = min(self._group, t.num_rows - start)
            self._writer.write_table(t.slice(start, n), row_group_size=n)
            start += n
        if start < t.num_rows:
            rest = t.slice(start)
            self._buf, self._buffered = [rest], rest.num_rows

    def close(self) -> dict:
        """Publish the index; returns its manifest entry {path, sha256, rows}."""
        self._flush(final=True)
        self._writer.close()
        self._ctx.__exit__(None, None, None)
        return {"path": self.path.name, "sha256": file_sha256(self.path), "rows": self.rows}

    def abort(self):
        try:
            self._writer.close()
        except Exception:  # noqa: BLE001 - the temp file is deleted next either way
            pass
        try:
            raise RuntimeError("aborted")
        except RuntimeError as e:
            self._ctx.__exit__(type(e), e, e.__traceback__)


def _indent(text: str, depth: int) -> str:
    return text.replace("\n", "\n" + " " * depth)


def _dump(obj) -> str:
    return json.dumps(obj, sort_keys=True, indent=1, ensure_ascii=True, allow_nan=False)


def write_manifest(folder, header: dict, shards, index: dict, clip_format: dict, scenes: int, extra=None) -> dict:
    """Stream ``manifest.json`` (after the index: its presence means the folder is complete).

    ``shards`` is any iterable of ShardInfo (or dicts with path/clips/bytes/sha256), consumed once and never held
    in memory. The bytes equal ``canonical_json`` of the returned manifest; the returned dict holds the shard
    list only when it has at most 10 000 entries (``shards_listed`` says which).
    """
    folder = Path(folder)
    body = {"schema_version": MANIFEST_SCHEMA, **header, "clip_format": clip_format, "index": index}
    if extra:
        body.update(extra)
    late_keys = ("shards", "totals")
    for k in late_keys:
        body.pop(k, None)
    keys = sorted(set(body) | set(late_keys))
    totals = {"clips": 0, "shards": 0, "bytes": 0, "scenes": int(scenes)}
    kept = []
    with atomic_open(folder / MANIFEST_NAME, "w") as f:
        f.write("{")
        for n, k in enumerate(keys):
            f.write(("," if n else "") + "\n " + json.dumps(k) + ": ")
            if k == "shards":
                first = True
                for s in shards:
                    d = s if isinstance(s, dict) else {"path": s.path, "clips": s.clips, "bytes": s.bytes,
                                                       "sha256": s.sha256}
                    d = {"bytes": int(d["bytes"]), "clips": int(d["clips"]), "path": d["path"], "sha256": d["sha256"]}
                    f.write(("[" if first else ",") + "\n  " + _indent(_dump(d), 2))
                    first = False
                    totals["clips"] += d["clips"]
                    totals["shards"] += 1
                    totals["bytes"] += d["bytes"]
                    kept.append(d)  # O(shards), not O(clips): the caller reports them
                f.write("[]" if first else "\n ]")
            elif k == "totals":
                f.write(_indent(_dump(totals), 1))
            else:
                f.write(_indent(_dump(body[k]), 1))
        f.write("\n}\n")
    if totals["clips"] != index["rows"]:
        raise RuntimeError(f"manifest lists {totals['clips']} clips in shards, the index {index['rows']}")
    return dict(body, totals=totals, shards=kept)


class DatasetWriter:
    """Write clip dicts (or encoded member dicts) into a dataset folder: segments in shards, index, manifest.

    Consecutive clips that continue each other (same scene and camera, overlapping frames with identical
    bytes) share a segment, so each frame is stored once. Memory holds one open segment, one index row group
    and the set of clip keys seen (to refuse duplicates).

    Args:
        folder: output dataset folder.
        header: manifest fields describing the dataset (source, split, converter, options, options_hash).
        prefix: shard name prefix.
    """

    def __init__(self, folder, header: dict, prefix: str, max_clips: int = 1000, max_bytes: int = 1 << 30,
                 max_segment_frames: int = MAX_SEGMENT_FRAMES):
        self.folder = Path(folder)
        self.header = header
        self._shards = ShardSetWriter(self.folder, prefix, max_clips=max_clips, max_bytes=max_bytes)
        self._segments = SegmentBuilder(max_segment_frames, max_clips, max_bytes)
        self._index = None
        self._format = FormatSummary()
        self._keys = set()

    @property
    def clips(self) -> int:
        return len(self._keys)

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
        self._format.add(meta)
        for seg in self._segments.add(members):
            self._write(seg)

    def _write(self, seg):
        if self._index is None:
            self._index = IndexWriter(self.folder / INDEX_NAME)
        shard, entry = self._shards.add_sample(seg.key, seg.members, seg.n_clips)
        self._index.add_rows(index_rows(seg, shard, entry))

    def close(self, extra=None) -> dict:
        for seg in self._segments.close():
            self._write(seg)
        shards = self._shards.close()
        if self._index is None:
            self.folder.mkdir(parents=True, exist_ok=True)
            self._index = IndexWriter(self.folder / INDEX_NAME)
        scenes = len(self._index.scenes)
        index = self._index.close()
        return write_manifest(self.folder, self.header, shards, index, self._format.result(), scenes, extra)

    def abort(self):
        self._shards.abort()
        if self._index is not None:
            self._index.abort()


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
    version = m.get("schema_version") if isinstance(m, dict) else None
    if version == V1_MANIFEST_SCHEMA:
        raise GwdataError(f"this dataset is in clip format v1 ({V1_MANIFEST_SCHEMA}), which this gwdata no longer "
                          f"reads; reconvert it to {clipfmt.SCHEMA_VERSION}: rerun the gwdata convert command that "
                          "made it", p)
    if version != MANIFEST_SCHEMA:
        raise GwdataError(f"not a {MANIFEST_SCHEMA} manifest (schema_version {version!r})", p)
    for k in ("source", "split", "shards", "index", "clip_format"):
        if k not in m:
            raise GwdataError(f"manifest lacks {k!r}", p)
    m["_path"] = str(p.resolve())
    _check_paths(m, Path(m["_path"]))
    return m


def _shard_folders(path: Path, doc: dict, depth: int = 0) -> list:
    """Folders a manifest's shards may lie in: its own, and for a merged manifest those of the parts it was merged
    from (recursively: a part may itself be a merged manifest). Each part must be a manifest.json that exists."""
    folders = [path.parent]
    for rel in doc.get("merged_from") or []:
        norm = relative(rel, path, "merged_from entry")
        part = Path(os.path.normpath(path.parent / norm))
        if part.name != MANIFEST_NAME or not part.is_file():
            raise GwdataError(f"merged_from entry {rel!r} is not an existing {MANIFEST_NAME}", path)
        if depth >= 8:
            raise GwdataError("merged_from nests more than 8 levels deep", path)
        try:
            sub = json.loads(part.read_text())
        except (OSError, ValueError) as e:
            raise GwdataError(f"merged part manifest is not valid JSON ({e})", part) from None
        folders.extend(_shard_folders(part, sub if isinstance(sub, dict) else {}, depth + 1))
    return folders


def _check_paths(m: dict, path: Path) -> None:
    """Refuse a manifest whose index or shard paths lead out of the folders it may use (GwdataError naming it)."""
    folder = path.parent
    if not isinstance(m["shards"], list) or not isinstance(m["index"], dict):
        raise GwdataError("manifest 'shards' must be a list and 'index' a mapping", path)
    inside(folder, m["index"].get("path"), path, "index path")
    within = _shard_folders(path, m) if m.get("merged_from") else None
    for i, s in enumerate(m["shards"]):
        if not isinstance(s, dict) or not {"path", "clips", "bytes", "sha256"} <= s.keys():
            raise GwdataError(f"manifest shard entry {i} is not a mapping with path, clips, bytes and sha256", path)
        inside(folder, s["path"], path, "shard path", within=within)


def _check_index_shards(manifest: dict, table: pa.Table, where) -> None:
    """Readers open the index's shard names: only those the manifest lists (checked by load_manifest) may appear."""
    listed = {s["path"] for s in manifest["shards"]}
    named = set(pc.unique(table.column("shard")).to_pylist()) if "shard" in table.column_names else set()
    unknown = sorted(str(x) for x in named - listed)
    if unknown:
        raise GwdataError(f"clip index names shard {unknown[0]!r}, which the manifest does not list", where)


def index_path(manifest: dict) -> Path:
    return Path(manifest["_path"]).parent / manifest["index"]["path"]


def load_index(manifest: dict) -> pa.Table:
    p = index_path(manifest)
    try:
        table = pq.read_table(p)
    except (OSError, pa.ArrowInvalid) as e:
        raise GwdataError(f"clip index cannot be read ({e})", p) from None
    if table.num_rows != manifest["index"]["rows"]:
        raise GwdataError(f"clip index has {table.num_rows} rows, manifest says {manifest['index']['rows']}", p)
    missing = [c for c in INDEX_SCHEMA.names if c not in table.column_names]
    if missing:
        raise GwdataError(f"clip index lacks columns {missing}: not a {clipfmt.SCHEMA_VERSION} index; reconvert", p)
    _check_index_shards(manifest, table, p)
    return table


def iter_index(manifest: dict, batch_rows: int = ROW_GROUP_ROWS):
    """The index as a stream of pyarrow Tables (row group by row group), without loading it whole."""
    p = index_path(manifest)
    try:
        f = pq.ParquetFile(p)
    except (OSError, pa.ArrowInvalid) as e:
        raise GwdataError(f"clip index cannot be read ({e})", p) from None
    for batch in f.iter_batches(batch_size=batch_rows):
        yield pa.Table.from_batches([batch])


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
    verified first, and the parts must agree on source, split, converter and options. The indexes are streamed
    row group by row group; only the clip keys are held (to refuse duplicates).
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
    # empty parts (idle shares of a partitioned job) have no format of their own
    formats = {json.dumps(m["clip_format"], sort_keys=True) for m in parts if m["index"]["rows"]} or \
        {json.dumps(ref["clip_format"], sort_keys=True)}
    clip_format = json.loads(next(iter(formats))) if len(formats) == 1 else \
        {"mixed": [json.loads(f) for f in sorted(formats)]}
    out_folder.mkdir(parents=True, exist_ok=True)
    index = IndexWriter(out_folder / INDEX_NAME)
    shards, seen = [], set()
    try:
        for m in parts:
            folder = Path(m["_path"]).parent
            relmap = {}
            for s in m["shards"]:
                rel = os.path.relpath(folder / s["path"], out_folder)
                relmap[s["path"]] = rel
                shards.append(ShardInfo(rel, s["clips"], s["bytes"], s["sha256"]))
            for table in iter_index(m):
                _check_index_shards(m, table, index_path(m))
                for key in table.column("key").to_pylist():
                    if key in seen:
                        raise GwdataError(f"cannot merge: clip key {key!r} appears twice", m["_path"])
                    seen.add(key)
                col = pa.array([relmap[x] for x in table.column("shard").to_pylist()], pa.string())
                index.add_table(table.set_column(table.schema.get_field_index("shard"), "shard", col))
    except BaseException:
        index.abort()
        raise
    header = {k: ref[k] for k in ("source", "split", "converter", "options", "options_hash") if k in ref}
    failed = sorted({s for m in parts for s in m.get("failed_scenes", [])})
    extra = {"merged_from": [os.path.relpath(Path(m["_path"]), out_folder) for m in parts]}
    if failed:
        extra["failed_scenes"] = failed
    scenes = len(index.scenes)
    return write_manifest(out_folder, header, shards, index.close(), clip_format, scenes, extra)

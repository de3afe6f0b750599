"""The conversion runner behind `gwdata convert SOURCE`: parallel, resumable, failure-isolating, bounded memory.

Output folder::

    manifest.json, index.parquet, shards/       the converted dataset (index and manifest written last)
    failures.jsonl                              failed and skipped scenes, failed and flagged frames (latest run;
                                                files named by their path relative to --root)
    .gwdata/job.json                            the job this folder belongs to (source, split, partition)
    .gwdata/parts/<prefix>-<scene>-NNNNNN.tar   one finished scene's segments, cut to the shard limits
    .gwdata/parts/<scene>.index.parquet         that scene's index rows
    .gwdata/done/<scene>.json                   done record: parts with sha256, frame records, options hash
    .gwdata/failed/<scene>.json                 the scene's last error (scene, stage, error, traceback)

A worker converts one scene straight into its final shard bytes (the scene's parts), so a shard never holds two
scenes and a rerun that changes one scene rewrites only that scene's shards. Packing then publishes each part
as ``shards/<same name>`` (a hard link, or a copy where the file system has none) and streams the per-scene
index files into ``index.parquet`` and the manifest, holding one scene's rows at a time. Every file is written
atomically and deterministically, and packing is a pure function of the done records, so a run killed at any
moment and rerun yields byte-identical shards, index and manifest.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import multiprocessing as mp
import os
import re
import shutil
import signal
import sys
import time
import traceback
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.parquet as pq

from . import clip as clipfmt
from .assembly import ClipOptions, StreamAssembler, options_hash
from .atomic import atomic_open, canonical_json, remove_stale_temps, temp_path, write_bytes_atomic, \
    write_json_atomic
from .errors import BadInput, GwdataError, SkipScene
from .manifest import INDEX_NAME, MANIFEST_NAME, FormatSummary, IndexWriter, index_rows, write_manifest
from .paths import inside
from .segment import MAX_SEGMENT_FRAMES, SegmentBuilder
from .shards import ShardSetWriter, file_sha256
from .sources import get_source
from .threads import one_blas_thread

WORK = ".gwdata"
LAYOUT = f"{clipfmt.SCHEMA_VERSION}; segments of at most {MAX_SEGMENT_FRAMES} frames; one scene per shard"
INTERRUPTED = "interrupted: rerun the same command to resume"


@dataclass
class Summary:
    scenes: int = 0
    converted: int = 0
    reused: int = 0
    skipped: int = 0
    failed: int = 0
    clips: int = 0
    frames: int = 0
    seconds: float = 0.0
    future_unavailable: int = 0
    frames_failed: int = 0
    frame_warnings: int = 0
    frame_clips_lost: int = 0
    map_clips: int = 0
    map_notes: list = field(default_factory=list)  # scenes that asked for a map and have none: "scene: why"
    clip_skips: Counter = field(default_factory=Counter)
    skip_examples: dict = field(default_factory=dict)
    scene_skips: list = field(default_factory=list)
    filter_line: str = ""
    errors: list = field(default_factory=list)
    manifest: dict = None

    def lines(self) -> list:
        fps = self.frames / self.seconds if self.seconds > 0 else 0.0
        out = [f"scenes: {self.scenes} ({self.converted} converted, {self.reused} already done, "
               f"{self.skipped} skipped, {self.failed} failed)",
               *(f"skipped scene: {s}" for s in self.scene_skips[:10]),
               f"clips: {self.clips} in the manifest; {self.frames} source frames processed this run "
               f"({fps:.1f} frames/s overall, start-up and packing included)"]
        if self.filter_line:
            out.append(self.filter_line)
        if self.frames_failed:
            out.append(f"frames failed: {self.frames_failed} (a source file missing or unreadable; "
                       f"{self.frame_clips_lost} clips not written because they observe one; each frame is listed "
                       "in failures.jsonl, and --retry-failed retries their scenes)")
        if self.frame_warnings:
            out.append(f"frames flagged by quality checks: {self.frame_warnings} (items marked unavailable; "
                       "listed in failures.jsonl as warnings)")
        if self.map_clips or self.map_notes:
            out.append(f"clips with a drivable-area map: {self.map_clips}")
        if self.map_notes:
            out.append(f"scenes without a map: {len(self.map_notes)} (their clips carry none; e.g. "
                       f"{self.map_notes[0]})")
        if self.future_unavailable:
            out.append(f"clips with some future frame unavailable (flagged in meta): {self.future_unavailable}")
        for reason, n in sorted(self.clip_skips.items()):
            example = self.skip_examples.get(reason)
            out.append(f"clips skipped: {n} x {reason}" + (f" (e.g. {example})" if example else ""))
        for e in self.errors[:10]:
            out.append(f"error: {e}")
        if len(self.errors) > 10:
            out.append(f"... and {len(self.errors) - 10} more errors in failures.jsonl")
        return out


def _scene_file(scene: str) -> str:
    return clipfmt.sanitize_key(scene)


def _worker_init():
    """Workers must not outlive a killed parent (they would keep writing parts behind a rerun), and Ctrl-C is
    the parent's to handle: a worker ignores SIGINT and is terminated by the parent instead, without a
    traceback of its own."""
    try:
        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # the parent's terminate(): unwind (atomic writers delete their temp files), then exit without a traceback
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(1))


def _one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {msg}" if not isinstance(e, GwdataError) else msg


def _part_pattern(prefix: str, name: str):
    return re.compile(re.escape(f"{prefix}-{name}-") + r"[0-9]{6}\.tar$")


class _SceneWriter:
    """One scene's segments -> its part shards and its index file (both in .gwdata/parts)."""

    def __init__(self, work: Path, prefix: str, name: str, max_clips: int, max_bytes: int):
        self.work, self.name, self.prefix = work, name, prefix
        self.shards = ShardSetWriter(work, f"{prefix}-{name}", max_clips=max_clips, max_bytes=max_bytes,
                                     subdir="parts")
        self.index = None
        self.format = FormatSummary()
        self.clips = 0
        self._keys = set()

    def write(self, seg):
        for m in seg.clip_metas:
            if m["key"] in self._keys:
                raise BadInput(f"two clips of scene get the key {m['key']!r} (frame tokens collide after "
                               "sanitising)")
            self._keys.add(m["key"])
            self.format.add(m)
        part, entry = self.shards.add_sample(seg.key, seg.members, seg.n_clips)
        if self.index is None:
            self.index = IndexWriter(self.work / "parts" / f"{self.name}.{INDEX_NAME}")
        self.index.add_rows(index_rows(seg, "shards/" + part.split("/", 1)[1], entry))
        self.clips += seg.n_clips

    def close(self) -> dict:
        parts = [{"part": s.path, "path": "shards/" + s.path.split("/", 1)[1], "clips": s.clips, "bytes": s.bytes,
                  "sha256": s.sha256} for s in self.shards.close()]
        index = self.index.close()
        keep = {p["part"].split("/", 1)[1] for p in parts}
        pattern = _part_pattern(self.prefix, self.name)
        for p in (self.work / "parts").iterdir():  # parts of an earlier, longer version of this scene
            if pattern.match(p.name) and p.name not in keep:
                p.unlink()
        return {"parts": parts, "index": {"part": f"parts/{index['path']}", "sha256": index["sha256"],
                                          "rows": index["rows"]}, "clip_format": self.format.as_values()}

    def abort(self):
        self.shards.abort()
        if self.index is not None:
            self.index.abort()


def convert_scene(job: dict) -> dict:
    """Worker: convert one scene into part shards and a done record. Never raises; returns the record."""
    task, work = job["task"], Path(job["work"])
    name = _scene_file(task.scene)
    cls = get_source(job["source"])
    opts: ClipOptions = job["clip_options"]
    max_clips, max_bytes = job["limits"]
    stage = "load"
    writer = None
    try:
        scene = cls.load_scene(task, job["source_options"])
        stage = "assemble"
        header = dict(job["header"], split=scene.split or job["header"]["split"], time_source=scene.time_source)
        writer = _SceneWriter(work, job["prefix"], name, max_clips, max_bytes)
        skips, examples, frames, fut_missing, map_clips = Counter(), {}, 0, 0, 0
        requested, emitted, frame_records = set(), set(), []
        for camera in sorted(scene.streams):
            asm = StreamAssembler(cls, scene.scene, camera, scene.streams[camera], opts, header, scene.drivable)
            segments = SegmentBuilder(MAX_SEGMENT_FRAMES, max_clips, max_bytes)
            for members in asm.clips(scene.want_tokens):
                for seg in segments.add(members):
                    writer.write(seg)
            for seg in segments.close():
                writer.write(seg)
            skips.update(asm.skipped)
            for k, v in asm.examples.items():
                examples.setdefault(k, v)
            frames += asm.frames_processed
            fut_missing += asm.future_unavailable
            map_clips += asm.map_clips
            requested |= asm.requested
            emitted |= asm.emitted
            frame_records += asm.frame_records
        stage = "write"
        if writer.clips == 0:
            writer.abort()
            writer = None
            _remove_parts(work, job["prefix"], name)
            # no clip and no skip reason: e.g. a scene filter selects nothing here; not a failure or a skip
            status = "skipped" if examples else "empty"
            part_info = dict(status=status, clips=0, parts=[], index=None,
                             reason="; ".join(examples.values()) or "no clip selected")
        else:
            n = writer.clips
            part_info = dict(status="done", clips=n, **writer.close())
            writer = None
        if scene.want_tokens is not None:
            part_info["filter"] = {"requested": sorted(requested), "emitted": sorted(emitted)}
        if scene.drivable is not None or scene.map_note:
            part_info["map"] = {"clips": map_clips, "note": scene.map_note}
        return _finish_scene(work, name, job, task, part_info, skips=skips, examples=examples, frames=frames,
                             future_unavailable=fut_missing, notes=scene.notes, frame_records=frame_records)
    except SkipScene as e:
        if writer is not None:
            writer.abort()
        return _finish_scene(work, name, job, task, dict(status="skipped", clips=0, parts=[], index=None,
                                                         reason=_one_line(e), stage=stage))
    except Exception as e:  # one scene's failure must not stop the others
        if writer is not None:
            writer.abort()
        record = {"scene": task.scene, "status": "error", "stage": stage, "error": _one_line(e),
                  "traceback": traceback.format_exc()}
        write_json_atomic(work / "failed" / f"{name}.json", record)
        return record
    except BaseException:  # Ctrl-C in a single-process run: leave no temp file, let the parent report it
        if writer is not None:
            writer.abort()
        raise


def _remove_unreferenced_parts(work: Path):
    """Delete part files no done record names (e.g. a gwdata.clip/1 folder's ``parts/<scene>.tar`` after its
    scenes were reconverted), so a folder never keeps a second copy of its data."""
    keep = set()
    for rec_path in (work / "done").glob("*.json"):
        rec = _load_json(rec_path) or {}
        keep.update(Path(p.get("part", "")).name for p in rec.get("parts", []) if isinstance(p, dict))
        if isinstance(rec.get("index"), dict):
            keep.add(Path(rec["index"].get("part", "")).name)
    for p in (work / "parts").iterdir():
        if p.is_file() and (p.name.endswith(".tar") or p.name.endswith(f".{INDEX_NAME}")) and p.name not in keep:
            p.unlink()


def _remove_parts(work: Path, prefix: str, name: str):
    pattern = _part_pattern(prefix, name)
    for p in (work / "parts").iterdir():
        if pattern.match(p.name) or p.name == f"{name}.{INDEX_NAME}":
            p.unlink()


def _finish_scene(work, name, job, task, part_info, skips=(), examples=None, frames=0, future_unavailable=0,
                  notes=(), frame_records=()):
    """Write a scene's done record (and clear its failure record); returns the record."""
    record = {"scene": task.scene, "layout": LAYOUT, "converter_version": job["header"]["converter"]["version"],
              "options_hash": job["header"]["options_hash"], "limits": list(job["limits"]),
              "clip_skips": dict(sorted(Counter(skips).items())),
              "skip_examples": dict(sorted((examples or {}).items())), "frames": frames,
              "future_unavailable": future_unavailable, "notes": list(notes),
              "frame_records": list(frame_records), **part_info}
    write_json_atomic(work / "done" / f"{name}.json", record)
    _clear(work / "failed" / f"{name}.json")
    return record


def _clear(path: Path):
    try:
        path.unlink()
    except FileNotFoundError:
        pass


def _load_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _record_files(work: Path, rec: dict, where) -> list:
    """(path, sha256) of every file a done record names, each checked to lie in .gwdata/parts."""
    items = [(p["part"], p["sha256"]) for p in rec.get("parts", [])]
    if rec.get("index"):
        items.append((rec["index"]["part"], rec["index"]["sha256"]))
    return [(Path(inside(work, rel, where, "done record's part", within=[work / "parts"])), sha) for rel, sha in items]


def _done_ok(work: Path, scene: str, header: dict, limits):
    """The scene's done record when it matches this job (options, converter version, storage layout and shard
    limits) and its part files are intact, else None."""
    where = work / "done" / f"{_scene_file(scene)}.json"
    rec = _load_json(where)
    if rec is None or rec.get("options_hash") != header["options_hash"] or rec.get("layout") != LAYOUT or \
            rec.get("converter_version") != header["converter"]["version"] or rec.get("limits") != list(limits):
        return None
    if rec["status"] == "done":
        for p, sha in _record_files(work, rec, where):
            if not p.exists() or file_sha256(p) != sha:
                return None
    return rec


def parse_partition(text):
    if text is None:
        return None
    try:
        i, n = (int(x) for x in str(text).split("/"))
    except ValueError:
        raise GwdataError(f"--partition wants i/n (e.g. 0/4), got {text!r}") from None
    if not (n >= 1 and 0 <= i < n):
        raise GwdataError(f"--partition {text}: need 0 <= i < n")
    return i, n


def check_out_and_root(root, out):
    """Refuse an output folder equal to or inside the raw root, and a raw root inside the output folder: the
    runner deletes files it did not write there (stale shards, --overwrite), and a source would list its own
    output as input."""
    r, o = os.path.realpath(root), os.path.realpath(out)
    if o == r:
        raise GwdataError("--out is the --root folder itself; write the dataset to a folder outside the raw data", out)
    if os.path.commonpath([r, o]) == r:
        raise GwdataError(f"--out lies inside --root ({root}); write the dataset to a folder outside the raw data",
                          out)
    if os.path.commonpath([r, o]) == o:
        raise GwdataError(f"--root lies inside --out ({out}); give --out a folder that holds no raw data", root)


def _clean_temps(out: Path, work: Path):
    """Leftovers of killed writers of this project, in the folders it writes, for the names it writes."""
    remove_stale_temps(out, [MANIFEST_NAME, INDEX_NAME, "failures.jsonl", "filter_missing.txt"])
    remove_stale_temps(out / "shards", ["*.tar"])
    remove_stale_temps(work, ["job.json"])
    remove_stale_temps(work / "parts", ["*.tar", f"*.{INDEX_NAME}"])
    remove_stale_temps(work / "done", ["*.json"])
    remove_stale_temps(work / "failed", ["*.json"])


def convert(source_name: str, root, out, clip_options: ClipOptions, source_options: dict, workers=None,
            overwrite=False, retry_failed=False, partition=None, limit_scenes=None, max_shard_clips=1000,
            max_shard_bytes=1 << 30, progress=True, echo=print) -> Summary:
    """Convert a raw dataset into a dataset folder; see the module docstring for the layout.

    Ctrl-C (KeyboardInterrupt) stops the workers and propagates; the caller reports :data:`INTERRUPTED`.
    """
    t_start = time.monotonic()
    out = Path(out)
    check_out_and_root(root, out)
    cls = get_source(source_name)
    src = cls(root, source_options)
    tasks = sorted(src.list_scenes(), key=lambda t: t.scene)
    names = [_scene_file(t.scene) for t in tasks]
    if len(set(names)) != len(names):
        raise GwdataError("scene names collide after sanitising; the source must give unique scene ids")
    part_spec = parse_partition(partition)
    if part_spec:
        tasks = tasks[part_spec[0]::part_spec[1]]
    if limit_scenes:
        tasks = tasks[:int(limit_scenes)]
    if not tasks and not part_spec:  # an empty share of a partitioned job is fine: it writes an empty manifest
        raise GwdataError("no scenes to convert (check --root, --split and filters)", root)
    split = src.split_name()
    version = cls.info.version
    content = src.content_options()
    header = {"source": cls.info.name, "split": split, "converter": {"name": cls.info.name, "version": version},
              "options": {"clip": clip_options.as_dict(), "source": content},
              "options_hash": options_hash(clip_options, content, cls.info.name, version),
              "ego_origin": cls.info.ego_origin, "depth_kind": cls.info.depth_kind, "heading": cls.info.heading}
    prefix = f"{header['source']}-{header['split']}"
    if part_spec:
        prefix += f"-p{part_spec[0]}of{part_spec[1]}"
    prefix = clipfmt.sanitize_key(prefix)
    limits = (int(max_shard_clips), int(max_shard_bytes))
    work = out / WORK
    _claim_folder(out, work, header, partition if part_spec else None, overwrite, echo)
    for line in src.startup_notes():  # after every input check: a refused job prints its one error line only
        echo(line)
    for sub in ("parts", "done", "failed"):
        (work / sub).mkdir(parents=True, exist_ok=True)
    _clean_temps(out, work)
    if overwrite:
        for sub in ("parts", "done", "failed"):
            for p in (work / sub).iterdir():
                p.unlink()
    done = {t.scene: _done_ok(work, t.scene, header, limits) for t in tasks}
    stale = [t.scene for t in tasks
             if done[t.scene] is None and (work / "done" / f"{_scene_file(t.scene)}.json").exists()]
    if retry_failed and stale:
        raise GwdataError(f"{len(stale)} finished scenes were converted with other options, shard limits or another "
                          f"converter version (e.g. {stale[0]}); --retry-failed only retries failed scenes: drop it "
                          "to reconvert them", out)
    if stale:
        echo(f"options, shard limits or converter version changed: reconverting {len(stale)} finished scene(s)")
    if retry_failed:  # scenes that failed, and scenes that lost clips to unreadable frames
        pending = [t for t in tasks if (work / "failed" / f"{_scene_file(t.scene)}.json").exists() or
                   any(r.get("kind") == "frame" for r in (done[t.scene] or {}).get("frame_records", []))]
    else:
        pending = [t for t in tasks if done[t.scene] is None]
    pending_names = {t.scene for t in pending}
    summary = Summary(scenes=len(tasks),
                      reused=sum(1 for t in tasks if done[t.scene] is not None and t.scene not in pending_names))
    jobs = [{"task": t, "work": str(work), "source": cls.info.name, "source_options": source_options,
             "clip_options": clip_options, "header": header, "prefix": prefix, "limits": limits} for t in pending]
    _run_jobs(jobs, workers, progress, summary, done)

    _remove_unreferenced_parts(work)
    # Publish every finished scene, in scene order, as the dataset.
    failed_scenes = [t.scene for t in tasks if done.get(t.scene) is None]
    summary.failed = len(failed_scenes)
    summary.skipped = sum(1 for t in tasks if (done.get(t.scene) or {}).get("status") == "skipped")
    _write_failures(out, work, tasks, done, root)  # first: it must exist even when packing finds no clip at all
    for t in tasks:
        rec = done.get(t.scene)
        if rec:
            summary.clip_skips.update(rec.get("clip_skips", {}))
            for reason, example in rec.get("skip_examples", {}).items():
                summary.skip_examples.setdefault(reason, example)
            summary.future_unavailable += rec.get("future_unavailable", 0)
            m = rec.get("map") or {}
            summary.map_clips += m.get("clips", 0)
            if m.get("note"):
                summary.map_notes.append(f"{t.scene}: {m['note']}")
            for r in rec.get("frame_records", []):
                if r["kind"] == "frame":
                    summary.frames_failed += 1
                else:
                    summary.frame_warnings += 1
            summary.frame_clips_lost += len({k for r in rec.get("frame_records", []) for k in r["clips"]})
            if rec["status"] == "skipped":
                summary.scene_skips.append(f"{t.scene}: {rec.get('reason', '')}")
        else:
            err = _load_json(work / "failed" / f"{_scene_file(t.scene)}.json") or {}
            summary.errors.append(f"{t.scene} [{err.get('stage', '?')}]: {err.get('error', 'not converted')}")
    _pack(out, work, tasks, done, header, part_spec, failed_scenes, prefix, limits, summary)
    _report_filter(out, src.wanted_tokens(), [done.get(t.scene) for t in tasks], summary,
                   complete=not (part_spec or limit_scenes))
    # again at the end: a worker of a killed run that was still finishing a write (e.g. in fsync) when this run
    # started was alive then, and its temp file is stale only now
    _clean_temps(out, work)
    summary.seconds = time.monotonic() - t_start
    return summary


def _report_filter(out: Path, wanted, records, summary, complete: bool):
    """With a scene filter, list the wanted tokens that produced no clip in OUT/filter_missing.txt.

    A token is missing when its log was converted but no clip could have it as current frame (a gap, missing
    observed sensors, too close to the log's start), or, on a complete run, when no converted log holds it.
    """
    if wanted is None:
        return
    requested, emitted = set(), set()
    for rec in records:
        if rec and "filter" in rec:
            requested.update(rec["filter"]["requested"])
            emitted.update(rec["filter"]["emitted"])
    missing = sorted((set(wanted) if complete else requested) - emitted)
    write_bytes_atomic(out / "filter_missing.txt", "".join(f"{t}\n" for t in missing).encode())
    summary.filter_line = (f"scene filter: {len(emitted)} of {len(wanted) if complete else len(requested)} wanted "
                           f"tokens produced a clip; the other {len(missing)} are listed in "
                           f"{out / 'filter_missing.txt'}")


def _what_overwrite_deletes(out: Path, work: Path) -> str:
    m = _load_json(out / MANIFEST_NAME) or {}
    t = m.get("totals") if isinstance(m, dict) else None
    n_done = len(list((work / "done").glob("*.json"))) if (work / "done").is_dir() else 0
    parts = []
    if isinstance(t, dict):
        parts.append(f"its {t.get('clips', '?')} clips in {t.get('shards', '?')} shards "
                     f"({t.get('bytes', 0) / 2 ** 20:.1f} MiB: {out / 'shards'}, {out / MANIFEST_NAME}, "
                     f"{out / INDEX_NAME})")
    parts.append(f"the {n_done} finished scenes it could resume from ({work})")
    return "; ".join(parts)


def _claim_folder(out: Path, work: Path, header: dict, partition, overwrite: bool, echo=print):
    """One output folder holds one job: packing deletes shards it did not write, so two partitions (or two
    sources) sharing a folder would destroy each other's output. Refuse that up front, saying what
    ``--overwrite`` would delete; with ``--overwrite``, say it before deleting anything."""
    mine = {"source": header["source"], "split": header["split"], "partition": partition}
    path = work / "job.json"
    theirs = _load_json(path)
    if theirs is not None and theirs != mine:
        part = f"partition {theirs.get('partition')}" if theirs.get("partition") else "all scenes (no partition)"
        what = f"{theirs.get('source')}/{theirs.get('split')}, {part}"
        if not overwrite:
            raise GwdataError(f"this folder already holds a conversion of {what}; give each job (each --partition) "
                              f"its own --out. --overwrite would delete {_what_overwrite_deletes(out, work)}", out)
        echo(f"--overwrite: {out} holds a conversion of {what}; replacing {_what_overwrite_deletes(out, work)}")
    work.mkdir(parents=True, exist_ok=True)
    write_json_atomic(path, mine)


def _run_jobs(jobs, workers, progress, summary, done):
    from tqdm import tqdm

    workers = max(1, int(workers or os.cpu_count() or 1))
    bar = tqdm(total=len(jobs), unit="scene", disable=not progress, dynamic_ncols=True)
    t0 = time.monotonic()

    clips = [sum(r["clips"] for r in done.values() if r)]  # a running total: no pass over every scene per update

    def account(rec):
        if rec["status"] in ("done", "skipped", "empty"):
            old = done.get(rec["scene"])
            clips[0] += rec["clips"] - (old["clips"] if old else 0)
            done[rec["scene"]] = rec
            summary.converted += rec["status"] == "done"
            summary.frames += rec.get("frames", 0)
        bar.update(1)
        rate = summary.frames / max(time.monotonic() - t0, 1e-9)
        bar.set_postfix(clips=clips[0], frames_s=f"{rate:.1f}")

    pool = None
    try:
        with one_blas_thread():
            if workers == 1 or len(jobs) <= 1:
                for job in jobs:
                    account(convert_scene(job))
            else:  # forked inside the limit: the workers inherit it
                ctx = mp.get_context("fork")
                pool = ctx.Pool(min(workers, len(jobs)), initializer=_worker_init)
                for rec in pool.imap_unordered(convert_scene, jobs, chunksize=1):
                    account(rec)
                pool.close()
                pool.join()
                pool = None
    finally:
        if pool is not None:  # Ctrl-C or an error in the parent: stop the workers now, leave none behind
            pool.terminate()
            pool.join()
        bar.close()


def _publish(work: Path, out: Path, part: dict, where):
    """Make ``out/<part's path>`` the part's bytes: a hard link (no second copy on disk), else a copy.

    A shard that already is that file (or, without hard links, has its size and sha256) is left alone, so a
    rerun rewrites only the shards whose content changed.
    """
    src = Path(inside(work, part["part"], where, "done record's part", within=[work / "parts"]))
    dst = Path(inside(out, part["path"], where, "done record's shard path", within=[out / "shards"]))
    dst.parent.mkdir(parents=True, exist_ok=True)
    if dst.exists():
        try:
            if os.path.samefile(src, dst):
                return
        except OSError:
            pass
    tmp = temp_path(dst)
    _clear(tmp)
    try:
        os.link(src, tmp)
    except OSError:  # no hard links here (some network file systems): compare, then copy
        if dst.exists() and dst.stat().st_size == part["bytes"] and file_sha256(dst) == part["sha256"]:
            return
        with open(src, "rb") as fsrc, atomic_open(dst, "wb") as fdst:
            shutil.copyfileobj(fsrc, fdst, 1 << 22)
        return
    os.replace(tmp, dst)


def _packed_manifest(out: Path, digest: str):
    """The folder's manifest if it was packed from exactly these done records and its files are all there."""
    m = _load_json(out / MANIFEST_NAME)
    if not m or m.get("packed_from") != digest:
        return None
    for s in m.get("shards", []):
        p = out / s["path"]
        if not p.exists() or p.stat().st_size != s["bytes"]:
            return None
    return m if (out / m["index"]["path"]).exists() else None


def _pack(out, work, tasks, done, header, part_spec, failed_scenes, prefix, limits, summary):
    manifest_header = {k: header[k] for k in ("source", "split", "converter", "options", "options_hash")}
    records = [(t, done.get(t.scene)) for t in tasks]
    # packing is a pure function of these inputs: a rerun that changed none of them keeps the folder as it is
    inputs = {"header": manifest_header, "prefix": prefix, "limits": list(limits), "layout": LAYOUT,
              "partition": list(part_spec) if part_spec else None, "failed": sorted(failed_scenes),
              "scenes": [[t.scene, (r or {}).get("status"), [p["sha256"] for p in (r or {}).get("parts", [])],
                          ((r or {}).get("index") or {}).get("sha256"), (r or {}).get("clip_skips"),
                          Counter(x["kind"] for x in (r or {}).get("frame_records", []))] for t, r in records]}
    digest = hashlib.sha256(canonical_json(inputs)).hexdigest()[:16]
    existing = _packed_manifest(out, digest)
    if existing is not None:
        _remove_stale_shards(out, existing)  # a run killed right after writing its manifest left them
        summary.manifest = existing
        summary.clips = existing["totals"]["clips"]
        return
    _clear(out / MANIFEST_NAME)  # an incomplete folder must not look complete
    if not any(r and r["status"] == "done" for _, r in records) and tasks:
        return  # every scene failed or was skipped: no dataset, the summary says why
    skips, formats, frame_kinds = Counter(), FormatSummary(), Counter()
    index = IndexWriter(out / INDEX_NAME)
    scenes = 0
    try:
        for t, rec in records:
            if rec is None:
                continue
            skips.update(rec.get("clip_skips", {}))
            frame_kinds.update(x["kind"] for x in rec.get("frame_records", []))
            if rec["status"] != "done":
                continue
            where = work / "done" / f"{_scene_file(t.scene)}.json"
            for part in rec["parts"]:
                _publish(work, out, part, where)
            index_file = inside(work, rec["index"]["part"], where, "done record's index", within=[work / "parts"])
            index.add_table(pq.read_table(index_file))
            formats.merge(rec["clip_format"])
            scenes += 1
    except BaseException:
        index.abort()
        raise
    extra = {"scenes": {"total": len(tasks), "failed": len(failed_scenes), "skipped": summary.skipped},
             "clip_skips": dict(sorted(skips.items())), "packed_from": digest,
             "frame_records": {"frame": frame_kinds.get("frame", 0), "warning": frame_kinds.get("warning", 0)}}
    if failed_scenes:
        extra["failed_scenes"] = sorted(failed_scenes)
    if part_spec:
        extra["partition"] = f"{part_spec[0]}/{part_spec[1]}"
    shards = ({"path": p["path"], "clips": p["clips"], "bytes": p["bytes"], "sha256": p["sha256"]}
              for _, r in records if r and r["status"] == "done" for p in r["parts"])
    manifest = write_manifest(out, manifest_header, shards, index.close(), formats.result(), scenes, extra)
    _remove_stale_shards(out, manifest)
    summary.manifest = manifest
    summary.clips = manifest["totals"]["clips"]


def _remove_stale_shards(out: Path, manifest: dict):
    keep = {s["path"] for s in manifest["shards"]}
    if (out / "shards").is_dir():
        for p in (out / "shards").glob("*.tar"):
            if f"shards/{p.name}" not in keep:
                p.unlink()


def _root_relative(root):
    """A function mapping a path under ``root`` (absolute, or relative to the working directory as a source built
    it from a relative --root) to its path relative to ``root``; other paths are kept. Applied to messages too:
    every source's failures.jsonl names files the same way, whatever the source joined them with."""
    base = os.path.abspath(root)
    prefixes = sorted({base + os.sep} | ({os.path.normpath(str(root)) + os.sep}
                                          if not os.path.isabs(str(root)) and os.path.normpath(str(root)) != "."
                                          else set()), key=len, reverse=True)
    pattern = re.compile(r"(?<![\w./-])(?:" + "|".join(re.escape(x) for x in prefixes) + ")")

    def rel(text):
        return text if not isinstance(text, str) else pattern.sub("", text)
    return rel


def _write_failures(out, work, tasks, done, root):
    rel = _root_relative(root)
    lines = []
    for t in tasks:
        rec = done.get(t.scene)
        name = _scene_file(t.scene)
        if rec is None:
            err = _load_json(work / "failed" / f"{name}.json") or {"scene": t.scene, "stage": "?",
                                                                    "error": "not converted", "traceback": ""}
            lines.append({"scene": t.scene, "kind": "error", "stage": err.get("stage"),
                          "error": rel(err.get("error")), "traceback": err.get("traceback", "")})
            continue
        if rec["status"] == "skipped":
            lines.append({"scene": t.scene, "kind": "skip", "stage": rec.get("stage", "assemble"),
                          "error": rel(rec.get("reason", "")), "traceback": ""})
        for r in rec.get("frame_records", []):
            r = {**r, "file": rel(r.get("file")), "reason": rel(r["reason"])}
            where = f"{r['file']}: " if r.get("file") else ""
            lines.append({**r, "stage": "assemble", "error": f"{where}{r['reason']}", "traceback": ""})
    write_bytes_atomic(out / "failures.jsonl",
                       "".join(json.dumps(x, sort_keys=True) + "\n" for x in lines).encode())

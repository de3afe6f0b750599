"""The conversion runner behind `gwdata convert SOURCE`: parallel, resumable, failure-isolating.

Output folder::

    manifest.json, index.parquet, shards/       the converted dataset (written last, in scene order)
    failures.jsonl                              one line per failed or skipped scene of the latest run
    .gwdata/parts/<scene>.tar                   one finished scene's clips (kept so reruns can re-pack)
    .gwdata/done/<scene>.json                   done record: clips, part sha256, converter version, options hash
    .gwdata/failed/<scene>.json                 the scene's last error (scene, stage, error, traceback)

Every file is written atomically, parts and shards are deterministic, and packing is a pure function of the
done records, so a run killed at any moment and rerun yields byte-identical shards and manifest.
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import multiprocessing as mp
import os
import signal
import time
import traceback
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

from . import clip as clipfmt
from .assembly import ClipOptions, StreamAssembler, options_hash
from .atomic import canonical_json, remove_stale_temps, write_bytes_atomic, write_json_atomic
from .errors import GwdataError, SkipScene
from .manifest import MANIFEST_NAME, DatasetWriter
from .shards import RangeReader, TarClipWriter, file_sha256, read_tar_members
from .sources import get_source

WORK = ".gwdata"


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


def _die_with_parent():
    """Workers must not outlive a killed parent (they would keep writing parts behind a rerun)."""
    try:
        ctypes.CDLL("libc.so.6").prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()[0] if str(e).strip() else ""
    return f"{type(e).__name__}: {msg}" if not isinstance(e, GwdataError) else msg


def convert_scene(job: dict) -> dict:
    """Worker: convert one scene into a part file and a done record. Never raises; returns the record."""
    task, work = job["task"], Path(job["work"])
    name = _scene_file(task.scene)
    cls = get_source(job["source"])
    opts: ClipOptions = job["clip_options"]
    stage = "load"
    part = work / "parts" / f"{name}.tar"
    writer = None
    try:
        scene = cls.load_scene(task, job["source_options"])
        stage = "assemble"
        header = dict(job["header"], split=scene.split or job["header"]["split"], time_source=scene.time_source)
        writer = TarClipWriter(part)
        skips, examples, frames, fut_missing = Counter(), {}, 0, 0
        requested, emitted = set(), set()
        for camera in sorted(scene.streams):
            asm = StreamAssembler(cls, scene.scene, camera, scene.streams[camera], opts, header)
            for members in asm.clips(scene.want_tokens):
                writer.add_clip(json.loads(members["meta.json"])["key"], members)
            skips.update(asm.skipped)
            for k, v in asm.examples.items():
                examples.setdefault(k, v)
            frames += asm.frames_processed
            fut_missing += asm.future_unavailable
            requested |= asm.requested
            emitted |= asm.emitted
        stage = "write"
        if writer.clips == 0:
            writer.abort()
            writer = None
            # no clip and no skip reason: e.g. a scene filter selects nothing here; not a failure or a skip
            status = "skipped" if examples else "empty"
            part_info = dict(status=status, clips=0, part=None, sha256=None,
                             reason="; ".join(examples.values()) or "no clip selected")
        else:
            n = writer.clips
            digest = writer.close()
            writer = None
            part_info = dict(status="done", clips=n, part=f"parts/{name}.tar", sha256=digest)
        if scene.want_tokens is not None:
            part_info["filter"] = {"requested": sorted(requested), "emitted": sorted(emitted)}
        return _finish_scene(work, name, job, task, part_info, skips=skips, examples=examples, frames=frames,
                             future_unavailable=fut_missing, notes=scene.notes)
    except SkipScene as e:
        if writer is not None:
            writer.abort()
        return _finish_scene(work, name, job, task, dict(status="skipped", clips=0, part=None, sha256=None,
                                                         reason=_one_line(e), stage=stage))
    except Exception as e:  # one scene's failure must not stop the others
        if writer is not None:
            writer.abort()
        record = {"scene": task.scene, "status": "error", "stage": stage, "error": _one_line(e),
                  "traceback": traceback.format_exc()}
        write_json_atomic(work / "failed" / f"{name}.json", record)
        return record


def _finish_scene(work, name, job, task, part_info, skips=(), examples=None, frames=0, future_unavailable=0,
                  notes=()):
    """Write a scene's done record (and clear its failure record); returns the record."""
    record = {"scene": task.scene, "converter_version": job["header"]["converter"]["version"],
              "options_hash": job["header"]["options_hash"], "clip_skips": dict(sorted(Counter(skips).items())),
              "skip_examples": dict(sorted((examples or {}).items())), "frames": frames,
              "future_unavailable": future_unavailable, "notes": list(notes), **part_info}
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


def _done_ok(work: Path, scene: str, header: dict):
    """The scene's done record when it matches this job's options and its part file is intact, else None."""
    rec = _load_json(work / "done" / f"{_scene_file(scene)}.json")
    if rec is None or rec.get("options_hash") != header["options_hash"] or \
            rec.get("converter_version") != header["converter"]["version"]:
        return None
    if rec["status"] == "done":
        p = work / rec["part"]
        if not p.exists() or file_sha256(p) != rec["sha256"]:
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


def convert(source_name: str, root, out, clip_options: ClipOptions, source_options: dict, workers=None,
            overwrite=False, retry_failed=False, partition=None, limit_scenes=None, max_shard_clips=1000,
            max_shard_bytes=1 << 30, progress=True, echo=print) -> Summary:
    """Convert a raw dataset into a dataset folder; see the module docstring for the layout."""
    t_start = time.monotonic()
    out = Path(out)
    cls = get_source(source_name)
    src = cls(root, source_options)
    for line in src.startup_notes():
        echo(line)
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
    work = out / WORK
    for sub in ("parts", "done", "failed"):
        (work / sub).mkdir(parents=True, exist_ok=True)
    _claim_folder(work, header, partition if part_spec else None, overwrite)
    remove_stale_temps(out)
    if overwrite:
        for sub in ("parts", "done", "failed"):
            for p in (work / sub).iterdir():
                p.unlink()
    done = {t.scene: _done_ok(work, t.scene, header) for t in tasks}
    stale = [t.scene for t in tasks
             if done[t.scene] is None and (work / "done" / f"{_scene_file(t.scene)}.json").exists()]
    if retry_failed and stale:
        raise GwdataError(f"{len(stale)} finished scenes were converted with other options or another converter "
                          f"version (e.g. {stale[0]}); --retry-failed only retries failed scenes: drop it to "
                          "reconvert them", out)
    if stale:
        echo(f"options or converter version changed: reconverting {len(stale)} finished scene(s)")
    if retry_failed:
        pending = [t for t in tasks if (work / "failed" / f"{_scene_file(t.scene)}.json").exists()]
    else:
        pending = [t for t in tasks if done[t.scene] is None]
    pending_names = {t.scene for t in pending}
    summary = Summary(scenes=len(tasks),
                      reused=sum(1 for t in tasks if done[t.scene] is not None and t.scene not in pending_names))
    jobs = [{"task": t, "work": str(work), "source": cls.info.name, "source_options": source_options,
             "clip_options": clip_options, "header": header} for t in pending]
    _run_jobs(jobs, workers, progress, summary, done)

    # Pack every finished scene, in scene order, into the final shards.
    failed_scenes = [t.scene for t in tasks if done.get(t.scene) is None]
    summary.failed = len(failed_scenes)
    summary.skipped = sum(1 for t in tasks if (done.get(t.scene) or {}).get("status") == "skipped")
    _write_failures(out, work, tasks, done)  # first: it must exist even when packing finds no clip at all
    _pack(out, work, tasks, done, header, part_spec, failed_scenes, max_shard_clips, max_shard_bytes, summary)
    for t in tasks:
        rec = done.get(t.scene)
        if rec:
            summary.clip_skips.update(rec.get("clip_skips", {}))
            for reason, example in rec.get("skip_examples", {}).items():
                summary.skip_examples.setdefault(reason, example)
            summary.future_unavailable += rec.get("future_unavailable", 0)
            if rec["status"] == "skipped":
                summary.scene_skips.append(f"{t.scene}: {rec.get('reason', '')}")
        else:
            err = _load_json(work / "failed" / f"{_scene_file(t.scene)}.json") or {}
            summary.errors.append(f"{t.scene} [{err.get('stage', '?')}]: {err.get('error', 'not converted')}")
    _report_filter(out, src.wanted_tokens(), [done.get(t.scene) for t in tasks], summary,
                   complete=not (part_spec or limit_scenes))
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


def _claim_folder(work: Path, header: dict, partition, overwrite: bool):
    """One output folder holds one job: packing deletes shards it did not write, so two partitions (or two
    sources) sharing a folder would destroy each other's output. Refuse that up front."""
    mine = {"source": header["source"], "split": header["split"], "partition": partition}
    path = work / "job.json"
    theirs = _load_json(path)
    if theirs is not None and theirs != mine and not overwrite:
        part = f"partition {theirs['partition']}" if theirs["partition"] else "all scenes (no partition)"
        raise GwdataError(f"this folder already holds a conversion of {theirs['source']}/{theirs['split']}, "
                          f"{part}; give each job (each --partition) its own --out, or pass --overwrite",
                          work.parent)
    write_json_atomic(path, mine)


def _run_jobs(jobs, workers, progress, summary, done):
    from tqdm import tqdm

    workers = max(1, int(workers or os.cpu_count() or 1))
    bar = tqdm(total=len(jobs), unit="scene", disable=not progress, dynamic_ncols=True)
    t0 = time.monotonic()

    def account(rec):
        if rec["status"] in ("done", "skipped", "empty"):
            done[rec["scene"]] = rec
            summary.converted += rec["status"] == "done"
            summary.frames += rec.get("frames", 0)
        bar.update(1)
        rate = summary.frames / max(time.monotonic() - t0, 1e-9)
        bar.set_postfix(clips=sum(r["clips"] for r in done.values() if r), frames_s=f"{rate:.1f}")

    try:
        if workers == 1 or len(jobs) <= 1:
            for job in jobs:
                account(convert_scene(job))
        else:
            ctx = mp.get_context("fork")
            with ctx.Pool(min(workers, len(jobs)), initializer=_die_with_parent) as pool:
                for rec in pool.imap_unordered(convert_scene, jobs, chunksize=1):
                    account(rec)
    finally:
        bar.close()


def _iter_part_clips(path: Path):
    """Clips of a part tar, in stored order, as (key, {member name: bytes})."""
    reader = RangeReader()
    current, members = None, {}
    for name, offset, size in read_tar_members(path):
        key, member = name.split(".", 1)
        if key != current and current is not None:
            yield current, members
            members = {}
        current = key
        members[member] = reader.read(str(path), offset, size)
    if current is not None:
        yield current, members
    reader.close()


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


def _pack(out, work, tasks, done, header, part_spec, failed_scenes, max_clips, max_bytes, summary):
    prefix = f"{header['source']}-{header['split']}"
    if part_spec:
        prefix += f"-p{part_spec[0]}of{part_spec[1]}"
    manifest_header = {k: header[k] for k in ("source", "split", "converter", "options", "options_hash")}
    # packing is a pure function of these inputs: a rerun that changed none of them keeps the shards as they are
    inputs = {"header": manifest_header, "prefix": prefix, "limits": [max_clips, max_bytes],
              "partition": list(part_spec) if part_spec else None, "failed": sorted(failed_scenes),
              "scenes": [[t.scene, (done.get(t.scene) or {}).get("status"), (done.get(t.scene) or {}).get("sha256"),
                          (done.get(t.scene) or {}).get("clip_skips")] for t in tasks]}
    digest = hashlib.sha256(canonical_json(inputs)).hexdigest()[:16]
    existing = _packed_manifest(out, digest)
    if existing is not None:
        _remove_stale_shards(out, existing)  # a run killed right after writing its manifest left them
        summary.manifest = existing
        summary.clips = existing["totals"]["clips"]
        return
    _clear(out / MANIFEST_NAME)  # an incomplete folder must not look complete
    writer = DatasetWriter(out, manifest_header, prefix=clipfmt.sanitize_key(prefix), max_clips=max_clips,
                           max_bytes=max_bytes)
    skips = Counter()
    for t in tasks:
        rec = done.get(t.scene)
        if rec is None:
            continue
        skips.update(rec.get("clip_skips", {}))
        if rec["status"] == "done":
            for _key, members in _iter_part_clips(work / rec["part"]):
                writer.add_encoded(members)
    extra = {"scenes": {"total": len(tasks), "failed": len(failed_scenes), "skipped": summary.skipped},
             "clip_skips": dict(sorted(skips.items())), "packed_from": digest}
    if failed_scenes:
        extra["failed_scenes"] = sorted(failed_scenes)
    if part_spec:
        extra["partition"] = f"{part_spec[0]}/{part_spec[1]}"
    if writer.clips == 0 and tasks:  # every scene failed or was skipped: no dataset, the summary says why
        writer.abort()
        return
    manifest = writer.close(extra)
    _remove_stale_shards(out, manifest)
    summary.manifest = manifest
    summary.clips = manifest["totals"]["clips"]


def _remove_stale_shards(out: Path, manifest: dict):
    keep = {s["path"] for s in manifest["shards"]}
    for p in (out / "shards").glob("*.tar"):
        if f"shards/{p.name}" not in keep:
            p.unlink()


def _write_failures(out, work, tasks, done):
    lines = []
    for t in tasks:
        rec = done.get(t.scene)
        name = _scene_file(t.scene)
        if rec is None:
            err = _load_json(work / "failed" / f"{name}.json") or {"scene": t.scene, "stage": "?",
                                                                    "error": "not converted", "traceback": ""}
            lines.append({"scene": t.scene, "kind": "error", "stage": err.get("stage"), "error": err.get("error"),
                          "traceback": err.get("traceback", "")})
        elif rec["status"] == "skipped":
            lines.append({"scene": t.scene, "kind": "skip", "stage": rec.get("stage", "assemble"),
                          "error": rec.get("reason", ""), "traceback": ""})
    write_bytes_atomic(out / "failures.jsonl",
                       "".join(json.dumps(x, sort_keys=True) + "\n" for x in lines).encode())

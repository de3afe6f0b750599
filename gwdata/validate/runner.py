"""``gwdata validate``: find the datasets behind PATH, hash their shards, check their clips in parallel, merge
the bounded results and decide pass / warn / fail per check, source and run.

PATH is a dataset folder or its manifest.json, a mix manifest (``gwdata.mix/1``; each source is validated and
the sources must agree on the clip format), or a folder holding several of those (found up to 4 levels down).
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import GwdataError
from ..manifest import MANIFEST_NAME, load_index, load_manifest
from ..threads import one_blas_thread
from . import alignment, integrity
from .catalog import new_checks
from .findings import FAIL, PASS, SKIP, WARN, Check
from .scan import ChunkResult, scan_job
from .thresholds import thresholds_for

MIX_SCHEMA = "gwdata.mix/1"
SEARCH_DEPTH = 4


@dataclass
class Source:
    """One dataset to validate."""
    name: str
    manifest_path: str
    manifest: dict = None
    index: object = None
    depth_kind: str = "lidar"
    result: ChunkResult = None
    alignment: dict = field(default_factory=dict)   # "scene/camera" -> AlignmentEstimate
    align_records: dict = field(default_factory=dict)  # camera -> [StreamRecord] (fixed size per scene)
    pooled: dict = field(default_factory=dict)      # camera -> PooledEstimate
    checked: list = field(default_factory=list)     # clip indices checked
    hashed: list = field(default_factory=list)      # shard paths hashed
    error: str = None                               # the source could not be read at all
    seconds: float = 0.0


@dataclass
class Run:
    path: str
    name: str
    sources: list
    mix: dict = None          # {"path", "checks": {name: Check}} for a mix manifest
    options: dict = field(default_factory=dict)
    seconds: float = 0.0
    strict: bool = False

    def statuses(self) -> list:
        out = []
        for s in self.sources:
            if s.error:
                out.append(FAIL)
            elif s.result is not None:
                out.extend(c.status for c in s.result.checks.values())
        if self.mix:
            out.extend(c.status for c in self.mix["checks"].values())
        return out

    @property
    def status(self) -> str:
        st = self.statuses()
        if FAIL in st or (self.strict and WARN in st):
            return FAIL
        return WARN if WARN in st else PASS

    @property
    def exit_code(self) -> int:
        return 1 if self.status == FAIL else 0


# ------------------------------------------------------------------------------------------------ inputs


def _is_mix(p: Path) -> bool:
    if not p.is_file() or p.name == MANIFEST_NAME:
        return False
    try:
        with open(p, "rb") as f:
            head = f.read(1 << 20)
        return json.loads(head).get("schema_version") == MIX_SCHEMA
    except (OSError, ValueError, AttributeError):
        return False


def _source_name(m: dict, taken: set) -> str:
    base = f"{m['source']}-{m['split']}"
    name, k = base, 2
    while name in taken:
        name, k = f"{base}-{k}", k + 1
    taken.add(name)
    return name


def discover(path) -> tuple:
    """(run name, [manifest paths], mix path or None) of PATH; GwdataError when nothing readable is there."""
    p = Path(path)
    if not p.exists():
        raise GwdataError("does not exist", p)
    if p.is_file():
        if _is_mix(p):
            return p.name.split(".")[0], None, p
        if p.suffix == ".json":
            return None, [p], None
        raise GwdataError("is neither a manifest.json nor a mix manifest", p)
    if (p / MANIFEST_NAME).exists():
        return None, [p / MANIFEST_NAME], None
    found, mixes = [], []
    for root, dirs, files in os.walk(p, followlinks=True):  # the depth limit bounds link cycles
        depth = len(Path(root).relative_to(p).parts)
        dirs[:] = sorted(d for d in dirs if not d.startswith(".") and depth < SEARCH_DEPTH)
        if MANIFEST_NAME in files:
            found.append(Path(root) / MANIFEST_NAME)
            dirs[:] = []
        mixes.extend(Path(root) / f for f in sorted(files) if f.endswith(".mix.json") and _is_mix(Path(root) / f))
    if len(mixes) == 1 and not found:
        return mixes[0].name.split(".")[0], None, mixes[0]
    if not found:
        raise GwdataError("no manifest.json here or below (is this a converted dataset folder?)", p)
    return p.resolve().name, sorted(found), None


def _open(path, taken) -> Source:
    m = load_manifest(path)
    src = Source(name=_source_name(m, taken), manifest_path=m["_path"], manifest=m)
    src.index = load_index(m)
    fmt = m.get("clip_format") or {}
    kind = fmt.get("depth_kind")
    src.depth_kind = kind if kind in ("lidar", "dense") else "lidar"
    return src


# ------------------------------------------------------------------------------------------------ the run


def _chunks(src: Source, indices: np.ndarray, workers: int) -> list:
    """Runs of ``indices`` made of whole segments (a segment's frames are then decoded once, in one worker),
    about a quarter of a worker's share each so the pool stays busy."""
    if indices.size == 0:
        return []
    seg = np.asarray(src.index.column("segment").to_pylist(), dtype=object)[indices]
    starts = list(np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])) + [indices.size]
    target = 1 << 62 if workers <= 1 else max(8, int(np.ceil(indices.size / (4 * workers))))
    jobs, cur = [], []
    for a, b in zip(starts[:-1], starts[1:]):
        if cur and len(cur) + (b - a) > target:
            jobs.append(cur)
            cur = []
        cur = cur + indices[a:b].tolist()
    if cur:
        jobs.append(cur)
    return [{"manifest": src.manifest_path, "depth_kind": src.depth_kind, "indices": j} for j in jobs]


def _pool_map(jobs, workers):
    if workers <= 1 or len(jobs) <= 1:
        for j in jobs:
            yield scan_job(j)
        return
    ctx = mp.get_context("fork")
    with ctx.Pool(min(workers, len(jobs))) as pool:
        yield from pool.imap(scan_job, jobs, chunksize=1)


def validate_source(src: Source, clips=None, seed: int = 0, workers: int = 1, progress: bool = True):
    from tqdm import tqdm

    t0 = time.monotonic()
    th = thresholds_for(src.depth_kind)
    n = src.index.num_rows
    if clips is not None and clips < n:
        rng = np.random.default_rng(seed)
        indices = np.sort(rng.choice(n, size=int(clips), replace=False))
    else:
        indices = np.arange(n)
    src.checked = indices.tolist()
    shard_col = src.index.column("shard").to_pylist()
    if clips is not None and clips < n:
        wanted = {shard_col[i] for i in indices}
        src.hashed = [s["path"] for s in src.manifest["shards"] if s["path"] in wanted]
    else:
        src.hashed = [s["path"] for s in src.manifest["shards"]]
    result = ChunkResult(src.depth_kind, new_checks(th))
    total = sum(s["bytes"] for s in src.manifest["shards"] if s["path"] in set(src.hashed))
    with tqdm(total=total, unit="B", unit_scale=True, desc=f"{src.name}: hashing", disable=not progress,
              dynamic_ncols=True, leave=False) as bar:
        integrity.check_shards(src.manifest, src.index, src.hashed, result.checks, progress=bar.update)
    if clips is None or clips >= n:
        listed = {s["path"] for s in src.manifest["shards"]}
        for s in sorted(set(shard_col) - listed):
            result.checks["integrity.shards"].add(s, FAIL, reason=f"the index names shard {s}, the manifest "
                                                                  "does not list it")
    failed = src.manifest.get("failed_scenes") or []
    if failed:  # data that never became clips is data flagged unavailable
        result.checks["schema.availability"].add(
            "manifest", WARN, reason=f"{len(failed)} scene(s) failed to convert and hold no clips (e.g. "
                                     f"{failed[0]}; see failures.jsonl)")
    jobs = _chunks(src, indices, workers)
    # the last checked clip of each stream: once the ordered results pass it, its alignment is final and its
    # score grids can go (memory then grows with the streams in flight, not with the dataset)
    scene, camera = src.index.column("scene").to_pylist(), src.index.column("camera").to_pylist()
    last = {f"{scene[i]}/{camera[i]}": int(i) for i in indices}
    src.result = result
    with tqdm(total=int(indices.size), unit="clip", desc=f"{src.name}: checking", disable=not progress,
              dynamic_ncols=True, leave=False) as bar, one_blas_thread():
        for job, part in zip(jobs, _pool_map(jobs, workers)):  # imap keeps the job order
            result.merge(part)
            bar.update(len(job["indices"]))
            done = max(job["indices"])
            _alignment_verdicts(src, th, [k for k in result.align if last.get(k, -1) <= done])
    _alignment_verdicts(src, th, list(result.align))
    _pooled_verdicts(src, th)
    src.seconds = time.monotonic() - t0


def _alignment_verdicts(src: Source, th, streams):
    """Estimate and drop the score grids of ``streams`` (scene/camera keys whose clips are all merged); keep each
    one's fixed-size :class:`~gwdata.validate.alignment.StreamRecord` for the camera's pool."""
    for stream in sorted(streams):
        acc = src.result.align.pop(stream)
        est = alignment.estimate(acc, th)
        src.alignment[stream] = est
        rec = alignment.StreamRecord.of(stream, acc, est)
        src.align_records.setdefault(rec.camera, []).append(rec)


def _pooled_verdicts(src: Source, th):
    """Judge each camera's pooled time offset and edge score, then each scene: dense shift/zoom, and whether its
    own time offset disagrees with the pool (a warning naming the scene)."""
    chk = src.result.checks["geometry.alignment"]
    widths = {f[4][1] for f in src.result.formats}
    width = min(widths) if widths else 0
    for camera in sorted(src.align_records):
        records = src.align_records[camera]
        p = src.pooled[camera] = alignment.pool(records, th)
        st, fig, reason = alignment.pooled_verdict(p, th, width)
        if st == SKIP:
            chk.note(f"not judged at {width} px: images narrower than {th.align_min_width_px} px get the "
                     "estimates but no verdict (neither a warning nor a failure)")
        chk.add(f"{camera} (pooled over {p.scenes} scene{'s' if p.scenes != 1 else ''})", st, fig, reason)
        for rec in records:
            stream = f"{rec.scene}/{rec.camera}"
            est = src.alignment[stream]
            if st == SKIP:
                chk.add(stream, SKIP)
                continue
            sst, sfig, sreason = alignment.scene_verdict(est, th, width)
            why = alignment.disagreement(rec, est, p, th) if sst != FAIL else None
            if why:
                sst, sreason = WARN, f"{why} ({sreason})"
            chk.add(stream, sst, sfig, sreason)


def _mix_checks(mix_path: Path, sources: list) -> dict:
    from ..mix import MixError, check_formats, load_mix

    checks = {"mix.sources": Check("mix.sources", "integrity", "every source manifest the mix names exists with "
                                                                "its recorded sha256"),
              "mix.format": Check("mix.format", "schema", "the sources agree on the clip format (manifests and the "
                                                          "clips checked)")}
    mix = load_mix(mix_path)
    try:
        mix.verify_sources()
        checks["mix.sources"].add(str(mix_path), PASS)
    except MixError as e:
        checks["mix.sources"].add(str(mix_path), FAIL, reason=str(e))
    readable = [s for s in sources if s.manifest is not None]
    try:
        for note in check_formats([s.manifest for s in readable], [s.name for s in readable]):
            checks["mix.format"].note(note)
        checks["mix.format"].add("manifests", PASS)
    except MixError as e:
        checks["mix.format"].add("manifests", FAIL, reason=str(e))
    seen = {}
    for s in readable:
        if s.result is None:
            continue
        for f in s.result.formats:
            seen.setdefault(f[:5], []).append(s.name)
    if len(seen) > 1:
        listing = "; ".join(f"{', '.join(sorted(set(v)))}: schema {k[0]}, {k[1]}+{k[2]} frames at {k[3]} s, "
                            f"{k[4][1]}x{k[4][0]}" for k, v in sorted(seen.items(), key=lambda kv: str(kv[0])))
        checks["mix.format"].add("clips", FAIL, reason=f"checked clips disagree on the clip format: {listing}")
    elif seen:
        checks["mix.format"].add("clips", PASS)
    return {"path": str(mix_path), "checks": checks}


def validate(path, clips=None, seed: int = 0, workers=None, strict: bool = False, progress: bool = True) -> Run:
    """Validate PATH (see the module docstring). Raises GwdataError when PATH cannot be read at all."""
    t0 = time.monotonic()
    workers = max(1, int(workers or os.cpu_count() or 1))
    name, manifests, mix_path = discover(path)
    if mix_path is not None:
        from ..mix import load_mix
        mix = load_mix(mix_path)
        manifests = mix.source_paths()
    taken, sources = set(), []
    for mp_ in manifests:
        try:
            sources.append(_open(mp_, taken))
        except GwdataError as e:
            if len(manifests) == 1 and mix_path is None:
                raise
            sources.append(Source(name=Path(mp_).parent.name, manifest_path=str(mp_), error=str(e)))
    if all(s.error for s in sources) and mix_path is None:
        raise GwdataError("no dataset here can be read: " + "; ".join(s.error for s in sources), path)
    if name is None:
        name = sources[0].name.split("-")[0] if len(sources) == 1 else Path(path).resolve().name
    for s in sources:
        if s.error is None:
            validate_source(s, clips=clips, seed=seed, workers=workers, progress=progress)
    run = Run(path=str(path), name=name, sources=sources, strict=strict,
              options={"clips": clips, "seed": seed, "workers": workers, "strict": strict})
    if mix_path is not None:
        run.mix = _mix_checks(mix_path, sources)
    run.seconds = time.monotonic() - t0
    return run

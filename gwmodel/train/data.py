"""What a training run reads: ``--data`` resolved into one mix manifest served by :class:`gwdata.mix.MixDataset`.

``--data`` is a mix manifest (``gwdata mix``) or one dataset folder / ``manifest.json``. A dataset folder becomes a
one-source mix (ratio 1, the run's seed), so both go through the same exact, resumable loader.

Stage filters work on the per-clip index, never on decoded clips: the planning stages (``2-plan``, ``3``) keep
only clips whose trajectory is available, and ``--cameras`` keeps only clips of the named cameras. A source that
loses clips is replaced by a *subset dataset* in ``RUN/data/``: a manifest and index of the kept rows whose shard
paths point at the original shards (nothing is copied). The run's mix is then ``RUN/data/train.mix.json``, written
with the original ratio, seed and epoch rule. Everything written is a pure function of the inputs, so a resumed
run rebuilds the same bytes; if the data changed meanwhile, the loader's state (which carries the mix's sha256)
refuses it.
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gwdata.errors import GwdataError
from gwdata.manifest import (INDEX_NAME, MANIFEST_NAME, IndexWriter, load_index, load_manifest,
                             resolve_manifest_path, write_manifest)
from gwdata.mix import MIX_SCHEMA, load_mix, write_mix
from gwdata.shards import ShardInfo

PLANNING_STAGES = ("2-plan", "3")
TRAIN_MIX = "train.mix.json"

#: loss terms of each stage (gwmodel.losses), in the order the plan prints them
STAGE_TERMS = {"1": ("camera", "depth", "points"),
               "2-world": ("camera", "depth", "points", "wm"),
               "2-plan": ("traj", "score", "camera", "depth", "points"),
               "3": ("traj", "score", "wm", "camera", "depth", "points")}


@dataclass
class SourcePlan:
    """One source of the run: how many clips it has, how many the stage keeps, and why the rest went."""

    name: str
    manifest: Path
    clips: int
    kept: int
    dropped: dict = field(default_factory=dict)  # reason -> clips
    term_clips: dict = field(default_factory=dict)  # loss term -> kept clips that have its target


@dataclass
class TrainData:
    """The resolved training data.

    ``mix_path`` is what :class:`gwdata.mix.MixDataset` reads; ``kind`` is "mix" or "dataset" (what --data was);
    ``image_hw`` (H, W), ``n_obs``, ``n_fut`` come from the clip format every source shares.
    """

    given: Path
    kind: str
    mix_path: Path
    sources: list
    image_hw: tuple
    n_obs: int
    n_fut: int
    written: bool  # True when the run folder holds a derived mix

    @property
    def clips(self) -> int:
        return sum(s.kept for s in self.sources)

    def term_clips(self, term: str) -> int:
        return sum(s.term_clips.get(term, 0) for s in self.sources)


def _is_mix(path: Path) -> bool:
    if not path.is_file() or path.name == MANIFEST_NAME:
        return False
    try:
        with open(path, "rb") as f:
            head = f.read(1 << 16)
        return MIX_SCHEMA.encode() in head
    except OSError:
        return False


def _column(table, name):
    return table.column(name).to_pylist()


def _stage_keep(index, n_obs: int, stage: str, cameras) -> tuple:
    """(keep mask, {reason: dropped clips}, {term: clips with its target among the kept})."""
    n = index.num_rows
    keep = np.ones(n, bool)
    dropped = {}
    if cameras is not None:
        cam = np.array([c in cameras for c in _column(index, "camera")], bool)
        if (~cam).sum():
            dropped["other camera"] = int((~cam).sum())
        keep &= cam
    traj = np.array(_column(index, "trajectory_available"), bool)
    if stage in PLANNING_STAGES:
        lost = keep & ~traj
        if lost.sum():
            dropped["no trajectory"] = int(lost.sum())
        keep &= traj
    depth = np.array(_column(index, "depth_available"), bool).reshape(n, -1) if n else np.zeros((0, 1), bool)
    pose = np.array(_column(index, "pose_available"), bool).reshape(n, -1) if n else np.zeros((0, 1), bool)
    has = {"depth": depth[:, :n_obs].any(1), "points": depth[:, :n_obs].any(1),
           # relative poses exist from the second observed frame on
           "camera": pose[:, 1:n_obs].any(1) if n_obs > 1 else pose[:, :1].any(1),
           "wm": depth[:, n_obs:].any(1), "traj": traj, "score": traj}
    terms = {t: int((keep & has[t]).sum()) for t in STAGE_TERMS[stage]}
    return keep, dropped, terms


def _subset_manifest(manifest: dict, keep: np.ndarray, index, folder: Path) -> Path:
    """Write a dataset folder in ``folder`` holding only the kept index rows; shards stay where they are.

    The subset names its source under ``merged_from`` (the manifest field that lets shard paths lead into the
    folders of the manifests it was made from) and under ``subset_of`` with the clip counts.
    """
    import pyarrow as pa

    src_path = Path(manifest["_path"])
    folder.mkdir(parents=True, exist_ok=True)
    table = index.filter(pa.array(keep))
    used = Counter(table.column("shard").to_pylist())
    shards, relmap = [], {}
    for s in manifest["shards"]:
        if s["path"] in used:
            rel = Path(os.path.relpath(src_path.parent / s["path"], folder)).as_posix()
            relmap[s["path"]] = rel
            # the clips of the shard this subset serves (the shard file itself is the original, checksum and all)
            shards.append(ShardInfo(rel, used[s["path"]], s["bytes"], s["sha256"]))
    col = pa.array([relmap[x] for x in table.column("shard").to_pylist()], pa.string())
    table = table.set_column(table.schema.get_field_index("shard"), "shard", col)
    writer = IndexWriter(folder / INDEX_NAME)
    try:
        writer.add_table(table)
    except BaseException:
        writer.abort()
        raise
    scenes = len(writer.scenes)
    entry = writer.close()
    header = {k: manifest[k] for k in ("source", "split", "converter", "options", "options_hash", "ego_origin",
                                       "depth_kind", "heading") if k in manifest}
    src_rel = Path(os.path.relpath(src_path, folder)).as_posix()
    extra = {"merged_from": [src_rel],
             "subset_of": {"manifest": src_rel, "clips": int(len(keep)), "kept": int(table.num_rows)}}
    write_manifest(folder, header, shards, entry, dict(manifest["clip_format"]), scenes, extra)
    return folder / MANIFEST_NAME


def parse_cameras(value):
    """``--cameras``: None/'' -> None (every camera), else the comma-separated names (as `gwdata convert`)."""
    if value is None or not str(value).strip() or str(value).strip().lower() == "all":
        return None
    names = [n.strip() for n in str(value).split(",") if n.strip()]
    return list(dict.fromkeys(names)) or None


def resolve_data(data, stage: str, run_dir, cameras=None, seed: int = 0, write: bool = True) -> TrainData:
    """Resolve ``--data`` for ``stage`` (see the module docstring); ``write=False`` only plans (other ranks).

    Raises GwdataError (one line, naming the file) when the data cannot serve the stage: no such manifest, a
    source left without clips by the stage's filters, or clips without the same format.
    """
    given = Path(data)
    run_dir = Path(run_dir)
    if _is_mix(given):
        mix = load_mix(given)
        kind = "mix"
        paths = mix.verify_sources()
        ratio, mix_seed, epoch = mix.ratio, mix.seed, mix.doc.get("epoch", {})
    else:
        try:
            paths = [resolve_manifest_path(given)]
        except GwdataError:
            raise GwdataError("--data is neither a mix manifest (gwdata mix) nor a converted dataset folder",
                              given) from None
        mix, kind = None, "dataset"
        ratio, mix_seed, epoch = [1], int(seed), {"defined_by": "all_clips"}
    manifests = [load_manifest(p) for p in paths]
    fmt = manifests[0]["clip_format"]
    n_obs, n_fut = fmt.get("n_obs"), fmt.get("n_fut")
    if not isinstance(n_obs, int) or not isinstance(n_fut, int) or not isinstance(fmt.get("image_hw"), list):
        raise GwdataError("dataset has no single clip format (n_obs, n_fut, image_hw); reconvert it with "
                          "gwdata convert --size WxH", manifests[0]["_path"])
    plans, chosen, changed = [], [], False
    for m in manifests:
        index = load_index(m)
        keep, dropped, terms = _stage_keep(index, n_obs, stage, cameras)
        name = str(m["source"])
        plan = SourcePlan(name, Path(m["_path"]), index.num_rows, int(keep.sum()), dropped, terms)
        plans.append(plan)
        if plan.kept == 0:
            if cameras is not None and dropped.get("other camera") == index.num_rows:
                have = sorted(set(_column(index, "camera")))
                raise GwdataError(f"--cameras {','.join(cameras)} keeps no clip of {name} (its cameras: "
                                  f"{', '.join(have)})", m["_path"])
            raise GwdataError(f"stage {stage} trains the planner on clips with a trajectory, and none of {name}'s "
                              f"{index.num_rows} clips has one (use a dataset with future ego poses, e.g. "
                              "OpenScene navtrain)", m["_path"])
        if plan.kept < plan.clips:
            changed = True
            chosen.append(("subset", m, keep, index))
        else:
            chosen.append(("whole", m, None, None))
    if kind == "mix" and not changed:
        return TrainData(given, kind, given.absolute(), plans, tuple(fmt["image_hw"]), n_obs, n_fut, False)
    folder = run_dir / "data"
    out = folder / TRAIN_MIX
    if write:
        sources = []
        for k, (how, m, keep, index) in enumerate(chosen):
            if how == "subset":
                sources.append(_subset_manifest(m, keep, index, folder / f"{k}-{m['source']}"))
            else:
                sources.append(Path(m["_path"]))
        kw = {}
        if epoch.get("defined_by") == "clips" and not changed:
            kw["epoch_clips"] = int(epoch["clips"])
        elif str(epoch.get("defined_by", "")).startswith("source:"):
            kw["epoch_source"] = epoch["defined_by"].split(":", 1)[1]
        elif epoch.get("defined_by") == "clips":
            # a fixed epoch length over fewer clips keeps its proportion of the data
            kept, total = sum(p.kept for p in plans), sum(p.clips for p in plans)
            kw["epoch_clips"] = max(1, round(int(epoch["clips"]) * kept / total))
        write_mix(sources, ratio, out, seed=mix_seed, **kw)
    return TrainData(given, kind, out.absolute(), plans, tuple(fmt["image_hw"]), n_obs, n_fut, True)


def data_lines(data: TrainData, stage: str) -> list:
    """Plan lines: per source clips kept of clips (and why the rest went), then each active term's clip count."""
    lines = [f"data: {data.given} ({data.kind}, {len(data.sources)} source{'s' if len(data.sources) != 1 else ''},"
             f" {data.image_hw[1]}x{data.image_hw[0]}, {data.n_obs} observed + {data.n_fut} future frames)"]
    for s in data.sources:
        why = "; ".join(f"{n} {r}" for r, n in s.dropped.items())
        lines.append(f"  {s.name}: {s.kept} of {s.clips} clips remain" + (f" ({why} dropped)" if why else ""))
    total = data.clips
    parts = [f"{t} on {data.term_clips(t)}" for t in STAGE_TERMS[stage]]
    lines.append(f"loss terms: {', '.join(parts)} of {total} clips")
    masked = [t for t in STAGE_TERMS[stage] if data.term_clips(t) < total]
    if masked:
        lines.append(f"  masked where a clip lacks the target: {', '.join(masked)}")
    if data.written:
        lines.append(f"  the stage's clips are served through {data.mix_path}")
    return lines

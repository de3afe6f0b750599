"""Writing a mix manifest: resolving and checking the sources, :func:`build_mix` and :func:`write_mix`."""

from __future__ import annotations

import json
import os
from fractions import Fraction
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from ..atomic import write_json_atomic
from ..manifest import load_manifest, resolve_manifest_path
from ..shards import file_sha256
from .errors import MixError
from .manifest import MIX_SCHEMA, Mix, load_mix
from .ratio import build_period, integer_ratio, parse_ratio

#: clip-format fields every source of a mix must share.
FORMAT_KEYS = ("schema_version", "n_obs", "n_fut", "step_s", "image_hw")
#: clip-format fields that may differ between sources (reported in the plan).
SOFT_FORMAT_KEYS = ("depth_kind", "ego_origin")


def _resolve_source(path, split=None) -> Path:
    p = Path(path)
    if split and p.is_dir() and not (p / "manifest.json").exists() and (p / split / "manifest.json").exists():
        p = p / split
    return resolve_manifest_path(p)


def _size_text(hw) -> str:
    return f"{hw[1]}x{hw[0]}"


def check_formats(manifests, names) -> list:
    """Raise MixError naming every clip-format field the sources disagree on; return notes on soft fields."""
    fmts = [m.get("clip_format") or {} for m in manifests]
    problems = []
    for name, m, f in zip(names, manifests, fmts):
        bad = [k for k in FORMAT_KEYS if f.get(k) in (None, "mixed")]
        if "mixed" in f or bad:
            hint = "gwdata convert --size WxH" if "image_hw" in bad or "mixed" in f else "one setting"
            problems.append(f"{name} ({m.get('_path', '?')}) has no single clip format ({', '.join(bad) or 'mixed'}); "
                            f"reconvert it with {hint}")
    if problems:
        raise MixError("; ".join(problems))
    for k in FORMAT_KEYS:
        vals = [f[k] for f in fmts]
        if k == "step_s":
            same = all(abs(float(v) - float(vals[0])) < 1e-9 for v in vals)
        else:
            same = all(json.dumps(v) == json.dumps(vals[0]) for v in vals)
        if same:
            continue
        listing = ", ".join(f"{n} {json.dumps(v) if k != 'image_hw' else _size_text(v)}"
                            for n, v in zip(names, vals))
        msg = f"{k} differs{' (as WxH)' if k == 'image_hw' else ''}: {listing}"
        if k == "image_hw":
            # suggest the size most sources already have (ties: the first source's)
            keyed = [json.dumps(v) for v in vals]
            target = max(keyed, key=lambda v: (keyed.count(v), -keyed.index(v)))
            others = [n for n, v in zip(names, keyed) if v != target]
            msg += (f" (reconvert {', '.join(others)} with `gwdata convert --size "
                    f"{_size_text(json.loads(target))}` to match)")
        problems.append(msg)
    if problems:
        raise MixError("sources disagree on the clip format: " + "; ".join(problems))
    notes = []
    for k in SOFT_FORMAT_KEYS:
        vals = [f.get(k) for f in fmts]
        if len({json.dumps(v) for v in vals}) > 1:
            notes.append(f"{k} differs between sources ({', '.join(f'{n} {v}' for n, v in zip(names, vals))})")
    return notes


def _index_keys(m: dict):
    path = Path(m["_path"]).parent / m["index"]["path"]
    try:
        return pq.read_table(path, columns=["key"]).column("key")
    except (OSError, pa.ArrowInvalid, KeyError) as e:
        raise MixError(f"clip index cannot be read ({e})", path) from None


def check_distinct_clips(manifests, names) -> None:
    """Raise MixError when two sources hold clips with the same key (e.g. one dataset converted twice, or given
    as two partitions and their merge): the mix would weight those clips twice and repeat them within a pass."""
    keys = [_index_keys(m) for m in manifests]
    for j in range(1, len(keys)):
        for i in range(j):
            shared = pc.filter(keys[j], pc.is_in(keys[j], value_set=keys[i]))
            if len(shared):
                a, b = manifests[i]["_path"], manifests[j]["_path"]
                raise MixError(f"sources {names[i]} ({a}) and {names[j]} ({b}) share {len(shared)} clip keys "
                               f"(e.g. {shared[0].as_py()!r}): the same dataset converted twice? Give each "
                               f"dataset once")


def build_mix(manifests, ratio, out, seed: int = 0, epoch_clips=None, epoch_source=None, split=None) -> dict:
    """The mix manifest dict for ``manifests`` (dataset folders or manifest.json paths) mixed at ``ratio``.

    Args:
        manifests: source datasets, in the order of a positional ratio.
        ratio: ``"10:10:1:1"``, ``"openscene=10,..."`` or a list of numbers / Fractions.
        out: where the mix file will be written (source paths are stored relative to its folder).
        seed: permutation seed (non-negative integer).
        epoch_clips: epoch length in clips; or ``epoch_source``: one epoch = one pass over that source;
            neither: the total clips of all sources.
        split: required split of every source (a folder given as source may hold ``<split>/manifest.json``).
    """
    if epoch_clips is not None and epoch_source is not None:  # the one check (gwdata mix relies on it)
        raise MixError("give --epoch-clips or --epoch-source, not both")
    if not manifests:
        raise MixError("no source manifests given")
    seed = int(seed)
    if not 0 <= seed < 1 << 63:
        raise MixError("--seed must be between 0 and 2**63-1")
    out = Path(out).absolute()
    paths = [_resolve_source(p, split).absolute() for p in manifests]
    seen = {}
    for p in paths:
        rp = p.resolve()
        if rp in seen:
            raise MixError(f"manifest given twice ({seen[rp]} and {p})")
        seen[rp] = p
    loaded = [load_manifest(p) for p in paths]
    names = [str(m["source"]) for m in loaded]
    splits = [str(m["split"]) for m in loaded]
    if split is not None:
        wrong = [f"{n} ({p}) is {s}" for n, p, s in zip(names, paths, splits) if s != split]
        if wrong:
            raise MixError(f"not split {split!r}: " + "; ".join(wrong))
    split_note = None
    if split is None and len(set(splits)) > 1:
        # datasets name their splits differently (OpenScene trainval/mini, nuScenes train/mini_train, PD train,
        # RealDriveSim batches), so differing names are reported, not refused; --split enforces one name
        split_note = "splits differ between sources (" + ", ".join(f"{n} {s}" for n, s in zip(names, splits)) + \
            "); pass --split to require one"
    clips = []
    for m, p in zip(loaded, paths):
        n = int(m["index"]["rows"])
        if n <= 0:
            raise MixError("dataset has no clips", p)
        clips.append(n)
    check_distinct_clips(loaded, names)  # before the format check: a twice-converted dataset may differ in size
    notes = check_formats(loaded, names)
    if split_note:
        notes.append(split_note)
    fracs = parse_ratio(ratio, names) if isinstance(ratio, str) else [Fraction(r) for r in ratio]
    if len(fracs) != len(names):
        raise MixError(f"{len(fracs)} ratio parts for {len(names)} sources")
    ints, exact = integer_ratio(fracs)  # refuses parts <= 0 (parse_ratio already did for text)
    R = sum(ints)
    labels = build_period(ints)
    if epoch_source is not None:
        key = str(epoch_source).casefold()
        hits = [i for i, n in enumerate(names) if n.casefold() == key]
        if len(hits) != 1:
            raise MixError(f"--epoch-source {epoch_source!r} " + ("matches several sources" if hits else
                           f"is not a source here (sources: {', '.join(names)})"))
        s = hits[0]
        # the shortest epoch holding every clip of s once: the position after the L_s-th occurrence of s
        m, i = divmod(clips[s] - 1, ints[s])
        N = m * R + int(np.flatnonzero(labels == s)[i]) + 1
        defined_by = f"source:{names[s]}"
    elif epoch_clips is not None:
        N = int(epoch_clips)
        if N <= 0:
            raise MixError("--epoch-clips must be positive")
        defined_by = "clips"
    else:
        N = sum(clips)
        defined_by = "all_clips"
    total = sum(fracs)
    base = out.parent
    fmt0 = dict(loaded[0]["clip_format"])
    clip_format = {k: fmt0.get(k) for k in FORMAT_KEYS}
    for k in SOFT_FORMAT_KEYS:
        vals = {json.dumps(m["clip_format"].get(k)) for m in loaded}
        clip_format[k] = json.loads(vals.pop()) if len(vals) == 1 else "mixed"
    doc = {
        "schema_version": MIX_SCHEMA,
        "sources": [{"name": n, "manifest": Path(os.path.relpath(p, base)).as_posix(), "sha256": file_sha256(p),
                     "clips": c, "split": sp, "depth_kind": m["clip_format"].get("depth_kind"),
                     "ego_origin": m["clip_format"].get("ego_origin")}
                    for n, p, c, sp, m in zip(names, paths, clips, splits, loaded)],
        "ratio": ints,
        "period": R,
        "weights": [r / R for r in ints],
        "weights_exact": [str(Fraction(r, R)) for r in ints],
        "requested_weights": [str(f / total) for f in fracs],
        "ratio_exact": exact,
        "seed": seed,
        "epoch": {"clips": N, "defined_by": defined_by},
        "clip_format": clip_format,
        "split": splits[0] if len(set(splits)) == 1 else "mixed",
    }
    if notes:
        doc["format_notes"] = notes
    mix = Mix(doc)
    doc["epoch"]["per_source"] = mix.per_epoch
    doc["epoch"]["passes"] = [round(c / L, 6) for c, L in zip(mix.per_epoch, clips)]
    return doc


def write_mix(manifests, ratio, out, **kwargs) -> "Mix":
    """Build the mix manifest (see :func:`build_mix`), write it atomically to ``out``, return the loaded Mix."""
    doc = build_mix(manifests, ratio, out, **kwargs)
    write_json_atomic(out, doc)
    return load_mix(out)

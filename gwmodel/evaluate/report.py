"""metrics.json and metrics.md of ``gwdata evaluate``: one table per metric group and source, model beside the
baselines."""

from __future__ import annotations

import json
import math

from gwdata.atomic import write_bytes_atomic

from .depth import ALIGNMENTS
from .planning import HORIZONS_S, PDM_KEYS

FORMAT = "gwmodel.evaluate/1"
LABELS = {"model": "model", "scene_blind_rows": "scene-blind row median (reference)",
          "static_camera": "static camera (reference)", "constant_velocity": "constant velocity (baseline)",
          "expert": "expert log (reference)"}
ALIGN_LABELS = {"scale": "scale", "scale_shift": "scale & shift", "metric": "metric"}


def _clean(x):
    """JSON-safe: NaN/inf -> None, numpy scalars -> Python numbers."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if hasattr(x, "item") and not isinstance(x, (str, bytes)):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def write_json(path, doc: dict) -> None:
    write_bytes_atomic(path, (json.dumps(_clean(doc), indent=2, sort_keys=False) + "\n").encode())


def _f(v, digits=3, pct=False):
    if v is None:
        return "–"
    return f"{100 * v:.1f}" if pct else f"{v:.{digits}f}"


def _table(head, rows) -> list:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines + [""]


def _order(methods):
    return sorted(methods, key=lambda m: (m != "model", m))


def source_tables(name: str, res: dict, clips: int, map_clips=None) -> list:
    """Markdown lines for one source (or all sources together); ``map_clips``: how many carry a map."""
    out = [f"## {name} ({clips} clips)", ""]
    vd = res.get("video_depth", {})
    if vd:
        out += ["Video depth (frames the model saw; per-clip alignment; Abs Rel lower is better, δ < 1.25 in %):",
                ""]
        head = ["method"] + [f"{h} ({ALIGN_LABELS[a]})" for a in ALIGNMENTS for h in ("Abs Rel", "δ<1.25")] + \
            ["pixels"]
        rows = []
        for m in _order(vd):
            r = [LABELS.get(m, m)]
            for a in ALIGNMENTS:
                v = vd[m].get(a, {})
                r += [_f(v.get("abs_rel")), _f(v.get("delta_1.25"), pct=True)]
            r.append(str(max((vd[m].get(a, {}).get("pixels", 0) for a in ALIGNMENTS), default=0)))
            rows.append(r)
        out += _table(head, rows)
    pose = res.get("pose", {})
    if pose:
        out += ["Camera pose (Sim(3)-aligned chained relative poses, mean over clips):", ""]
        rows = [[LABELS.get(m, m), _f(v["ate"]), _f(v["rpe_trans"]), _f(v["rpe_rot_deg"], 2), str(v["sequences"])]
                for m, v in ((m, pose[m]) for m in _order(pose))]
        out += _table(["method", "ATE (m)", "RPE trans (m)", "RPE rot (°)", "clips"], rows)
    fd = res.get("future_depth", {})
    if fd:
        horizons = sorted({h for v in fd.values() for h in v}, key=lambda h: float(h[:-1]))
        out += ["Future depth (metric, no alignment; Abs Rel / δ < 1.25 in % per horizon):", ""]
        head = ["method"] + [f"{h} {k}" for h in horizons for k in ("Abs Rel", "δ<1.25")]
        rows = []
        for m in _order(fd):
            r = [LABELS.get(m, m)]
            for h in horizons:
                v = fd[m].get(h, {})
                r += [_f(v.get("abs_rel")), _f(v.get("delta_1.25"), pct=True)]
            rows.append(r)
        out += _table(head, rows)
    pl = res.get("planning", {})
    if pl:
        dac = ("DAC := 1 (no clip has a drivable-area map)" if not map_clips else
               "DAC from the drivable-area map" + (f" of all {clips} clips" if map_clips == clips else
                                                   f" on the {map_clips} clips that have one, := 1 elsewhere"))
        out += ["Planning (clips with an expert trajectory; L2 in m at the horizon's waypoint; collision rate in % "
                f"of clips with any ego-box overlap up to the horizon; PDM approximation, {dac}; the expert log's "
                "DAC is a check of the map against the drive):", ""]
        hs = [f"{h:g}s" for h in HORIZONS_S]
        head = ["method"] + [f"L2 {h}" for h in hs] + ["L2 avg"] + [f"col {h}" for h in hs] + \
            [k.upper() if k != "comfort" else "C" for k in PDM_KEYS] + ["clips"]
        rows = []
        for m in _order(pl):
            v = pl[m]
            rows.append([LABELS.get(m, m)] + [_f(v.get(f"l2_{h}"), 2) for h in hs] + [_f(v.get("l2_avg"), 2)]
                        + [_f(v.get(f"collision_{h}"), pct=True) for h in hs]
                        + [_f(v.get(k)) for k in PDM_KEYS] + [str(v.get("clips", 0))])
        out += _table(head, rows)
    if len(out) == 2:
        out += ["Nothing measurable in these clips.", ""]
    return out


def markdown(doc: dict) -> str:
    lines = ["# gwdata evaluate", "",
             f"- checkpoint: `{doc.get('checkpoint')}` (step {doc.get('step')}, stage {doc.get('stage')} forward)",
             f"- data: `{doc.get('data')}`; clips per source: "
             + ", ".join(f"{k} {v}" for k, v in doc.get("clips", {}).items()),
             "- clips with a drivable-area map (DAC from the map) per source: "
             + ", ".join(f"{k} {v}" for k, v in doc.get("map_clips", {}).items()),
             "- The scene-blind row median is a reference, not a method: per pixel row, the median ground-truth "
             "depth over the evaluated clips of the source. The PDM columns approximate NAVSIM's PDM score, with "
             "DAC from the clip's map where it has one (docs/training.md, \"Score targets\"); protocols: "
             "docs/evaluation.md.", ""]
    if doc.get("skipped"):
        lines.append(f"- skipped {len(doc['skipped'])} corrupt clip(s), left out of every metric: "
                     + "; ".join(f"{r['source']} {r['clip']} (tar member {r['member']}: {r['reason']})"
                                 for r in doc["skipped"]))
    for note in doc.get("notes", []):
        lines.append(f"- {note}")
    if doc.get("notes"):
        lines.append("")
    maps = doc.get("map_clips") or {}
    for name, res in doc.get("sources", {}).items():
        lines += source_tables(name, res, doc.get("clips", {}).get(name, 0), maps.get(name))
    if len(doc.get("sources", {})) > 1:
        lines += source_tables("all sources", doc.get("all", {}), sum(doc.get("clips", {}).values()),
                               sum(maps.values()) if maps else None)
    return "\n".join(lines)


def write_markdown(path, doc: dict) -> None:
    write_bytes_atomic(path, markdown(_clean(doc)).encode())

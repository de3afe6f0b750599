"""The report of a validation run: ``summary.json`` (every check with its figures and offending items), a
one-screen text summary, and ``report.html``, one self-contained page (images inline as PNG data URIs, no
external reference) with, per source: the table of figures, a contact sheet of one clip's frames with depth
overlaid, a bird's-eye view of that clip's point maps fused through its poses with the trajectory, histograms
of depth and of the warp residual, and the alignment-versus-shift and -zoom curves per scene and camera.
Plots are drawn with matplotlib's Agg backend.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
from pathlib import Path

import numpy as np

from .. import __version__
from ..atomic import write_bytes_atomic
from . import alignment
from .findings import FAIL, LEVELS, PASS, WARN
from .thresholds import as_table, thresholds_for

MAX_TEXT_OFFENDERS = 3


# ------------------------------------------------------------------------------------------------ summary


def summary_dict(run) -> dict:
    out = {"tool": "gwdata validate", "version": __version__, "path": run.path, "name": run.name,
           "status": run.status, "exit_code": run.exit_code, "strict": run.strict, "options": run.options,
           "seconds": round(run.seconds, 3), "sources": []}
    for s in run.sources:
        d = {"name": s.name, "manifest": s.manifest_path, "depth_kind": s.depth_kind, "error": s.error}
        if s.manifest is not None:
            d.update(source=s.manifest.get("source"), split=s.manifest.get("split"),
                     clips_total=int(s.index.num_rows), shards_total=len(s.manifest["shards"]))
        if s.result is not None:
            r = s.result
            sts = [c.status for c in r.checks.values()]
            d.update(status=FAIL if FAIL in sts else WARN if WARN in sts else PASS,
                     clips_checked=r.clips, clips_selected=len(s.checked), shards_hashed=len(s.hashed),
                     frames_checked=r.frames, transitions_checked=r.transitions, seconds=round(s.seconds, 3),
                     decode_s=round(r.decode_s, 3), check_s=round(r.check_s, 3),
                     checks={k: c.to_dict() for k, c in r.checks.items()},
                     alignment={k: e.to_dict() for k, e in s.alignment.items()},
                     alignment_pooled={k: p.to_dict() for k, p in s.pooled.items()},
                     histograms={"depth_m": r.depth_hist.to_dict(), "warp_residual": r.warp_hist.to_dict()},
                     thresholds={k: v for k, v in thresholds_for(s.depth_kind).__dict__.items()})
        else:
            d["status"] = FAIL
        out["sources"].append(d)
    if run.mix:
        out["mix"] = {"path": run.mix["path"], "checks": {k: c.to_dict() for k, c in run.mix["checks"].items()}}
    return _jsonable(out)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        v = float(x)
        return None if math.isnan(v) else ("inf" if v == math.inf else "-inf" if v == -math.inf else v)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, str):
        return v
    a = abs(v)
    return f"{v:.3g}" if (a >= 1e-3 and a < 1e4) or a == 0 else f"{v:.2e}"


def _clip(text: str, n: int) -> str:
    """``text`` cut to at most n characters at a word boundary, marked with an ellipsis."""
    if len(text) <= n:
        return text
    cut = text[:n - 2]
    return (cut[:cut.rfind(" ")] if " " in cut.strip() else cut) + " …"


def text_summary(summary: dict) -> str:
    """The one-screen summary: a verdict line, one line per source and level, then each warning or failure."""
    lines = [f"gwdata validate {summary['path']}: {summary['status'].upper()} (exit {summary['exit_code']}"
             f"{', strict' if summary['strict'] else ''})"]
    for s in summary["sources"]:
        if s.get("error"):
            lines.append(f"{s['name']}: cannot be read: {s['error']}")
            continue
        lines.append(f"{s['name']} ({s['depth_kind']}): {s['clips_checked']} of {s['clips_total']} clips, "
                     f"{s['frames_checked']} frames, {s['shards_hashed']} of {s['shards_total']} shards hashed, "
                     f"{s['seconds']:.1f} s: {s['status'].upper()}")
        checks = s["checks"]
        for level in LEVELS:
            parts = [f"{k.split('.', 1)[1]} {c['status']}" for k, c in checks.items() if c["level"] == level]
            lines.append(f"  {level:9s} " + ", ".join(parts))
        for k, c in checks.items():
            for n in c["notes"]:
                if n.startswith("not judged at"):  # neither a warning nor a failure, also under --strict
                    lines.append(_clip(f"  NOT JUDGED {k}: {n}", 220))
            if c["status"] not in (FAIL, WARN):
                continue
            n_fail, n_warn = c["counts"][FAIL], c["counts"][WARN]
            fig = f"; worst {c['figure']} {_fmt(c['worst'])} (threshold {_fmt(c['threshold'])})" \
                if c["worst"] is not None and c["threshold"] is not None else ""
            lines.append(f"  {c['status'].upper()} {k}: {n_fail} failed, {n_warn} warned{fig}")
            for o in [o for o in c["offending"] if o["status"] == c["status"]][:MAX_TEXT_OFFENDERS]:
                lines.append(_clip(f"      {o['item']}: {o['reason']}", 220))
    if "mix" in summary:
        for k, c in summary["mix"]["checks"].items():
            lines.append(f"mix {k}: {c['status']}" + "".join(f"; {o['reason']}" for o in c["offending"][:2])
                         + "".join(f"; note: {n}" for n in c["notes"][:2]))
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------ figures


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=80, bbox_inches="tight")
    import matplotlib.pyplot as plt
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _sample_clip(src):
    """A clip to draw (fully decoded): the first checked clip with a trajectory, else the first checked clip."""
    from ..dataset import open_dataset
    if not src.checked:
        return None
    traj = src.index.column("trajectory_available").to_pylist()
    pick = next((i for i in src.checked if traj[i]), src.checked[0])
    try:
        return open_dataset(src.manifest_path)[int(pick)]
    except Exception:  # a corrupt clip is already a failed integrity check; draw nothing for it
        return None


def contact_sheet(clip) -> str:
    import matplotlib.pyplot as plt
    meta = clip["meta"]
    F = meta["n_obs"] + meta["n_fut"]
    cols = min(F, 4)
    rows = int(math.ceil(F / cols))
    H, W = meta["image_hw"]
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, (3.2 * H / W + 0.35) * rows + 0.3), squeeze=False)
    d_all = clip["depth"][clip["depth"] > 0]
    vmax = float(np.percentile(d_all, 95)) if d_all.size else 1.0
    for k in range(rows * cols):
        ax = axes[k // cols][k % cols]
        ax.axis("off")
        if k >= F:
            continue
        ax.imshow(clip["images"][k])
        d = clip["depth"][k]
        if meta["depth_kind"] == "dense":
            ax.imshow(np.ma.masked_where(d <= 0, d), cmap="turbo", alpha=0.45, vmin=0, vmax=vmax)
        else:
            v, u = np.nonzero(d > 0)
            ax.scatter(u, v, c=d[v, u], s=1.5, cmap="turbo", vmin=0, vmax=vmax, linewidths=0)
        role = "obs" if k < meta["n_obs"] else "fut"
        ts = meta.get("timestamps_us") or []
        when = f" {(ts[k] - ts[meta['n_obs'] - 1]) / 1000:+.0f} ms" if len(ts) == F else ""
        tok = str(meta["frame_tokens"][k])
        ax.set_title(f"f{k} ({role}){when} ...{tok[-8:]}", fontsize=7)  # token tails differ, heads may not
    sm = plt.cm.ScalarMappable(cmap="turbo", norm=plt.Normalize(0, vmax))
    fig.colorbar(sm, ax=axes.ravel().tolist(), fraction=0.02, pad=0.01).set_label("depth (m)", fontsize=7)
    fig.suptitle(f"{meta['key']}: depth 0-{vmax:.0f} m (turbo)", fontsize=8)
    return _png(fig)


def _moved(K, motion, offset: float, px, py, pz) -> tuple:
    """Pixels (u, v) of points at pixels (px, py) with depth pz (N,) moved by the alignment's time model over a
    time offset of ``offset`` s."""
    P = np.stack([(px - K[0, 2]) / K[0, 0] * pz, (py - K[1, 2]) / K[1, 1] * pz, pz], 1)
    tx, ty = alignment.time_shifted(P, K, motion, [offset])
    return tx[0], ty[0]


def edge_crop(clip, est, kind: str, size: int = 64) -> str:
    """A ``size`` x ``size`` crop at the stored resolution of the clip's current frame where the estimated time
    offset moves the depth edges most (the densest edges without an estimate): the depth drawn as points over the image as stored, and beside it the same points moved by the
    estimated time offset (through the clip's motion) - the correction the estimate proposes. About 7 times
    enlarged, nearest-neighbour, with a depth colour bar; the depth-edge points (midway between a near and a far
    return) are drawn as white bars, which sit on the image's edges where depth and image agree: a 1-2 px
    misalignment of LiDAR edges (a 25 ms timing error at 10 m/s: depth 0.2 m off) shows as a gap between
    bar and edge."""
    import matplotlib.pyplot as plt
    from .scan import _motion
    meta = clip["meta"]
    k = meta["n_obs"] - 1
    img, depth, K = clip["images"][k], clip["depth"][k], np.asarray(clip["intrinsics"][k], np.float64)
    th = thresholds_for(kind)
    x, y, z = alignment.depth_edges(depth, kind, th)
    H, W = depth.shape
    c = min(size, H, W)
    if x.size == 0:
        return ""
    motion = _motion(clip, k)
    weight = np.ones(x.size)
    if motion is not None and est is not None and abs(est.time_offset) > 0:
        # where the estimated offset moves the edges most (near edges away from the principal point): there a
        # misalignment shows
        mu, mv = _moved(K, motion, est.time_offset, x, y, z)
        weight = np.hypot(mu - x, mv - y) + 0.1
    # the crop holding the most edge displacement (the most edge points without an estimate), on a coarse grid
    best, corner = -1.0, (0, 0)
    for y0 in range(0, max(H - c, 0) + 1, max(c // 4, 1)):
        for x0 in range(0, max(W - c, 0) + 1, max(c // 4, 1)):
            n = float(weight[(x >= x0) & (x < x0 + c) & (y >= y0) & (y < y0 + c)].sum())
            if n > best:
                best, corner = n, (x0, y0)
    x0, y0 = corner
    v, u = np.nonzero(depth[y0:y0 + c, x0:x0 + c] > 0)
    d = depth[y0:y0 + c, x0:x0 + c][v, u].astype(np.float64)
    vmax = float(np.percentile(d, 95)) if d.size else 1.0
    fig, axes = plt.subplots(1, 2, figsize=(13, 6.6))
    inside = (x >= x0) & (x < x0 + c) & (y >= y0) & (y < y0 + c)
    ex, ey, ez = x[inside], y[inside], z[inside]
    panels = [(u.astype(np.float64), v.astype(np.float64), ex - x0, ey - y0, "depth as stored")]
    if motion is not None and est is not None:
        pu, pv = _moved(K, motion, est.time_offset, u + x0, v + y0, d)
        eu, ev = _moved(K, motion, est.time_offset, ex, ey, ez)
        panels.append((pu - x0, pv - y0, eu - x0, ev - y0, f"moved by the estimated {1000 * est.time_offset:+.1f} ms"))
    for ax, (pu, pv, eu, ev, title) in zip(axes, panels):
        ax.imshow(img[y0:y0 + c, x0:x0 + c], interpolation="nearest")
        sc = ax.scatter(pu, pv, c=d, s=28, cmap="turbo", vmin=0, vmax=vmax, linewidths=0)
        ax.scatter(eu, ev, marker="|", s=260, c="white", linewidths=1.6)
        ax.set_title(title + " (white bars: depth edges)", fontsize=8)
        ax.set_xlim(-0.5, c - 0.5)
        ax.set_ylim(c - 0.5, -0.5)
        ax.set_xticks([])
        ax.set_yticks([])
    for ax in axes[len(panels):]:
        ax.axis("off")
    fig.colorbar(sc, ax=list(axes), fraction=0.03, pad=0.02).set_label("depth (m)", fontsize=8)
    fig.suptitle(f"{meta['key']} frame f{k}: {c}x{c} px at ({x0}, {y0}), where the estimate moves the depth edges "
                 "most", fontsize=8)
    return _png(fig)


def birds_eye(clip) -> str:
    import matplotlib.pyplot as plt
    meta = clip["meta"]
    F = meta["n_obs"] + meta["n_fut"]
    fig, ax = plt.subplots(figsize=(5, 5))
    from .. import geometry
    for k in range(F):
        T = clip["T_cur_ego"][k] @ clip["T_ego_cam"][k]
        if not np.isfinite(T).all():
            continue
        P = geometry.unproject_depth(clip["depth"][k], clip["intrinsics"][k])
        P = P[clip["depth"][k] > 0].astype(np.float64)
        if P.shape[0] > 15000:
            P = P[:: int(np.ceil(P.shape[0] / 15000))]
        Q = geometry.transform_points(T, P)
        ax.scatter(-Q[:, 1], Q[:, 0], s=0.3, c=[plt.cm.viridis(k / max(F - 1, 1))], linewidths=0, alpha=0.6)
    pos = clip["T_cur_ego"][:, :3, 3]
    ok = np.isfinite(pos).all(1)
    ax.plot(-pos[ok, 1], pos[ok, 0], "o-", color="k", ms=3, lw=1, label="clip frames (T_cur_ego)")
    if meta["available"]["trajectory"]:
        tr = clip["trajectory"]
        ax.plot(-tr[:, 1], tr[:, 0], "s--", color="red", ms=3, lw=1, label="trajectory")
    ax.set_xlabel("left  <-  y (m, current ego)  ->  right")
    ax.set_ylabel("x forward (m)")
    ax.set_aspect("equal")
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0)  # off the points
    ax.set_title("point maps fused through T_cur_ego T_ego_cam (colour = frame)", fontsize=8)
    return _png(fig)


def histograms(src) -> str:
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, 2, figsize=(9, 3))
    for ax, h, label in ((axes[0], src.result.depth_hist, "depth (m)"),
                         (axes[1], src.result.warp_hist, "warp residual |dz| / z")):
        e, c = h.edges, h.counts
        # the first bin [0, e1) would draw as a block across the linear part of the axis: its count goes in a label
        ax.bar(e[1:-1], c[1:], width=np.diff(e[1:]), align="edge", color="tab:blue")
        ax.set_xscale("log")
        ax.text(0.02, 0.95, f"below {e[1]:g}: {int(c[0])}", transform=ax.transAxes, fontsize=7, va="top")
        ax.set_xlabel(label)
        ax.set_ylabel("pixels" if "depth" in label else "points", labelpad=2)
    th = thresholds_for(src.depth_kind)
    axes[1].axvline(th.warp_inlier_rel, color="red", ls="--", lw=1, label="inlier tolerance")
    axes[1].legend(fontsize=7)
    return _png(fig)


def alignment_curves(src, max_streams: int = 6) -> str:
    """Edge score against x shift, zoom and time offset per scene/camera, and each camera's pooled time curve
    (the judged one) with its estimate, 95 % CI band and the threshold lines."""
    import matplotlib.pyplot as plt
    th = thresholds_for(src.depth_kind)
    shifts, _, zooms = alignment.grid(th)
    times = alignment.time_grid(th)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    fig.subplots_adjust(wspace=0.35)
    judged = "judged" if th.align_judge_shift_zoom else "reported, not judged"
    for stream in list(src.alignment)[:max_streams]:
        e = src.alignment[stream]
        axes[0].plot(shifts, e.curve_shift_x, "o-", ms=3, label=stream)
        axes[1].plot(zooms * 100, e.curve_zoom, "o-", ms=3, label=stream)
        if e.time_points:
            axes[2].plot(times * 1000, e.curve_time, "o-", ms=2, lw=0.8, alpha=0.5, label=stream)
    for cam, p in src.pooled.items():
        if not p.time_points:
            continue
        axes[2].plot(times * 1000, p.curve_time, "k-", lw=2, label=f"{cam} pooled (judged)")
        lo = 1000 * p.time_ci[0] if np.isfinite(p.time_ci[0]) else 1000 * times[0]
        hi = 1000 * p.time_ci[1] if np.isfinite(p.time_ci[1]) else 1000 * times[-1]
        axes[2].axvspan(lo, hi, color="tab:blue", alpha=0.15, label="pooled 95% CI")
        axes[2].axvline(1000 * p.time_offset, color="tab:blue", lw=1.5, label=f"estimate {1000 * p.time_offset:+.1f} ms")
    for x in (-th.align_time_max_s, th.align_time_max_s):
        axes[2].axvline(1000 * x, color="tab:red", ls="--", lw=1)
    axes[2].plot([], [], color="tab:red", ls="--", label=f"threshold ±{1000 * th.align_time_max_s:.0f} ms")
    for x in (-th.align_shift_max_px, th.align_shift_max_px):
        axes[0].axvline(x, color="tab:red", ls="--", lw=1)
    axes[0].set_title(f"x shift ({judged})", fontsize=9)
    axes[1].set_title(f"zoom ({judged})", fontsize=9)
    axes[2].set_title("time offset (judged on the pool)", fontsize=9)
    axes[0].set_xlabel("x shift of the depth (px)")
    axes[1].set_xlabel("zoom of the depth (%)")
    axes[2].set_xlabel("depth taken after the image (ms)")
    axes[0].set_ylabel("edge score (1 = random)")
    for ax in axes:
        ax.axvline(0, color="k", lw=0.5)
    axes[0].legend(fontsize=6, loc="lower center")
    axes[2].legend(fontsize=6, loc="upper left", bbox_to_anchor=(1.02, 1.0), borderaxespad=0)  # off the curves
    return _png(fig)


# ------------------------------------------------------------------------------------------------ html

_CSS = ("body{font-family:sans-serif;font-size:13px;margin:18px;max-width:1200px}"
        "table{border-collapse:collapse;margin:8px 0}td,th{border:1px solid #ccc;padding:2px 6px;text-align:left}"
        ".pass{color:#176617}.warn{color:#a66a00}.fail{color:#b00000;font-weight:bold}.skip{color:#777}"
        "img{max-width:100%}h2{border-bottom:2px solid #444}"
        "pre{background:#f4f4f4;padding:8px;white-space:pre-wrap;overflow-wrap:anywhere}")


def _cls(st):
    return f'<span class="{st}">{st}</span>'


def _checks_table(checks: dict) -> str:
    rows = ["<tr><th>check</th><th>status</th><th>pass/warn/fail</th><th>figure</th><th>worst</th><th>median</th>"
            "<th>threshold</th><th>margin</th><th>what it proves</th><th>first offending</th></tr>"]
    for k, c in checks.items():
        cnt = c["counts"]
        first = c["offending"][0] if c["offending"] else None
        off = html.escape(_clip(f"{first['item']}: {first['reason']}", 300)) if first else ""
        rows.append(f"<tr><td>{k}</td><td>{_cls(c['status'])}</td><td>{cnt[PASS]}/{cnt[WARN]}/{cnt[FAIL]}</td>"
                    f"<td>{html.escape(c['figure'] or '')}</td><td>{_fmt(c['worst'])}</td><td>{_fmt(c['median'])}"
                    f"</td><td>{_fmt(c['threshold'])}</td><td>{_fmt(c['margin'])}</td><td>{html.escape(c['what'])}"
                    f"</td><td>{off}</td></tr>")
    return "<table>" + "".join(rows) + "</table>"


def _ci_ms(v, ci) -> str:
    return f"{1000 * v:+.1f} [{1000 * ci[0]:+.1f}, {1000 * ci[1]:+.1f}]"


def _alignment_table(src) -> str:
    """Per camera the pooled (judged) time offset, then each scene's estimates; shift and zoom marked "not
    judged" where the source kind does not judge them."""
    th = thresholds_for(src.depth_kind)
    thr = f"±{1000 * th.align_time_max_s:.0f} ms"
    nj = "" if th.align_judge_shift_zoom else " <i>(not judged)</i>"
    rows = [f"<tr><th>scene/camera</th><th>time offset ms [95% CI], threshold {thr}</th><th>shift x px [95% CI]"
            f"</th><th>shift y px [95% CI]</th><th>zoom % [95% CI]</th><th>edge score (min {th.align_min_contrast}"
            f"{'' if th.align_min_contrast_narrow == th.align_min_contrast else f', {th.align_min_contrast_narrow} below {th.align_narrow_px} px'})"
            "</th><th>edge points</th><th>frames</th></tr>"]
    for cam, p in src.pooled.items():
        rows.append(f"<tr><td><b>{html.escape(cam)} pooled over {p.scenes} scene(s), CI over {p.unit}</b></td>"
                    f"<td><b>{_ci_ms(p.time_offset, p.time_ci)}</b></td><td>-</td><td>-</td><td>-</td>"
                    f"<td>{p.contrast:.2f}</td><td>{p.points}</td><td>{p.frames}</td></tr>")
    for k, e in src.alignment.items():
        rows.append(
            f"<tr><td>{html.escape(k)}</td><td>{_ci_ms(e.time_offset, e.time_ci)}</td>"
            f"<td>{e.shift[0]:+.2f} [{e.shift_ci[0][0]:+.2f}, {e.shift_ci[0][1]:+.2f}]{nj}"
            f"</td><td>{e.shift[1]:+.2f} [{e.shift_ci[1][0]:+.2f}, {e.shift_ci[1][1]:+.2f}]{nj}</td><td>"
            f"{100 * e.zoom:+.2f} [{100 * e.zoom_ci[0]:+.2f}, {100 * e.zoom_ci[1]:+.2f}]{nj}</td><td>{e.contrast:.2f}"
            f"</td><td>{e.points}</td><td>{e.frames}</td></tr>")
    return "<table>" + "".join(rows) + "</table>"


def threshold_words() -> dict:
    """{threshold name: what it means}, from the comments beside each field in thresholds.py (one place)."""
    import inspect
    import re
    from . import thresholds
    src = inspect.getsource(thresholds.Thresholds)
    out, last = {}, None
    for line in src.splitlines():
        m = re.match(r"\s+(\w+):\s*[\w.]+\s*=.*?#\s*(.*)$", line)
        if m:
            last = m.group(1)
            out[last] = m.group(2).strip()
        elif last and re.match(r"\s+#\s*(.*)$", line) and not line.strip().startswith("# ----"):
            out[last] += " " + line.strip().lstrip("#").strip()
        elif not line.strip() or line.strip().startswith("# ----"):
            last = None
    return out


def _img(uri: str, alt: str) -> str:
    return f'<p><img alt="{html.escape(alt)}" src="{uri}"></p>'


def report_html(run, summary: dict) -> str:
    import matplotlib
    matplotlib.use("Agg")
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>gwdata validate {html.escape(run.name)}"
             f"</title><style>{_CSS}</style></head><body>",
             f"<h1>gwdata validate: {html.escape(run.name)} {_cls(summary['status'])}</h1>",
             "<ul class='toc'>" + "".join(f"<li><a href='#src{i}'>{html.escape(s['name'])}</a> {_cls(s['status'])}</li>"
                                          for i, s in enumerate(summary["sources"]))
             + ("<li><a href='#mix'>mix</a></li>" if run.mix else "") + "<li><a href='#thresholds'>thresholds</a></li></ul>",
             f"<pre>{html.escape(text_summary(summary))}</pre>"]
    for i, (src, s) in enumerate(zip(run.sources, summary["sources"])):
        parts.append(f"<h2 id='src{i}'>{html.escape(src.name)} {_cls(s['status'])}</h2>")
        if src.error or src.result is None:
            parts.append(f"<p>{html.escape(src.error or 'not checked')}</p>")
            continue
        parts.append(f"<p>{html.escape(src.manifest_path)}: depth kind <b>{src.depth_kind}</b>, "
                     f"{s['clips_checked']} of {s['clips_total']} clips, {s['frames_checked']} frames, "
                     f"{s['transitions_checked']} warp transitions, {s['seconds']:.1f} s "
                     f"(decode {s['decode_s']:.1f} s, checks {s['check_s']:.1f} s in the workers)</p>")
        parts.append("<h3>Figures</h3>" + _checks_table(s["checks"]))
        clip = _sample_clip(src)
        if clip is not None:
            parts.append("<h3>Contact sheet</h3>" + _img(contact_sheet(clip), "contact sheet"))
            parts.append("<h3>Bird's-eye view</h3>" + _img(birds_eye(clip), "bird's-eye view"))
        parts.append("<h3>Histograms</h3>" + _img(histograms(src), "histograms"))
        if src.alignment:
            parts.append("<h3>Image-depth alignment</h3>" + _alignment_table(src)
                         + _img(alignment_curves(src), "alignment curves"))
            if clip is not None:
                stream = f"{clip['meta']['scene']}/{clip['meta']['camera']}"
                crop = edge_crop(clip, src.alignment.get(stream), src.depth_kind)
                if crop:
                    parts.append(_img(crop, "zoomed crop of the densest depth edges"))
    if run.mix:
        parts.append("<h2 id='mix'>Mix</h2>" + _checks_table(summary["mix"]["checks"]))
    words = threshold_words()
    rows = "".join(f"<tr><td>{n}</td><td>{_fmt(a) if not isinstance(a, (bool, tuple)) else a}</td>"
                   f"<td>{_fmt(b) if not isinstance(b, (bool, tuple)) else b}</td><td>{html.escape(words.get(n, ''))}"
                   "</td></tr>" for n, a, b in as_table())
    parts.append("<h2 id='thresholds'>Thresholds</h2><table><tr><th>name</th><th>lidar</th><th>dense</th>"
                 f"<th>meaning</th></tr>{rows}</table>")
    parts.append("</body></html>")
    return "\n".join(parts)


def write_report(run, folder) -> dict:
    """Write ``summary.json`` and ``report.html`` into ``folder``; returns the summary dict."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    summary = summary_dict(run)
    write_bytes_atomic(folder / "summary.json", (json.dumps(summary, indent=1, sort_keys=False) + "\n").encode())
    write_bytes_atomic(folder / "report.html", report_html(run, summary).encode())
    return summary

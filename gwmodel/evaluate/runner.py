"""``gwdata evaluate``'s work: read the clips, run the model, pool every metric per source, beside the baselines.

Order (deterministic): sources in the order of the mix manifest (or the one dataset), clips in each source's
index order. ``max_clips`` keeps at most that many clips *per source*, evenly spaced through its index (a prefix
would cover only the first scenes). Two passes over the chosen clips: the first reads only depth, for the
scene-blind row-median reference; the second runs the model and every metric.

Which outputs are measured follows the stage the model runs (by default the stage the checkpoint was trained
for): stage ``1`` sees all F frames, the others the n_obs observed ones; video depth and pose are measured on the
frames the model saw; future depth needs a world stage (``2-world``, ``3``) and the model's planning a planner
stage (``2-plan``, ``3``). Baselines are measured in every run.

A clip that fails its CRC32 check or decode (:class:`gwdata.errors.CorruptClip`) is skipped, reported through
``on_skip`` (one line each) and listed under ``skipped`` in the result (shard, tar member, clip, frame, reason,
source, pass): it counts in no metric (a clip whose damage only the second pass reads, an image say, still gave
the first pass's depth reference its intact ground-truth depth).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gwdata.errors import CorruptClip, GwdataError

from .. import score_targets as st
from . import planning
from .baselines import RowMedianDepth, static_camera
from .depth import ALIGNMENTS, DepthPool
from .pose import PosePool, decode_relative

ALL = "all"
MODEL = "model"
ROW_MEDIAN = "scene_blind_rows"
CONST_VEL = "constant_velocity"
EXPERT = "expert"
STATIC = "static_camera"
WORLD_STAGES = ("2-world", "3")
PLAN_STAGES = ("2-plan", "3")


def _by_method(flat: dict) -> dict:
    """{"method|variant": v} -> {method: {variant: v}} (the pools key their entries by method and variant)."""
    out = {}
    for k, v in flat.items():
        method, variant = k.split("|")
        out.setdefault(method, {})[variant] = v
    return out


@dataclass
class Source:
    """One evaluated source: its name, dataset folder and the clip indices chosen."""

    name: str
    path: Path
    indices: list = field(default_factory=list)


def resolve_sources(data) -> list:
    """``--data`` (a mix manifest, or a dataset folder / manifest.json) -> [Source] with no clips chosen yet."""
    from gwdata.mix import named_sources

    return [Source(n, q) for n, q in named_sources(data)]


def choose(n_total: int, max_clips) -> list:
    """At most ``max_clips`` indices of ``range(n_total)``, evenly spaced and ascending (all when None)."""
    if max_clips is None or max_clips >= n_total:
        return list(range(n_total))
    return sorted({int(i) for i in np.round(np.linspace(0, n_total - 1, int(max_clips)))})


class Pools:
    """Every accumulator, per source and for all sources together."""

    def __init__(self):
        self.depth, self.pose, self.future, self.plan = {}, {}, {}, {}

    def _get(self, table, key, cls):
        if key not in table:
            table[key] = cls()
        return table[key]

    def depth_add(self, source, method, pred, gt, mode):
        for s in (source, ALL):
            self._get(self.depth, s, DepthPool).add(f"{method}|{mode}", pred, gt, mode)

    def future_add(self, source, method, horizon, pred, gt):
        for s in (source, ALL):
            self._get(self.future, s, DepthPool).add(f"{method}|{horizon}", pred, gt, "metric")

    def pose_add(self, source, method, pred_rel, gt_rel):
        for s in (source, ALL):
            self._get(self.pose, s, PosePool).add(method, pred_rel, gt_rel)

    def plan_add(self, source, method, values):
        for s in (source, ALL):
            self._get(self.plan, s, planning.MeanPool).add(method, values)

    def result(self, key) -> dict:
        out = {}
        if key in self.depth:
            out["video_depth"] = _by_method(self.depth[key].result())
        if key in self.pose:
            out["pose"] = self.pose[key].result()
        if key in self.future:
            out["future_depth"] = _by_method(self.future[key].result())
        if key in self.plan:
            out["planning"] = self.plan[key].result()
        return out


def _numpy(x):
    return x.detach().float().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def _to_device(batch, device):
    import torch

    out = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            out[k] = v.to(device)
        elif isinstance(v, dict):
            out[k] = {kk: (vv.to(device) if isinstance(vv, torch.Tensor) else vv) for kk, vv in v.items()}
        else:
            out[k] = v
    return out


def check_clip_shape(meta: dict, patch: int, where) -> None:
    H, W = (int(v) for v in meta["image_hw"])
    if H % patch or W % patch:
        raise GwdataError(f"clips are {W}x{H}, which the model (patch size {patch}) cannot take; convert with "
                          f"--size at a multiple of {patch}", where)


def evaluate(model, cfg, stage: str, sources: list, device="cpu", batch_size: int = 4, progress=None,
             on_skip=None) -> dict:
    """Run the model and the baselines over the chosen clips of ``sources``; returns the metrics dict.

    Args:
        model: a GeoWorldAD in eval mode (or None: baselines only); cfg its config; stage the forward stage.
        sources: [Source] with ``indices`` chosen.
        progress: callable(n_clips, label) -> context manager with ``update(n)`` (e.g. a tqdm factory), or None;
            called once per pass, each bar counting that pass's clips once.
        on_skip: callable(line) told of each corrupt clip skipped (None: silent; they are in ``skipped``).
    """
    import torch

    from gwdata import open_dataset
    from gwdata.mix import collate

    patch = cfg.backbone.patch_size if cfg is not None else 1
    skipped = []

    def read(ds, src, i, which):
        try:
            return ds[i]
        except CorruptClip as e:
            skipped.append(dict(e.record, source=src.name, index=i, **{"pass": which}))
            if on_skip is not None:
                on_skip(f"skipped a corrupt clip: {e}")
            return None

    total = sum(len(s.indices) for s in sources)
    # pass 1: the scene-blind depth reference from the ground truth of every chosen clip
    bar = progress(total, "reference depth (pass 1 of 2)") if progress else None
    rows = RowMedianDepth()
    kept = {}
    for src in sources:
        ds = open_dataset(src.path, fields=["meta", "depth"])
        kept[src.name] = []
        for i in src.indices:
            c = read(ds, src, i, "reference depth")
            if c is not None:
                check_clip_shape(c["meta"], patch, src.path)
                rows.add(src.name, c["depth"])
                kept[src.name].append(i)
            if bar:
                bar.update(1)
    if bar:
        bar.close()
    ref = rows.maps()
    pools = Pools()
    counts, map_counts = {}, {}
    bar = progress(sum(len(v) for v in kept.values()), "model and baselines (pass 2 of 2)") if progress else None
    for src in sources:
        ds = open_dataset(src.path)
        counts[src.name] = 0
        indices = kept[src.name]
        for b0 in range(0, len(indices), batch_size):
            chunk = indices[b0:b0 + batch_size]
            clips = [c for c in (read(ds, src, i, "model") for i in chunk) if c is not None]
            counts[src.name] += len(clips)
            if clips:
                batch = collate(clips)
                map_counts[src.name] = map_counts.get(src.name, 0) + int(st.map_flags(batch).sum())
                out = None
                if model is not None:
                    with torch.no_grad():
                        out = model(_to_device(batch, device), stage)
                _measure(pools, src.name, batch, out, stage, ref.get(src.name))
            if bar:
                bar.update(len(chunk))
    if bar:
        bar.close()
    result = {"clips": counts, "map_clips": {s.name: map_counts.get(s.name, 0) for s in sources},
              "sources": {s.name: pools.result(s.name) for s in sources}, ALL: pools.result(ALL)}
    if skipped:
        result["skipped"] = skipped
    return result


def _measure(pools: Pools, source: str, batch: dict, out, stage: str, ref_map) -> None:
    """Add one batch's model outputs (``out``, None = baselines only) and baselines to the pools."""
    meta = batch["meta"]
    n_obs = int(meta[0]["n_obs"])
    gt_depth = _numpy(batch["depth"]).astype(np.float64)
    F = gt_depth.shape[1]
    S = F if stage == "1" else n_obs
    hw = tuple(int(v) for v in meta[0]["image_hw"])
    step = float(meta[0].get("step_s", st.STEP_S))
    rel_gt = _numpy(batch["rel_pose"]).astype(np.float64)
    B = gt_depth.shape[0]
    pred_depth = _numpy(out["depth"]).astype(np.float64) if out is not None else None
    pred_enc = _numpy(out["pose_enc"]).astype(np.float64) if out is not None else None
    for b in range(B):
        gt = gt_depth[b, :S]
        for mode in ALIGNMENTS:
            if pred_depth is not None:
                pools.depth_add(source, MODEL, pred_depth[b, :S], gt, mode)
            if ref_map is not None:
                pools.depth_add(source, ROW_MEDIAN, np.broadcast_to(ref_map, gt.shape), gt, mode)
        if pred_enc is not None:
            pools.pose_add(source, MODEL, decode_relative(pred_enc[b, :S], hw), rel_gt[b, :S])
        pools.pose_add(source, STATIC, static_camera(S), rel_gt[b, :S])
        # future depth: frames n_obs.. are the targets at horizons step, 2 step, ...
        fut = gt_depth[b, n_obs:]
        pred_fut = _numpy(out["future_depth"])[b] if (out is not None and "future_depth" in out) else None
        for k in range(fut.shape[0]):
            horizon = f"{(k + 1) * step:g}s"
            if pred_fut is not None and k < pred_fut.shape[0]:
                pools.future_add(source, MODEL, horizon, pred_fut[k].astype(np.float64), fut[k])
            if ref_map is not None:
                pools.future_add(source, ROW_MEDIAN, horizon, ref_map, fut[k])
    # planning: only clips with an expert trajectory count (the metrics are NaN elsewhere)
    inputs = st.clip_inputs(batch)
    have = np.isfinite(inputs["trajectory"]).all(axis=(-1, -2))
    if not have.any():
        return
    if out is not None and "trajectory" in out:
        props = _numpy(out["trajectory"]).astype(np.float64)  # (B, R, T, 3)
        best = np.argmax(_numpy(out["scores"]), axis=1)
        plan = props[np.arange(B), best]
        pools.plan_add(source, MODEL, _masked(planning.plan_metrics(plan, inputs), have))
    cv = planning.constant_velocity_plan(_numpy(batch["ego_status"]), _numpy(batch["ego_status_valid"]))
    pools.plan_add(source, CONST_VEL, _masked(planning.plan_metrics(cv, inputs), have))
    pools.plan_add(source, EXPERT, _masked(planning.plan_metrics(inputs["trajectory"], inputs), have))


def _masked(values: dict, keep) -> dict:
    return {k: np.where(keep, v, np.nan) for k, v in values.items()}

"""Planning metrics: L2 at 1/2/3/4 s, collision rates against the clip's agent boxes, PDM sub-scores.

A plan is (B, 8, 3) (x, y, heading) in the current ego frame at 0.5 s steps (NAVSIM's convention); the model's
plan is its highest-scored proposal. Per clip with an expert trajectory:

- ``l2_<h>s``: distance between the plan's and the expert's (x, y) at horizon h (the waypoint at h, as UniAD
  reports it; ST-P3 instead averages the errors up to h), and ``l2_avg`` their mean over the four horizons;
- ``collision_<h>s``: 1 when the ego footprint (nuPlan's Pacifica box, placed from ``meta.ego_origin``) at any
  plan waypoint up to h overlaps a valid agent box of the same time, whoever is at fault;
- ``nc``, ``dac``, ``ep``, ``ttc``, ``comfort``, ``pdms``: :mod:`gwmodel.score_targets`' approximation of
  NAVSIM's PDM score (DAC from the clip's drivable-area map where it has one, else := 1; docs/training.md says
  where it differs from NAVSIM).

Clip values are averaged over clips.
"""

from __future__ import annotations

import numpy as np

from .. import score_targets as st

HORIZONS_S = (1.0, 2.0, 3.0, 4.0)
PDM_KEYS = ("nc", "dac", "ep", "ttc", "comfort", "pdms")


def constant_velocity_plan(ego_status, ego_status_valid, steps: int = 8, dt: float = st.STEP_S) -> np.ndarray:
    """NAVSIM's constant-velocity agent: straight ahead at the current speed |(vx, vy)|, heading 0.

    Args: ego_status (B, 10), ego_status_valid (B, 10). Returns (B, steps, 3) float64, NaN where the velocity
    is unknown.
    """
    es = np.asarray(ego_status, np.float64)
    ok = np.asarray(ego_status_valid, bool)[:, :2].all(-1) & np.isfinite(es[:, :2]).all(-1)
    speed = np.where(ok, np.hypot(es[:, 0], es[:, 1]), np.nan)
    t = np.arange(1, steps + 1) * dt
    out = np.zeros((len(es), steps, 3))
    out[..., 0] = speed[:, None] * t
    out[~ok] = np.nan
    return out


def l2_at_horizons(plan, expert, dt: float = st.STEP_S) -> dict:
    """(B,) L2 errors in metres at each horizon of :data:`HORIZONS_S` plus their mean ``l2_avg``."""
    plan, expert = np.asarray(plan, np.float64), np.asarray(expert, np.float64)
    err = np.linalg.norm(plan[..., :2] - expert[..., :2], axis=-1)  # (B, T)
    out = {}
    for h in HORIZONS_S:
        i = int(round(h / dt)) - 1
        out[f"l2_{h:g}s"] = err[:, i] if i < err.shape[1] else np.full(len(err), np.nan)
    out["l2_avg"] = np.mean(np.stack([out[f"l2_{h:g}s"] for h in HORIZONS_S]), axis=0)
    return out


def plan_metrics(plan, inputs: dict) -> dict:
    """Per-clip planning metrics (B,) float64 for plans (B, 8, 3) and :func:`score_targets.clip_inputs`' dict.

    NaN where a value is undefined: no expert trajectory (L2, EP, PDMS) or no plan (NaN plan rows, e.g. the
    constant-velocity baseline without a known velocity: every metric).
    """
    plan = np.asarray(plan, np.float64)
    have_plan = np.isfinite(plan).all(axis=(-1, -2))
    safe = np.where(have_plan[:, None, None], plan, 0.0)
    out = l2_at_horizons(safe, inputs["trajectory"])
    poses = st.with_current_pose(safe[:, None])
    hits = st.overlaps(poses, inputs["boxes"], inputs["valid"], inputs["origin_to_centre"])[:, 0]  # (B, T+1, N)
    per_time = hits.any(-1)[:, 1:]  # future waypoints only: the current pose is the same for every plan
    for h in HORIZONS_S:
        n = int(round(h / st.STEP_S))
        out[f"collision_{h:g}s"] = per_time[:, :n].any(-1).astype(np.float64)
    sub = st.pdm_subscores(safe[:, None], inputs)
    for k in ("nc", "dac", "ep", "ttc", "comfort"):
        out[k] = sub[k][:, 0]
    out["pdms"] = sub["score"][:, 0]
    return {k: np.where(have_plan, v, np.nan) for k, v in out.items()}


class MeanPool:
    """Means over clips of named per-clip values, NaNs left out (each key keeps its own clip count)."""

    def __init__(self):
        self.sums = {}
        self.counts = {}

    def add(self, key: str, values: dict) -> None:
        acc = self.sums.setdefault(key, {})
        cnt = self.counts.setdefault(key, {})
        for name, v in values.items():
            v = np.asarray(v, np.float64).reshape(-1)
            ok = np.isfinite(v)
            acc[name] = acc.get(name, 0.0) + float(v[ok].sum())
            cnt[name] = cnt.get(name, 0) + int(ok.sum())

    def result(self) -> dict:
        out = {}
        for key, acc in self.sums.items():
            cnt = self.counts[key]
            res = {name: (acc[name] / cnt[name] if cnt[name] else None) for name in acc}
            res["clips"] = max(cnt.values(), default=0)
            out[key] = res
        return out

"""geometry.drivable_area: the ego footprint at the current frame and along the expert trajectory inside the
drivable area the clip stores (its ``map`` member).

Per clip with a map: the footprint (thresholds ``drivable_front_m`` / ``drivable_rear_m`` / ``drivable_half_width_m``
about the ego origin, nuPlan's Pacifica: the maps come from nuPlan) at the current pose and at each expert
trajectory pose must have every corner strictly inside some stored polygon, as NAVSIM's drivable-area rule
decides it. The figure is the share of those poses that pass. Real drivers cut corners and park, so a share
below 1 is a warning; a share below ``drivable_share_min`` means the drive and the map disagree wholesale,
which is what a map read in the wrong frame (rotated, shifted, in the wrong projection) gives: a failure. A
malformed map member fails too. Clips without a map are not items of this check.
"""

from __future__ import annotations

import numpy as np

from .. import drivable
from .findings import FAIL, PASS, WARN

CENTRED_ORIGINS = ("box_bottom_centre",)  # meta.ego_origin values at the footprint's centre (else rear axle)


def check_clip(clip: dict, th, checks: dict) -> None:
    m = clip.get("map")
    if m is None:
        return
    chk = checks["geometry.drivable_area"]
    meta = clip["meta"]
    key = str(meta["key"])
    problem = drivable.packed_problem(m)
    if problem:
        chk.add(key, FAIL, reason=problem)
        return
    poses = [np.zeros((1, 3))]
    traj = np.asarray(clip.get("trajectory"), np.float64) if clip.get("trajectory") is not None else None
    if traj is not None and meta["available"].get("trajectory") and np.isfinite(traj).all():
        poses.append(traj)
    poses = np.concatenate(poses)
    front, rear = th.drivable_front_m, th.drivable_rear_m
    if meta.get("ego_origin") in CENTRED_ORIGINS:
        front = rear = (front + rear) / 2
    inside = drivable.footprints_inside(drivable.polygons_of(m), poses, front, rear, th.drivable_half_width_m)
    share = float(inside.mean())
    status = FAIL if share < th.drivable_share_min else (WARN if share < 1.0 else PASS)
    off = np.flatnonzero(~inside)
    where = ", ".join("current" if i == 0 else f"{0.5 * i:g} s" for i in off[:4])
    chk.add(key, status, share, f"{share:.0%} of {len(poses)} ego footprints (current and expert trajectory) lie "
                                f"inside the stored drivable area" + (f"; outside at {where}" if off.size else ""))

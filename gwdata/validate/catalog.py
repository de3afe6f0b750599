"""The list of checks: name, level, what it proves, its headline figure and the threshold that figure meets.

Thresholds come from :mod:`gwdata.validate.thresholds` (one set per source kind); this table only says which
threshold each figure is compared with. docs/validation.md describes every entry.
"""

from __future__ import annotations

from .findings import Check
from .thresholds import Thresholds

# name: (level, what, figure, threshold attribute or a number, sense)
CATALOG = {
    "integrity.shards": ("integrity", "every shard's sha256 and clip count match the manifest (and the index's)",
                         "", None, None),
    "integrity.index": ("integrity", "the per-clip index points at the right bytes (tar headers name each member)",
                        "", None, None),
    "integrity.members": ("integrity", "member checksums of the index (format v2) match the bytes read",
                          "", None, None),
    "integrity.decode": ("integrity", "every checked clip decodes", "", None, None),
    "schema.layout": ("schema", "every clip-format key with its dtype and shape; meta fields present",
                      "", None, None),
    "schema.availability": ("schema", "availability flags agree with the data (unavailable frames are warnings)",
                            "", None, None),
    "schema.finite": ("schema", "no NaN or inf where data is marked available", "", None, None),
    "schema.rotations": ("schema", "rotation blocks orthonormal with det +1, last row 0 0 0 1",
                         "max |R R^T - I|", "rotation_orthonormal", "max"),
    "values.depth_density": ("values", "share of pixels with depth per available frame, against the depth kind",
                             "density", "depth_density_min", "min"),
    "values.depth_range": ("values", "median and minimum depth per frame inside the kind's range "
                                     "(figure: min(median/low, high/median))", "range ratio", 1.0, "min"),
    "values.intrinsics": ("values", "principal point inside, square-ish pixels, FoV plausible and equal to the "
                                    "FoV in pose_enc", "FoV mismatch (rel)", "fov_vs_focal_rel", "max"),
    "values.pose_enc": ("values", "pose_enc decodes back to rel_pose", "translation error m",
                        "pose_enc_translation_m", "max"),
    "values.timestamps": ("values", "consecutive frames at the declared step", "|dt - step| / step",
                          "step_tolerance", "max"),
    "values.vehicle_limits": ("values", "speed, acceleration, yaw rate and tilt change within vehicle limits",
                              "share of the limit", 1.0, "max"),
    "values.camera_mounting": ("values", "camera upright (y axis near ego -z) at a plausible height",
                               "camera tilt deg", "camera_down_max_deg", "max"),
    "geometry.warp": ("geometry", "point maps warped through rel_pose into the next frame agree with its depth",
                      "median residual (rel)", "warp_median_max", "max"),
    "geometry.warp_inliers": ("geometry", "share of co-visible warped points that agree",
                              "inlier share", "warp_inlier_min", "min"),
    "geometry.chain_rel_pose": ("geometry", "rel_pose equals the chain T_ego_cam, T_cur_ego of both frames",
                                "translation error m", "chain_translation_m", "max"),
    "geometry.chain_trajectory": ("geometry", "trajectory equals T_cur_ego of the future frames where they "
                                              "overlap", "position error m", "trajectory_position_m", "max"),
    "geometry.chain_velocity": ("geometry", "ego_status velocity against central differences of the poses",
                                "share of the tolerance", 1.0, "max"),
    "geometry.chain_heading": ("geometry", "heading against the direction of travel (after the lever-arm fit)",
                               "residual rad", "heading_residual_rad", "max"),
    "geometry.drivable_area": ("geometry", "the ego footprint at the current frame and along the expert trajectory "
                                           "lies inside the clip's stored drivable area (clips with a map; "
                                           "below a share of 1 a warning)", "share of footprints inside",
                               "drivable_share_min", "min"),
    "geometry.alignment": ("geometry", "depth edges coincide with image edges; time offset pooled per camera over "
                                       "the scenes, shift and zoom per scene (95 % CI)",
                           "share of the limit (time offset, edge score; dense: shift, zoom)", 1.0, "max"),
}


def new_checks(th: Thresholds) -> dict:
    """Fresh :class:`Check` accumulators for every catalogue entry, thresholds filled from ``th``."""
    out = {}
    for name, (level, what, figure, thr, sense) in CATALOG.items():
        value = getattr(th, thr) if isinstance(thr, str) else thr
        out[name] = Check(name=name, level=level, what=what, figure=figure, threshold=value, sense=sense)
    return out

"""Every threshold of ``gwdata validate``, in one place, per source kind (``meta.depth_kind``).

Two kinds exist: ``lidar`` (sparse depth projected from LiDAR sweeps: nuScenes, OpenScene/NAVSIM) and ``dense``
(rendered or estimated per-pixel depth: ParallelDomain, RealDriveSim). docs/validation.md lists each value with the
reason for it and the margin the clean synthetic conversions keep against it; change them here only.

Units: metres, seconds, radians, pixels of the stored image unless a name says otherwise. "rel" = relative
(a fraction of the quantity compared).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

DEPTH_KINDS = ("lidar", "dense")


@dataclass(frozen=True)
class Thresholds:
    # ---- schema
    rotation_orthonormal: float = 1e-6       # max |R R^T - I| and |det R - 1| of every stored rotation block
    pose_enc_quat_norm: float = 1e-5         # | |q| - 1 | of the stored float32 quaternions

    # ---- values: depth per available frame
    depth_density_min: float = 0.002         # share of pixels with depth
    depth_density_max: float = 1.0           # ... and at most this share
    depth_min_m: float = 0.1                 # smallest valid depth
    depth_median_min_m: float = 2.0          # median of the valid depths: mm / cm / inverse depth land far off
    depth_median_max_m: float = 150.0        # ... and at most this
    # ---- values: intrinsics
    fov_w_min_deg: float = 15.0              # horizontal field of view at least this
    fov_w_max_deg: float = 170.0             # ... and at most this
    aspect_tolerance: float = 0.05           # |fy / fx - 1|: square pixels up to 5 %
    principal_point_margin_px: float = 0.5   # inside [-0.5, W - 0.5] (pixel-centre convention)
    fov_vs_focal_rel: float = 1e-4           # pose_enc FoV against the focal lengths of ``intrinsics`` (float32)
    # ---- values: pose encoding and time
    pose_enc_translation_m: float = 1e-4     # decoded pose_enc against rel_pose (float32 storage of t)
    pose_enc_rotation_rad: float = 2e-5      # ... and its rotation, rad
    step_tolerance: float = 0.2              # |dt - step| / step between consecutive clip frames (the converter's)
    # ---- values: vehicle limits (finite differences of T_cur_ego at the clip step, and ego_status)
    speed_max: float = 70.0                  # m/s (250 km/h)
    accel_max: float = 12.0                  # m/s^2 (beyond 1.2 g)
    yaw_rate_max: float = 1.5                # rad/s
    tilt_step_max_rad: float = math.radians(5.0)   # roll/pitch change between adjacent frames
    # ---- values: camera mounting (T_ego_cam)
    camera_down_max_deg: float = 30.0        # angle between the camera's y axis and ego -z (cameras are upright)
    camera_height_min_m: float = 0.0         # camera above the ego origin (origins sit at most ~0.5 m above ground)
    camera_height_max_m: float = 4.0         # ... and at most this high

    # ---- warp consistency (frame t-1's point map through rel_pose into frame t)
    warp_inlier_rel: float = 0.05            # a point agrees when |z_warped - z_t| / z_t is below this
    warp_median_max: float = 0.02            # per clip: median relative residual
    warp_inlier_min: float = 0.6             # per clip: share of co-visible points that agree
    warp_min_points: int = 30                # fewer co-visible points in a transition: it counts as all outliers
    warp_edge_ratio: float = 1.05            # dense: bilinear interpolation never crosses a larger depth step
    warp_fit_rel: float = 0.02               # lidar: local plane fits of inverse depth with a larger RMS are refused
    warp_max_points: int = 1000              # per transition at most this many of frame t-1's points, an even stride

    # ---- chain consistency
    chain_translation_m: float = 1e-5        # rel_pose against inv(T_ego_cam_t) inv(T_cur_ego_t) T_cur_ego_t-1 T_ego_cam_t-1
    chain_rotation_rad: float = 1e-6         # ... and its rotation, rad
    trajectory_position_m: float = 0.02      # trajectory against T_cur_ego of the future frames
    trajectory_heading_rad: float = 2e-3     # (covers the zyx / pyquaternion heading conventions)
    velocity_abs: float = 0.5                # ego_status (vx, vy) against central differences of T_cur_ego, m/s
    velocity_rel: float = 0.1                # ... plus this share of the speed
    heading_min_chord_m: float = 2.0         # heading vs travel only over chords at least this long
    heading_residual_rad: float = math.radians(1.0)  # chord direction vs mean heading, after the lever-arm fit
    lever_arm_max_m: float = 4.0             # fitted ego-origin offset ahead of the rear axle must be plausible
    slope_max: float = 0.2                   # |dz| / |dxy| of a chord in the ego frame (20 % grade)

    # ---- drivable area (clips with a map): the ego footprint against the stored polygons
    drivable_share_min: float = 0.5          # per clip: share of its footprints (current + trajectory) inside;
                                             # below 1 a warning (drivers cut corners, park), below this a failure
                                             # (the synthetic world: 1.0; the map rotated 90 deg about the ego or
                                             # shifted 10 m sideways: 0-0.3 where the ego moves)
    drivable_front_m: float = 4.049          # the footprint about a rear-axle origin: nuPlan's Pacifica, the
    drivable_rear_m: float = 1.127           # vehicle of the only maps there are (gwmodel.score_targets scores
    drivable_half_width_m: float = 1.1485    # the same box)

    # ---- image-depth alignment (per scene and camera, accumulated over frames)
    align_depth_step: float = 0.1            # a depth edge: the neighbour is this much (relative) farther
    align_min_edge_points: int = 120         # fewer depth-edge points pooled for a camera: no verdict (warning)
    align_min_contrast: float = 1.3          # edge score at the best alignment (1.0 = edges land at random;
                                             # clean sparse 40-keyframe scenes 1.72-2.55, with
                                             # --lidar-sweeps 2 from 1.63; denser ones 1.9-2.7)
    align_min_contrast_narrow: float = 1.15  # the edge-score minimum below align_narrow_px (a downscaled image's
                                             # edges are softer: clean scenes 1.54-2.16 at 224 wide against
                                             # 1.72-2.55 at 518-528; the same margin over the floor)
    align_narrow_px: int = 400               # images narrower than this get align_min_contrast_narrow
    align_shift_max_px: float = 1.0          # |estimated shift| beyond this, with a CI excluding 0, fails
    align_zoom_max_px: float = 1.5           # |zoom| x W / 2 (displacement at the image border) beyond this fails
    align_min_width_px: int = 200            # narrower images get the estimates but no verdict (sub-pixel effects
                                             # of exact pixel-centre sampling dominate there)
    align_shift_grid_px: int = 3             # searched shifts: -3 .. 3 px in x (and y where estimated)
    align_estimate_y: bool = False           # lidar: scan-line edges are vertical structures, blind to y shifts
    align_zoom_grid: tuple = (-0.04, 0.04, 0.005)  # searched zooms (start, stop, step)
    align_time_grid: tuple = (-0.1, 0.1, 0.005)   # searched depth-after-image time offsets, s
    align_time_max_s: float = 0.015          # |estimated time offset| beyond this, scoring higher than offset 0
                                             # in align_time_beat_share of the bootstrap draws, fails (lidar:
                                             # clean sparse scenes within 8.9 ms over 5 options x 10 seeds)
    align_time_beat_share: float = 0.95      # one-sided: the estimate beats "no offset" in this share of draws
    align_time_blur_px: float = 0.0          # Gaussian sigma of the gradient the time curve samples, pixels
    align_time_blur_width: float = 0.0039    # plus this share of the image width (lidar: a scan-line edge
                                             # lies anywhere between two returns, ~0.5 % of the width apart;
                                             # 0.7-4 px measured at 518 wide, 2 px least biased)
    align_frame_share: int = 1               # score every n-th stored frame (by token hash)
    align_mover_margin_m: float = 2.5        # lidar: depth-edge points within this of a moving road user's box
                                             # leave both alignment curves, since the time model is the camera's
                                             # own motion (dense depth, rendered at its image's instant, keeps
                                             # them). Merged sweeps smear a mover by its travel between them
                                             # (1.7 m at 10 m/s for the synthetic rig's 167 ms): 1 m on the time
                                             # curve alone left --lidar-sweeps 2 with 2 warnings in 10 clean
                                             # seeds, 2.5 m on both none, with the one-sweep figures unchanged
    align_mover_speed_mps: float = 0.5       # lidar: a box faster than this between adjacent box times moves
    align_judge_shift_zoom: bool = False     # lidar: shift/zoom are reported only (moving agents and few edges
                                             # leave false peaks); the time offset is judged

    # ---- warnings: a figure this close to its threshold (share of the threshold) is a warning
    near_threshold: float = 0.8              # a figure past this share of its threshold warns


_LIDAR = Thresholds()
_DENSE = replace(
    _LIDAR,
    depth_density_min=0.3,                   # dense depth covers everything but the sky
    depth_min_m=0.05,
    depth_median_min_m=1.0,
    depth_median_max_m=250.0,
    warp_inlier_rel=0.02,
    warp_median_max=0.01,
    warp_inlier_min=0.7,
    warp_min_points=200,
    warp_max_points=20000,                   # the ~10000-pixel grid decides
    align_min_edge_points=500,
    align_min_contrast=1.6,                  # clean dense data 2.6
    align_min_contrast_narrow=1.6,
    align_shift_max_px=0.5,
    align_zoom_max_px=0.75,
    align_estimate_y=True,
    align_shift_grid_px=2,                   # dense edges are exact: a smaller grid, and beyond it is a failure
    align_zoom_grid=(-0.02, 0.02, 0.005),
    align_time_max_s=0.010,
    align_time_blur_px=1.0,                  # dense edges are exact to the pixel
    align_time_blur_width=0.0,
    align_frame_share=2,                     # dense frames carry thousands of edge points: half of them suffice
    align_judge_shift_zoom=True,
)

BY_KIND = {"lidar": _LIDAR, "dense": _DENSE}


def thresholds_for(depth_kind: str) -> Thresholds:
    """The thresholds of a source kind; an unknown kind gets the lenient sparse (``lidar``) set."""
    return BY_KIND.get(depth_kind, _LIDAR)


def as_table() -> list:
    """[(name, lidar value, dense value)] of every threshold, for the report and docs/validation.md."""
    return [(f.name, getattr(_LIDAR, f.name), getattr(_DENSE, f.name)) for f in fields(Thresholds)]

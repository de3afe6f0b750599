"""Entity paths of a ``gwdata view`` recording, and the conversions between gwdata's and Rerun's conventions.

Every clip has its own subtree, so clips that share frames never collide::

    /clips/<key>                          the clip's own frame: its current ego frame (FLU), as T_cur_ego defines it
      truth/frames/<t>                    frame t's camera: Transform3D T_cur_cam (= T_cur_ego[t] T_ego_cam[t]) and
                                          Pinhole (OpenCV axes, Rerun's pixel convention, see below)
      truth/frames/<t>/image              the stored JPEG (EncodedImage, passed through)
      truth/frames/<t>/depth              the stored depth (DepthImage, uint16 in 1/256 m, meter = 256)
      truth/ego_path                      the clip's ego positions (LineStrips3D), past and future frames
      truth/trajectory                    the future trajectory (x, y, heading) as a line and points
      truth/ego                           the ego footprint (Boxes3D) at the current pose
      truth/agents                        agent boxes at the current frame (Boxes3D, labelled with their category)
      truth/agent_tracks                  each agent's box centres over the 9 box times (LineStrips3D)
      truth/ego_status/<name>             the ego status entries as scalars
      availability                        a TextLog line for every frame or field flagged unavailable
      model/...                           a checkpoint's predictions (gwdata.view.predictor), same layout

Each per-frame entity is logged at its frame's time on the ``frame`` (index in the clip) and ``time`` (the
frame's timestamp) timelines, so the viewer adds frames as the time cursor moves and shows every frame's point
map fused at the end of the clip.

Pixel convention. gwdata treats integer pixel coordinates as pixel centres (docs/conventions.md: pixel (0, 0)
covers [-0.5, 0.5]^2). Rerun's image space puts pixel (0, 0) over [0, 1]^2: an image is drawn as a rectangle
from (0, 0) to (W, H), and ``rr.Pinhole(width=W, height=H, focal_length=f)`` puts the principal point at the
image centre (W/2, H/2). A K that is exact under gwdata's convention is therefore logged with its principal
point moved by +0.5 px in x and y (:func:`rerun_intrinsics`); unprojecting Rerun pixel coordinate ``u + 0.5`` with
the logged K gives gwdata's ray of pixel u. (Rerun 0.47's depth-cloud shader unprojects integer texel indices
without that half pixel, so the viewer draws each depth point half a pixel towards the top-left of where the image
shows it; the logged numbers are exact, the drawing is Rerun's.)
"""

from __future__ import annotations

import numpy as np

#: gwdata pixel centre u sits at Rerun image coordinate u + PIXEL_CENTRE_OFFSET
PIXEL_CENTRE_OFFSET = 0.5

# The clips carry no ego dimensions. The footprint drawn is nuPlan's Chrysler Pacifica box, the one the planning
# metrics place (gwmodel/score_targets.py, which gwdata does not import): width 2 x 1.1485 m, rear axle to front
# bumper 4.049 m, to rear bumper 1.127 m; its centre lies 1.461 m ahead of a rear-axle origin and at a box-centre
# origin (meta.ego_origin, docs/conventions.md). Its height is not used there; 1.777 m is nuPlan's.
EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT = 4.049 + 1.127, 2 * 1.1485, 1.777
_ORIGIN_TO_CENTRE = {"rear_axle": 4.049 - (4.049 + 1.127) / 2, "rear_axle_ground": 4.049 - (4.049 + 1.127) / 2,
                     "box_bottom_centre": 0.0}
# how far above the ego origin the box centre lies: origins on the ground put the box on the ground; a rear-axle
# origin (OpenScene) sits at axle height, unknown here, so the box is drawn centred on it (unverified)
_ORIGIN_TO_CENTRE_Z = {"rear_axle": 0.0, "rear_axle_ground": EGO_HEIGHT / 2, "box_bottom_centre": EGO_HEIGHT / 2}


def clip_root(key: str) -> str:
    return f"/clips/{key}"


def frame_path(key: str, t: int, kind: str = "truth") -> str:
    return f"/clips/{key}/{kind}/frames/{t}"


def future_path(key: str, k: int) -> str:
    """The model's future-depth frame k (k = 0 is the first frame after the current one)."""
    return f"/clips/{key}/model/future/{k}"


def rerun_intrinsics(K) -> np.ndarray:
    """gwdata K (pixel centres at integers) -> the K Rerun's Pinhole expects (pixel corners at integers)."""
    out = np.array(K, np.float64, copy=True)
    out[0, 2] += PIXEL_CENTRE_OFFSET
    out[1, 2] += PIXEL_CENTRE_OFFSET
    return out


def gwdata_intrinsics(K_rerun) -> np.ndarray:
    """Inverse of :func:`rerun_intrinsics`."""
    out = np.array(K_rerun, np.float64, copy=True)
    out[0, 2] -= PIXEL_CENTRE_OFFSET
    out[1, 2] -= PIXEL_CENTRE_OFFSET
    return out


def ego_footprint(ego_origin: str) -> tuple:
    """(centre (3,), size (3,)) of the ego box in the ego frame (FLU) of a clip with ``meta.ego_origin``."""
    dx = _ORIGIN_TO_CENTRE.get(ego_origin, 0.0)
    dz = _ORIGIN_TO_CENTRE_Z.get(ego_origin, 0.0)
    return np.array([dx, 0.0, dz]), np.array([EGO_LENGTH, EGO_WIDTH, EGO_HEIGHT])


def yaw_quaternion_xyzw(yaw) -> np.ndarray:
    """(..., ) yaw about +z (FLU, counter-clockwise) -> (..., 4) quaternions [x, y, z, w]."""
    yaw = np.asarray(yaw, np.float64)
    z = np.zeros_like(yaw)
    return np.stack([z, z, np.sin(yaw / 2), np.cos(yaw / 2)], axis=-1)

"""Expected clip geometry from the synthetic World's closed-form truth, written independently of gwdata.geometry.

Converter tests compare against these instead of the converters' own functions (relative_poses,
trajectory_from_poses, ego_motion_from_poses), so a bug shared by the code and its check cannot hide.
Conventions as in docs/conventions.md: T_a_b maps b -> a; trajectories are NAVSIM (x, y, heading) in the
current ego frame, heading in (-pi, pi].
"""

import numpy as np


def rel_pose_truth(T_world_cam) -> np.ndarray:
    """(F, 4, 4): out[0] = I, out[t] = T_cam_t <- cam_{t-1} = inv(T_world_cam[t]) @ T_world_cam[t-1]."""
    T = np.asarray(T_world_cam, np.float64)
    out = np.repeat(np.eye(4)[None], len(T), axis=0)
    out[1:] = np.linalg.inv(T[1:]) @ T[:-1]
    return out


def cur_ego_truth(T_world_ego, cur: int) -> np.ndarray:
    """(F, 4, 4): every frame's ego pose in the current frame's ego coordinates."""
    T = np.asarray(T_world_ego, np.float64)
    return np.linalg.inv(T[cur]) @ T


def trajectory_truth(world, t_cur: float, t_fut, T_ego_origin=None) -> np.ndarray:
    """(P, 3) future (x, y, heading) of the ego origin in the current ego frame, from the World's closed form.

    Positions are the World's ego poses (optionally moved to another ego origin by ``T_ego_origin``, e.g. PD's
    box-bottom centre); headings are the route's exact heading ``ego_state(t)["yaw"]`` (the tilt of roll/pitch
    does not change the ZYX yaw).
    """
    t_fut = np.asarray(t_fut, np.float64)
    offset = np.eye(4) if T_ego_origin is None else np.asarray(T_ego_origin, np.float64)
    xy0 = (world.T_world_ego(t_cur) @ offset)[:2, 3]
    xy = (world.T_world_ego(t_fut) @ offset)[:, :2, 3]
    yaw0 = world.ego_state(t_cur)["yaw"]
    yaw = np.asarray(world.ego_state(t_fut)["yaw"], np.float64)
    d = xy - xy0
    c, s = np.cos(yaw0), np.sin(yaw0)
    heading = np.angle(np.exp(1j * (yaw - yaw0)))  # wrapped to (-pi, pi]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], heading], axis=1)


def rot_angle(R_a, R_b) -> np.ndarray:
    """Angle (rad) of R_a^T R_b for rotation stacks (..., 3, 3), from |R - I|_F = 2 sqrt(2) sin(angle / 2): exact
    near zero, where arccos of the trace would round to multiples of ~1e-8."""
    R = np.swapaxes(np.asarray(R_a, np.float64), -1, -2) @ np.asarray(R_b, np.float64)
    n = np.linalg.norm(R - np.eye(3), axis=(-2, -1))
    return 2 * np.arcsin(np.clip(n / (2 * np.sqrt(2)), 0, 1))

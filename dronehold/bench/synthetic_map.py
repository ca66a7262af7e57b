"""Synthetic mapping problems with known truth, for the mapper's tests and benchmarks.

`ba_problem` builds a bundle-adjustment problem (cameras on a short sideways
path looking at a box of points, noisy observations, optional outliers) and
returns the truth next to it; `bench.local_ba_timings` and the BA tests use it.
`room_sequence` renders the simulator's room scene (`dronehold.sim.render`) along
a trajectory, for end-to-end accuracy tests of the mapper and `dronehold vo`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dronehold.geometry import T_world_from_cam, invert, se3_exp
from dronehold.vision.ba import BAProblem


@dataclass
class SyntheticBA:
    problem: BAProblem              # perturbed start
    T_cam_from_map_true: np.ndarray
    points_true: np.ndarray
    outlier_mask: np.ndarray        # (M,) observations made wrong on purpose


def ba_problem(n_cams: int = 10, n_points: int = 800, noise_px: float = 0.5, focal_px: float = 500.0,
               outlier_fraction: float = 0.0, pose_noise: float = 0.02, point_noise: float = 0.05,
               n_fixed: int = 1, seed: int = 0) -> SyntheticBA:
    rng = np.random.default_rng(seed)
    X = rng.uniform([-2.0, -1.0, 3.0], [2.0, 1.0, 6.0], (n_points, 3))
    T = np.empty((n_cams, 4, 4))
    for i in range(n_cams):
        T_map_from_cam = se3_exp(np.r_[0.1 * i, 0.02 * np.sin(i), 0.0, rng.normal(0.0, 0.02, 3)])
        T[i] = invert(T_map_from_cam)
    cam, pt, xy = [], [], []
    for c in range(n_cams):
        P = X @ T[c, :3, :3].T + T[c, :3, 3]
        seen = np.flatnonzero(rng.random(n_points) < 0.7)
        cam.append(np.full(len(seen), c))
        pt.append(seen)
        xy.append(P[seen, :2] / P[seen, 2:3] + rng.normal(0.0, noise_px / focal_px, (len(seen), 2)))
    cam_a, pt_a, xy_a = np.concatenate(cam), np.concatenate(pt), np.concatenate(xy)
    outliers = rng.random(len(cam_a)) < outlier_fraction
    xy_a[outliers] += rng.uniform(-0.1, 0.1, (int(outliers.sum()), 2))
    T_start = T.copy()
    for c in range(n_fixed, n_cams):
        T_start[c] = se3_exp(np.r_[rng.normal(0.0, pose_noise, 3), rng.normal(0.0, pose_noise / 2, 3)]) @ T[c]
    X_start = X + rng.normal(0.0, point_noise, X.shape)
    fixed = np.zeros(n_cams, bool)
    fixed[:n_fixed] = True
    prob = BAProblem(T_start, X_start, cam_a, pt_a, xy_a, fixed, focal_px)
    return SyntheticBA(prob, T, X, outliers)


def hover_pose(x_m: float, y_m: float = 0.0, z_m: float = 1.0, yaw_deg: float = 0.0, offset_m: float = 0.2) -> np.ndarray:
    """T_world_from_cam of a level drone at (x, y, z) with the given yaw."""
    return T_world_from_cam(np.array([x_m, y_m, z_m]), 0.0, 0.0, np.radians(yaw_deg), offset_m)


def room_flight(duration_s: float = 5.0, fps: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """A test flight in the room: hover, slide 10 cm right (the init move), then
    sideways and up-down excursions of about +-0.3 m, then hover.
    Returns (times (N,), T_world_from_cam (N,4,4))."""
    t = np.arange(int(round(duration_s * fps))) / fps
    t_move = 0.7                                   # the init slide is over by then
    poses = []
    for ti in t:
        a = min(ti / 0.5, 1.0)
        x = 0.1 * a * a * (3.0 - 2.0 * a)          # smooth 10 cm slide to the right
        z, yaw = 1.0, 0.0
        if ti > t_move:
            u = min((ti - t_move) / max(duration_s - t_move - 0.5, 1e-9), 1.0)
            x += 0.25 * np.sin(2 * np.pi * u)
            z += 0.15 * np.sin(4 * np.pi * u)
            yaw = 3.0 * np.sin(2 * np.pi * u)
        poses.append(hover_pose(x, 0.0, z, yaw))
    return t, np.array(poses)

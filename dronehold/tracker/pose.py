"""Robust camera pose from 2-D/3-D matches: iteratively re-weighted Gauss-Newton on SE(3).

Residuals are reprojection errors in level-0 pixels of the distorted image (where
the matches were measured, so the noise is isotropic there; undistorted
coordinates would inflate the noise of the strongly distorted edges), divided by
the match's pyramid scale 2^level (a match at level 3 is 8x less precise). The
chain rule goes through the plumb-bob distortion (`projection_jacobian`).
The pose is T_cam_from_map, updated on the left:

    T <- se3_exp(delta) @ T,   delta = (v, w),  dX_cam/dv = I,  dX_cam/dw = -[X_cam]x

Each iteration re-estimates the Tukey sigma on the current residual norms
(`mestimator`) and solves the weighted, slightly damped normal equations. The
covariance is the inverse Gauss-Newton information times the weighted residual
variance, returned for T_map_from_cam in the map frame (tx ty tz rx ry rz) —
the order `VisualPose.covariance` documents. Called by the tracker twice per
frame (coarse and fine stages).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dronehold.geometry import se3_exp
from dronehold.tracker.mestimator import tukey_sigma, tukey_weights

MIN_POINTS = 6
# stop when a step moves the image less than this (noise: >= 0.4 px). Measured against
# the fully converged IRLS optimum (60 iterations): 0.02 px leaves the pose within 0.15
# sigma of it on the tracker bench (3.6 iterations). 0.05 px saved 0.7 iterations
# (~0.1 ms bench, ~0.35 ms on a replayed flight) within 0.25 sigma, but moved
# `dronehold vo`'s room ATE from 0.60 to 0.64 cm, so it stays 0.02. A test on the RMS
# image motion of the step stops 1-2 iterations earlier still, but several sigma away
# along the weak translation/rotation direction: not used.
CONVERGED_PX = 0.02


@dataclass
class PoseResult:
    T_cam_from_map: np.ndarray     # refined pose (4x4)
    covariance_map: np.ndarray     # 6x6, of T_map_from_cam: camera centre (map units) and rotation (rad), map frame
    weights: np.ndarray            # final Tukey weight per match (0 = rejected as outlier)
    sigma_px: float                # final robust residual scale, level-0 pixels
    iterations: int


def orthonormalised(T: np.ndarray) -> np.ndarray:
    """T with its rotation snapped back onto SO(3) (SVD). Chained products of poses
    (the motion model) otherwise amplify rounding errors frame after frame."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = np.array(T, float, copy=True)
    out[:3, :3] = R
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def projection_jacobian(camera, X_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) of camera-frame points and d(pixel)/d(X_cam) (N, 2, 3), distortion included."""
    Xc = np.asarray(X_cam, float)
    z = np.where(Xc[:, 2] > 1e-6, Xc[:, 2], 1e-6)
    x, y = Xc[:, 0] / z, Xc[:, 1] / z
    k1, k2, k3, p1, p2 = camera.k1, camera.k2, camera.k3, camera.p1, camera.p2
    r2 = x * x + y * y
    rad = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    drad = k1 + r2 * (2.0 * k2 + 3.0 * r2 * k3)          # d rad / d r2
    xd = x * rad + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * rad + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    # d(distorted)/d(x, y), scaled by the focal lengths: [[a, b], [b', c]]
    two_drad = 2.0 * drad
    b_ = x * y * two_drad + 2.0 * p1 * x + 2.0 * p2 * y
    iz = 1.0 / z
    a_ = (rad + x * x * two_drad + 2.0 * p1 * y + 6.0 * p2 * x) * (camera.fx * iz)
    c_ = (rad + y * y * two_drad + 6.0 * p1 * y + 2.0 * p2 * x) * (camera.fy * iz)
    b0 = b_ * (camera.fx * iz)
    b1 = b_ * (camera.fy * iz)
    # chain with d(x, y)/d(X_cam) = [[1/z, 0, -x/z], [0, 1/z, -y/z]], written out
    # (the 1/z is already in a_, b0, b1, c_); one (N, 6) stack instead of strided writes
    J = np.stack([a_, b0, -(a_ * x + b0 * y), b1, c_, -(b1 * x + c_ * y)], axis=1).reshape(-1, 2, 3)
    uv = np.stack([camera.fx * xd + camera.cx, camera.fy * yd + camera.cy], axis=-1)
    return uv, J


def pose_jacobian(Xc: np.ndarray, Jp: np.ndarray, inv_scale: np.ndarray) -> np.ndarray:
    """(2N, 6) d(residual)/d(delta) from d(pixel)/d(X_cam) Jp (N, 2, 3): the chain with
    dX_cam/d(delta) = [I, -[X_cam]x], whose rotation columns are cross(X_cam, j) for a
    row j of Jp, scaled by the matches' 1/2^level. One (N, 2, 6) block written by
    column slices (a dozen numpy calls on (N, 2) arrays; np.cross costs more)."""
    n = len(Xc)
    J = np.empty((n, 2, 6))
    Js = Jp * inv_scale[:, None, None]
    J[:, :, :3] = Js
    ja, jb, jc = Js[:, :, 0], Js[:, :, 1], Js[:, :, 2]        # (N, 2) each
    x_, y_, z_ = Xc[:, 0, None], Xc[:, 1, None], Xc[:, 2, None]
    J[:, :, 3] = y_ * jc - z_ * jb
    J[:, :, 4] = z_ * ja - x_ * jc
    J[:, :, 5] = x_ * jb - y_ * ja
    return J.reshape(2 * n, 6)


def optimise_pose(camera, T_cam_from_map: np.ndarray, X_map: np.ndarray, uv_obs: np.ndarray,
                  levels: np.ndarray | None = None, iterations: int = 10, sigma_min_px: float = 0.4,
                  damping: float = 0.0) -> PoseResult:
    """Refine T_cam_from_map so the points X_map (N, 3) project onto uv_obs (N, 2, level-0
    pixels). levels (N,) are the pyramid levels the matches were found at. Needs
    >= MIN_POINTS matches."""
    X = np.asarray(X_map, float).reshape(-1, 3)
    n = len(X)
    if n < MIN_POINTS:
        raise ValueError(f"pose optimisation needs at least {MIN_POINTS} matches, got {n}")
    uv_obs = np.asarray(uv_obs, float).reshape(-1, 2)
    lv = np.zeros(n) if levels is None else np.asarray(levels, float)
    inv_scale = np.power(0.5, lv)                      # 1 / 2^level
    T = orthonormalised(np.asarray(T_cam_from_map, float))
    w = np.ones(n)
    sigma = sigma_min_px
    H = np.eye(6)
    it = 0
    eye6 = np.eye(6)

    def evaluate(T_):
        # camera-frame points, residuals (level pixels) and d(pixel)/d(X_cam) at pose T_
        Xc_ = X @ T_[:3, :3].T + T_[:3, 3]
        pred_, Jp_ = projection_jacobian(camera, Xc_)
        r_ = (pred_ - uv_obs) * inv_scale[:, None]
        if not np.isfinite(r_).all():
            r_ = np.nan_to_num(r_, nan=1e6, posinf=1e6, neginf=-1e6)
        return Xc_, r_, Jp_

    Xc, r, Jp = evaluate(T)
    r2 = (r * r).sum(axis=1)
    fx = float(max(camera.fx, camera.fy))
    depth = float(np.median(np.abs(Xc[:, 2]))) + 1e-9

    def step_px(delta_):
        # image motion of a step: rotation plus translation at the median depth
        return fx * (np.abs(delta_[3:]).max() + np.abs(delta_[:3]).max() / depth)

    for it in range(1, iterations + 1):
        front = Xc[:, 2] > 1e-6
        rn = np.sqrt(r2)
        sigma = tukey_sigma(rn[front], sigma_min_px)
        w = tukey_weights(rn, sigma) * front
        if w.sum() < MIN_POINTS * 0.5:
            break
        J2 = pose_jacobian(Xc, Jp, inv_scale)
        Jw2 = J2 * np.repeat(w, 2)[:, None]
        H = Jw2.T @ J2
        g = Jw2.T @ r.reshape(-1)
        # Gauss-Newton step; Levenberg-Marquardt damping only when the step does not
        # lower the weighted cost (damping always would crawl along the weak
        # translation/rotation direction of a far, nearly planar scene). The accepted
        # evaluation is reused by the next iteration.
        cost0 = float(w @ r2)
        lam = damping
        accepted = False
        delta = np.zeros(6)
        ridge = 1e-9 * np.trace(H) * eye6
        for _ in range(4):
            Hd = H + ridge + (lam * np.diag(np.diag(H)) if lam > 0.0 else 0.0)
            try:
                delta = -np.linalg.solve(Hd, g)
            except np.linalg.LinAlgError:
                break
            # converged when the step moves the image by less than CONVERGED_PX (rotation
            # plus translation at the median depth): a threshold in map units would ask
            # ~0.001 px of the translation in a map whose units are several scene depths,
            # and iterate to the cap along the weak translation/rotation direction. Such a
            # step is taken without evaluating the new pose (it cannot change the
            # cost measurably; the covariance uses the residuals before it)
            if lam == 0.0 and step_px(delta) < CONVERGED_PX:
                T = se3_exp(delta) @ T
                break
            T_new = se3_exp(delta) @ T
            Xc_n, r_n, Jp_n = evaluate(T_new)
            r2_n = (r_n * r_n).sum(axis=1)
            if float(w @ r2_n) <= cost0 * (1.0 + 1e-9):
                T, Xc, r, Jp, r2 = T_new, Xc_n, r_n, Jp_n, r2_n
                accepted = True
                break
            lam = max(lam * 10.0, 1e-3)
        if not accepted or step_px(delta) < CONVERGED_PX:
            break
    # covariance: inverse information, scaled by the weighted residual variance (>= 0.5 px)
    r2 = np.where(r2 < 1e10, r2, 0.0)
    dof = max(2.0 * w.sum() - 6.0, 1.0)
    var = max(float(w @ r2) / dof, 0.25)
    try:
        cov_cam = np.linalg.inv(H + 1e-9 * eye6) * var
    except np.linalg.LinAlgError:
        cov_cam = np.eye(6) * 1e3
    # left perturbation of T_cam_from_map by delta == T_map_from_cam moved by -R_map_from_cam (v, w)
    R_mc = T[:3, :3].T
    G = np.zeros((6, 6))
    G[:3, :3] = R_mc
    G[3:, 3:] = R_mc
    cov_map = G @ cov_cam @ G.T
    T = orthonormalised(T)
    return PoseResult(T, 0.5 * (cov_map + cov_map.T), w, float(sigma), it)

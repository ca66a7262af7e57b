"""Similarity (Sim(3)) alignment of two point sets and the trajectory error it yields.

Used to score visual odometry against ground truth: a monocular map is only
defined up to rotation, translation and scale, so an estimated trajectory is
first aligned to the true one with Umeyama's closed-form least-squares
similarity, then the absolute trajectory error (ATE) is the RMS of the
remaining position differences. Called by the mapper's accuracy tests,
`dronehold vo` (when ground truth is supplied) and bundle-adjustment tests
(structure recovered "up to gauge").
"""

from __future__ import annotations

import numpy as np

from dronehold.errors import DroneholdError


def umeyama_sim3(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising sum |dst_i - (s R src_i + t)|^2 over N >= 3 points (N,3).

    Umeyama 1991: with centred sets and the SVD of their cross-covariance
    Sigma = U D V^T, R = U S V^T (S fixes a reflection), s = tr(D S) / var(src)."""
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise DroneholdError(f"umeyama_sim3 needs two (N,3) arrays of the same shape, got {src.shape} and {dst.shape}")
    if len(src) < 3:
        raise DroneholdError(f"umeyama_sim3 needs at least 3 points, got {len(src)}")
    mu_src, mu_dst = src.mean(axis=0), dst.mean(axis=0)
    a, b = src - mu_src, dst - mu_dst
    var_src = float((a * a).sum() / len(src))
    if var_src < 1e-18:
        raise DroneholdError("umeyama_sim3: the source points are all the same point")
    sigma = b.T @ a / len(src)
    U, D, Vt = np.linalg.svd(sigma)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    s = float(np.trace(np.diag(D) @ S) / var_src) if with_scale else 1.0
    t = mu_dst - s * R @ mu_src
    return s, R, t


def ate_rmse(estimated_xyz: np.ndarray, true_xyz: np.ndarray, with_scale: bool = True) -> float:
    """RMS position error after aligning `estimated_xyz` onto `true_xyz` (same units as true)."""
    s, R, t = umeyama_sim3(estimated_xyz, true_xyz, with_scale)
    aligned = s * np.asarray(estimated_xyz, float) @ R.T + t
    return float(np.sqrt(np.mean(np.sum((aligned - true_xyz) ** 2, axis=1))))


def path_length(xyz: np.ndarray) -> float:
    """Length of the polyline through the positions (N,3)."""
    xyz = np.asarray(xyz, float)
    return float(np.sum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))) if len(xyz) > 1 else 0.0

"""Bundle adjustment: keyframe poses and map points refined jointly (Levenberg-Marquardt).

The mapper (`dronehold.mapper.mapper.MapMaker`) builds a `BAProblem` from its map —
local (the newest keyframe and its nearest neighbours free, the other keyframes
that see their points fixed) after each keyframe, global (every keyframe but the
first free) when idle — and hands it to a `BundleAdjuster`, then writes the
refined poses and points back. Nothing here knows about messages or images.

Model. Observation k of point p in camera c, in undistorted normalised image
coordinates x_k (the camera's distortion is removed once, when the observation
is made), pyramid level scale s_k = 2**level:

    P = R_c X_p + t_c                     (T_cam_from_map of camera c)
    r_k = (f / s_k) (P_xy / P_z - x_k)     (pixels at level 0, per level noise)

Cost: sum of Tukey's biweight rho(|r_k|) with sigma = 1.4826 * median |r| (at
least `min_sigma_px`), c = 4.6851 (PTAM's M-estimator). Camera updates are left
multiplicative, T <- exp(xi) T with xi = (v, w); point updates additive.

Solver: each iteration linearises, weights by Tukey (iteratively re-weighted
least squares), and solves the damped normal equations by the Schur complement
on the point blocks (all 3x3, block diagonal), so the dense system is only
6 x (free cameras). Accumulations use `np.bincount`, so the cost is linear in
observations plus quadratic in observations-per-point.

Interruptible: `step()` does one iteration (the stage runs global BA one slice
per tick); `run(should_stop)` checks the callback between iterations and stops
early (a new keyframe aborts global BA).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from dronehold.errors import DroneholdError
from dronehold.geometry import se3_exp

TUKEY_C = 4.6851
PAIR_CHUNK = 100_000        # observation pairs per Schur-complement accumulation step
SIGMA_FROM_MEDIAN = 1.4826


@dataclass
class BAProblem:
    T_cam_from_map: np.ndarray      # (Nc, 4, 4) camera poses; refined in place by the adjuster's copy
    points_xyz: np.ndarray          # (Np, 3) map points
    obs_cam: np.ndarray             # (M,) camera index of each observation
    obs_point: np.ndarray           # (M,) point index of each observation
    obs_xy: np.ndarray              # (M, 2) undistorted normalised image coordinates
    fixed_cams: np.ndarray          # (Nc,) True = pose held constant (gauge / local window)
    focal_px: float = 500.0         # turns normalised residuals into pixels
    obs_scale: np.ndarray | None = None   # (M,) 2**level of each observation (None = all level 0)

    def validate(self) -> None:
        Nc, Np, M = len(self.T_cam_from_map), len(self.points_xyz), len(self.obs_cam)
        if self.T_cam_from_map.shape != (Nc, 4, 4) or self.points_xyz.shape != (Np, 3):
            raise DroneholdError("BAProblem: poses must be (N,4,4) and points (N,3)")
        if len(self.obs_point) != M or self.obs_xy.shape != (M, 2):
            raise DroneholdError("BAProblem: observation arrays must be parallel")
        if M and (self.obs_cam.min() < 0 or self.obs_cam.max() >= Nc or self.obs_point.min() < 0 or self.obs_point.max() >= Np):
            raise DroneholdError("BAProblem: an observation refers to a missing camera or point")
        if len(self.fixed_cams) != Nc:
            raise DroneholdError("BAProblem: fixed_cams must have one entry per camera")


@dataclass
class BAResult:
    iterations: int = 0
    initial_rms_px: float = 0.0     # RMS of inlier residuals before (Tukey weight > 0)
    final_rms_px: float = 0.0
    initial_cost: float = 0.0       # robust cost (with the first iteration's sigma)
    final_cost: float = 0.0
    converged: bool = False
    aborted: bool = False
    outliers: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))   # (M,) Tukey weight 0 at the end


def tukey_weights(e: np.ndarray, sigma: float) -> np.ndarray:
    """IRLS weights of Tukey's biweight for residual norms e."""
    u2 = (e / (TUKEY_C * sigma)) ** 2
    return np.where(u2 < 1.0, (1.0 - u2) ** 2, 0.0)


def tukey_cost(e: np.ndarray, sigma: float) -> float:
    c2 = (TUKEY_C * sigma) ** 2
    u2 = np.minimum(e * e / c2, 1.0)
    return float(np.sum(c2 / 6.0 * (1.0 - (1.0 - u2) ** 3)))


class BundleAdjuster:
    """Levenberg-Marquardt over a `BAProblem` (the problem's arrays are copied)."""

    def __init__(self, problem: BAProblem, max_iterations: int = 20, min_sigma_px: float = 0.4,
                 min_step: float = 1e-7) -> None:
        problem.validate()
        self.T = np.array(problem.T_cam_from_map, float)
        self.X = np.array(problem.points_xyz, float)
        self.cam = np.asarray(problem.obs_cam, np.int64)
        self.pt = np.asarray(problem.obs_point, np.int64)
        self.xy = np.asarray(problem.obs_xy, float)
        self.fixed = np.asarray(problem.fixed_cams, bool)
        self.f = float(problem.focal_px)
        self.obs_scale = np.ones(len(self.cam)) if problem.obs_scale is None else np.asarray(problem.obs_scale, float)
        self.max_iterations = int(max_iterations)
        self.min_sigma_px = float(min_sigma_px)
        self.min_step = float(min_step)
        # free camera numbering for the reduced system
        self.free_index = np.full(len(self.T), -1, np.int64)
        free = np.flatnonzero(~self.fixed)
        self.free_index[free] = np.arange(len(free))
        self.n_free = len(free)
        # observations of free cameras: only these carry camera Jacobians
        self.fo = np.flatnonzero(self.free_index[self.cam] >= 0)
        self.fo_cam = self.free_index[self.cam[self.fo]]
        self.fo_pt = self.pt[self.fo]
        self.lam = 1e-3
        self.result = BAResult()
        self.done = len(self.cam) == 0
        self._sort_by_point()

    # -------------------------------------------------------------- residuals
    def _sort_by_point(self) -> None:
        # observation pairs sharing a point (both cameras free) fill the Schur complement
        k = np.flatnonzero(self.free_index[self.cam] >= 0)
        order = k[np.argsort(self.pt[k], kind="stable")]
        pts = self.pt[order]
        if len(order) == 0:
            self.pair_a = self.pair_b = self.pair_block = np.zeros(0, np.int64)
            return
        starts = np.r_[0, np.flatnonzero(np.diff(pts)) + 1]
        counts = np.diff(np.r_[starts, len(order)])
        group_start = np.repeat(starts, counts)           # for each sorted obs, its group's start
        group_count = np.repeat(counts, counts)
        a = np.repeat(np.arange(len(order)), group_count)
        offs = np.arange(len(a)) - np.repeat(np.cumsum(group_count) - group_count, group_count)
        b = np.repeat(group_start, group_count) + offs
        pa, pb = order[a], order[b]
        # S is symmetric: keep the upper block triangle (a point has one observation per
        # camera, so equal cameras means the same observation), sorted by block
        fa, fb = self.free_index[self.cam[pa]], self.free_index[self.cam[pb]]
        upper = fa <= fb
        pa, pb, fa, fb = pa[upper], pb[upper], fa[upper], fb[upper]
        blk = fa * self.n_free + fb
        srt = np.argsort(blk, kind="stable")
        to_free = np.full(len(self.cam), -1, np.int64)
        to_free[self.fo] = np.arange(len(self.fo))
        self.pair_a, self.pair_b, self.pair_block = to_free[pa[srt]], to_free[pb[srt]], blk[srt]

    def _residuals(self, T: np.ndarray, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Camera-frame points P (M,3), residuals r (M,2) in pixels, valid (in front) mask."""
        R = T[self.cam, :3, :3]
        P = np.einsum("mij,mj->mi", R, X[self.pt], optimize=True) + T[self.cam, :3, 3]
        z = P[:, 2]
        valid = z > 1e-6
        zs = np.where(valid, z, 1.0)
        proj = P[:, :2] / zs[:, None]
        r = (self.f / self.obs_scale)[:, None] * (proj - self.xy)
        r[~valid] = 1e6     # behind the camera: an outlier for Tukey
        return P, r, valid

    def _sigma(self, e: np.ndarray) -> float:
        return max(SIGMA_FROM_MEDIAN * float(np.median(e)), self.min_sigma_px)

    def residual_rms_px(self) -> float:
        """RMS of all residuals in front of the cameras (no robust weighting)."""
        _, r, valid = self._residuals(self.T, self.X)
        return float(np.sqrt(np.mean(np.sum(r[valid] ** 2, axis=1)))) if valid.any() else 0.0

    # -------------------------------------------------------------- one iteration
    def step(self) -> bool:
        """One LM iteration (re-linearise, re-weight, solve; retry with more damping
        until the robust cost drops). Returns False once converged or out of iterations."""
        if self.done:
            return False
        Np, M = len(self.X), len(self.cam)
        P, r, valid = self._residuals(self.T, self.X)
        e = np.linalg.norm(r, axis=1)
        sigma = self._sigma(e[valid]) if valid.any() else self.min_sigma_px
        w = tukey_weights(e, sigma) * valid
        cost0 = tukey_cost(e, sigma)
        if self.result.iterations == 0:
            self.result.initial_cost = cost0
            self.result.initial_rms_px = float(np.sqrt(np.mean(e[w > 0] ** 2))) if (w > 0).any() else 0.0

        # Jacobians (M,2,3) of r wrt P, then wrt camera twist and point
        z = np.where(valid, P[:, 2], 1.0)
        x, y = P[:, 0] / z, P[:, 1] / z
        g = (self.f / self.obs_scale) / z
        Jproj = np.zeros((M, 2, 3))
        Jproj[:, 0, 0] = g
        Jproj[:, 0, 2] = -g * x
        Jproj[:, 1, 1] = g
        Jproj[:, 1, 2] = -g * y
        Jp = Jproj @ self.T[self.cam, :3, :3]                           # (M,2,3)
        wJp = Jp * w[:, None, None]
        Hpp = _bincount_blocks(self.pt, np.einsum("mai,maj->mij", wJp, Jp, optimize=True), Np)
        bp = _bincount_blocks(self.pt, np.einsum("mai,ma->mi", wJp, r, optimize=True), Np)
        # camera parts, free observations only: dP/dxi = [I, -[P]x]
        fo = self.fo
        Pf = P[fo]
        Pskew = np.zeros((len(fo), 3, 3))
        Pskew[:, 0, 1], Pskew[:, 0, 2] = -Pf[:, 2], Pf[:, 1]
        Pskew[:, 1, 0], Pskew[:, 1, 2] = Pf[:, 2], -Pf[:, 0]
        Pskew[:, 2, 0], Pskew[:, 2, 1] = -Pf[:, 1], Pf[:, 0]
        Jc = np.concatenate([Jproj[fo], -Jproj[fo] @ Pskew], axis=2)    # (Mf,2,6)
        wJc = Jc * w[fo, None, None]
        nf = self.n_free
        Hcc = _bincount_blocks(self.fo_cam, np.einsum("mai,maj->mij", wJc, Jc, optimize=True), nf)
        bc = _bincount_blocks(self.fo_cam, np.einsum("mai,ma->mi", wJc, r[fo], optimize=True), nf)
        Wm = np.einsum("mai,maj->mij", wJc, Jp[fo], optimize=True)      # (Mf,6,3)

        accepted = False
        for _ in range(8):
            dc, dp = self._solve(Hcc, bc, Hpp, bp, Wm)
            if dc is None:
                self.lam *= 10.0
                continue
            T_new = self.T.copy()
            for k, c in enumerate(np.flatnonzero(~self.fixed)):
                T_new[c] = se3_exp(dc[k]) @ self.T[c]
            X_new = self.X + dp
            _, r_new, valid_new = self._residuals(T_new, X_new)
            cost_new = tukey_cost(np.linalg.norm(r_new, axis=1), sigma)
            if cost_new < cost0:
                step_norm = float(np.sqrt(np.sum(dc ** 2) + np.sum(dp ** 2)))
                self.T, self.X = T_new, X_new
                self.lam = max(self.lam * 0.1, 1e-9)
                accepted = True
                if step_norm < self.min_step or (cost0 - cost_new) < 1e-7 * max(cost0, 1e-12):
                    self.result.converged = True
                break
            self.lam *= 10.0
        self.result.iterations += 1
        if not accepted:
            self.result.converged = True   # no downhill step at this damping: at a minimum
        if self.result.converged or self.result.iterations >= self.max_iterations:
            self._finish()
        return not self.done

    def _solve(self, Hcc, bc, Hpp, bp, Wm):
        # Marquardt damping: lam scales each diagonal entry (the blocks mix metres and radians)
        lam = self.lam
        eye3 = np.eye(3)
        Hpp_d = Hpp + (lam + 1e-9) * Hpp * eye3 + 1e-12 * eye3
        try:
            Hpp_inv = np.linalg.inv(Hpp_d)
        except np.linalg.LinAlgError:
            return None, None
        nf = self.n_free
        dp_rhs = -bp
        if nf == 0:
            return np.zeros((0, 6)), np.einsum("pij,pj->pi", Hpp_inv, dp_rhs, optimize=True)
        Y = np.einsum("mij,mjk->mik", Wm, Hpp_inv[self.fo_pt], optimize=True)  # (Mf,6,3) W Hpp^-1
        eye6 = np.eye(6)
        S4 = np.zeros((nf * nf, 6, 6))        # block (i, j) at i * nf + j, upper triangle
        # in chunks: a point seen by many keyframes makes many pairs (memory ~ pairs x 36);
        # the pairs are sorted by block, so each chunk sums its runs with reduceat
        for k0 in range(0, len(self.pair_a), PAIR_CHUNK):
            a, b = self.pair_a[k0:k0 + PAIR_CHUNK], self.pair_b[k0:k0 + PAIR_CHUNK]
            blk = self.pair_block[k0:k0 + PAIR_CHUNK]
            blocks = np.einsum("nij,nkj->nik", Y[a], Wm[b], optimize=True)  # (pairs,6,6)
            runs = np.r_[0, np.flatnonzero(np.diff(blk)) + 1]
            S4[blk[runs]] -= np.add.reduceat(blocks, runs, axis=0)
        S4 = S4.reshape(nf, nf, 6, 6)
        S4[np.arange(nf), np.arange(nf)] += Hcc + (lam + 1e-9) * Hcc * eye6 + 1e-12 * eye6
        iu, ju = np.triu_indices(nf, 1)
        S4[ju, iu] = S4[iu, ju].transpose(0, 2, 1)
        S = S4.transpose(0, 2, 1, 3).reshape(6 * nf, 6 * nf)
        rhs = -bc.reshape(-1)
        corr = np.einsum("mij,mj->mi", Y, bp[self.fo_pt], optimize=True)  # W Hpp^-1 bp
        rhs += _bincount_blocks(self.fo_cam, corr, nf).reshape(-1)
        try:
            dc = np.linalg.solve(S, rhs).reshape(nf, 6)
        except np.linalg.LinAlgError:
            return None, None
        if not np.all(np.isfinite(dc)):
            return None, None
        # back-substitute the points: Hpp dp = -bp - W^T dc
        wt_dc = np.einsum("mij,mi->mj", Wm, dc[self.fo_cam], optimize=True)
        rhs_p = dp_rhs - _bincount_blocks(self.fo_pt, wt_dc, len(self.X))
        dp = np.einsum("pij,pj->pi", Hpp_inv, rhs_p, optimize=True)
        return dc, dp

    def _finish(self) -> None:
        self.done = True
        P, r, valid = self._residuals(self.T, self.X)
        e = np.linalg.norm(r, axis=1)
        sigma = self._sigma(e[valid]) if valid.any() else self.min_sigma_px
        w = tukey_weights(e, sigma) * valid
        self.result.final_cost = tukey_cost(e, sigma)
        self.result.final_rms_px = float(np.sqrt(np.mean(e[w > 0] ** 2))) if (w > 0).any() else 0.0
        self.result.outliers = w <= 0

    def run(self, should_stop: Callable[[], bool] | None = None) -> BAResult:
        """Iterate until converged, out of iterations, or `should_stop()` says so."""
        while self.step():
            if should_stop is not None and should_stop():
                self.result.aborted = True
                self._finish()
                break
        if not self.done:
            self._finish()
        return self.result


def _bincount_blocks(index: np.ndarray, blocks: np.ndarray, n: int) -> np.ndarray:
    """Sum `blocks` (M, ...) into n slots by `index` (M,) — a fast np.add.at."""
    shape = blocks.shape[1:]
    size = int(np.prod(shape))
    if len(index) == 0:
        return np.zeros((n, *shape))
    flat = (index[:, None] * size + np.arange(size)[None, :]).ravel()
    return np.bincount(flat, blocks.reshape(len(index), size).ravel(), minlength=n * size).reshape(n, *shape)

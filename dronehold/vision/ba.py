"""Bundle adjustment: keyframe poses and map points refined jointly (Levenberg-Marquardt).

The mapper (`dronehold.mapper.mapper.MapMaker`) builds a `BAProblem` from its map —
local (the newest keyframe and its nearest neighbours free, the other keyframes
that see their points fixed) after each keyframe, global (every keyframe but the
first free) when idle — and hands it to a `BundleAdjuster`, then writes the
refined poses and points back. `twoview` uses it for the two-view refinement.
Nothing here knows about messages or images.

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
6 x (free cameras). Its point part, sum_p W_p Hpp_p^-1 W_p^T, is one dense
product per chunk of neighbouring points over only the cameras that chunk
sees (`_plan_schur`), not a 6x6 product per pair of observations of a point.
Jacobians and Hessian blocks are batched small-matrix products (`@`: several
times faster than einsum for 2x3 / 6x3 blocks), accumulations use
`np.bincount`; the Jacobians serve every damping retry of an iteration, and the
residuals of an accepted trial step are the next iteration's linearisation
point (computed once). Converged when an
accepted step lowers the robust cost by less than `rel_tol` (relative) or moves
less than `min_step`, or when no damping finds a downhill step.

Bounded work (why: the mapper stage must stay responsive to keyframes while a
global BA of a large map runs). An iteration is a sequence of chunks — residual
pass, linearisation, point-block inversion, camera-point coupling, Schur
complement, the dense camera solve, back-substitution, trial residual pass —
each of at most `slice_units` work units, counted as: 1 per observation in a
residual, coupling or back-substitution pass, `LINEARISE_UNITS` per observation
linearised, `POINT_UNITS` per point block inverted, a Schur chunk's observations
plus its dense-product flops / `GEMM_FLOPS_PER_UNIT`, and (6 n_free)^3 / 3 /
`SOLVE_FLOPS_PER_UNIT` for the dense solve. `work_slice()` runs whole chunks
while they fit in `slice_units` (at least one), so a slice never does more than
`slice_units` units, except a dense solve that alone exceeds it (6 n_free > ~620
with the defaults, 100+ free keyframes), which then runs alone in its slice;
between chunks there is only O(observations) bookkeeping (weights, the median
for sigma). The chunks do not depend on where slices end: sliced and whole runs
give identical results. `step()` runs one whole iteration; `run(should_stop)`
checks the callback between iterations.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from dronehold.errors import DroneholdError
from dronehold.geometry import se3_exp

TUKEY_C = 4.6851
SIGMA_FROM_MEDIAN = 1.4826
# work units (see the module docstring), calibrated so that one unit is about
# 0.2-0.3 us of CPU on this 2-core box whatever the phase (measured per phase on
# the 20- and 40-keyframe room maps, `dronehold bench mapper`)
SLICE_UNITS = 80_000          # default bound of one `work_slice()`: ~20 ms of CPU
LINEARISE_UNITS = 4           # an observation's Jacobians and Hessian blocks
POINT_UNITS = 2               # a point's damped 3x3 inverse
GEMM_FLOPS_PER_UNIT = 3_000   # Schur-complement products (BLAS-3 on small dense blocks)
SOLVE_FLOPS_PER_UNIT = 1_000  # the dense camera solve, (6 n_free)^3 / 3 flops
SCHUR_CHUNK_OBS = 2_000       # free observations per Schur-complement chunk (whole points)
MAX_DAMPING_TRIES = 8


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
    """Levenberg-Marquardt over a `BAProblem` (the problem's arrays are copied),
    runnable in bounded slices (`work_slice`), whole iterations (`step`) or to the end (`run`)."""

    def __init__(self, problem: BAProblem, max_iterations: int = 20, min_sigma_px: float = 0.4,
                 min_step: float = 1e-7, rel_tol: float = 1e-7, slice_units: int = SLICE_UNITS) -> None:
        problem.validate()
        if slice_units < 1:
            raise DroneholdError("BundleAdjuster: slice_units must be at least 1")
        self.T = np.array(problem.T_cam_from_map, float)
        self.X = np.array(problem.points_xyz, float)
        self.cam = np.asarray(problem.obs_cam, np.int64)
        self.pt = np.asarray(problem.obs_point, np.int64)
        self.xy = np.asarray(problem.obs_xy, float)
        self.fixed = np.asarray(problem.fixed_cams, bool)
        self.f = float(problem.focal_px)
        self.obs_scale = np.ones(len(self.cam)) if problem.obs_scale is None else np.asarray(problem.obs_scale, float)
        self.fs = self.f / self.obs_scale                  # pixels per normalised unit, per observation
        self.max_iterations = int(max_iterations)
        self.min_sigma_px = float(min_sigma_px)
        self.min_step = float(min_step)
        self.rel_tol = float(rel_tol)
        self.slice_units = int(slice_units)
        # free camera numbering for the reduced system
        self.free_index = np.full(len(self.T), -1, np.int64)
        free = np.flatnonzero(~self.fixed)
        self.free_cams = free
        self.free_index[free] = np.arange(len(free))
        self.n_free = len(free)
        # observations of free cameras: only these carry camera Jacobians
        self.fo = np.flatnonzero(self.free_index[self.cam] >= 0)
        self.fo_cam = self.free_index[self.cam[self.fo]]
        self.fo_pt = self.pt[self.fo]
        self.to_free = np.full(len(self.cam), -1, np.int64)   # observation -> row in the free-observation arrays
        self.to_free[self.fo] = np.arange(len(self.fo))
        # chunk lengths so that each chunk is at most slice_units
        self.obs_chunk = max(1, self.slice_units)
        self.lin_chunk = max(1, self.slice_units // LINEARISE_UNITS)
        self.point_chunk = max(1, self.slice_units // POINT_UNITS)
        self.lam = 1e-3
        self.result = BAResult()
        self.done = len(self.cam) == 0
        self.max_slice_units = 0        # the largest slice so far, in work units
        self.last_slice_units = 0
        self.units_total = 0
        self._plan_schur()
        # the generator is started up to its first chunk's announcement (no work done
        # yet): while not done, _next_units is the units of the chunk it does next
        self._gen = self._iterations() if not self.done else None
        self._next_units: int | None = next(self._gen) if self._gen is not None else None
        if self.done:
            self.result.outliers = np.zeros(0, bool)

    # -------------------------------------------------------------- set-up
    def _plan_schur(self) -> None:
        """Point chunks for the Schur complement S = Hcc - sum_p W_p Hpp_p^-1 W_p^T.
        Each chunk's free observations are laid out densely over only the free
        cameras that chunk touches, so its share is one small dense product
        (BLAS) instead of one 6x6 product per pair of observations of a point
        (a point seen by k free keyframes makes k^2 / 2 pairs). Points are
        ordered by their first free camera, so a chunk holds neighbouring
        points and touches few cameras. Assumes at most one observation of a
        point per camera (the map keys observations by keyframe)."""
        self.chunks: list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, int]] = []
        if len(self.fo) == 0 or self.n_free == 0:
            return
        order = np.lexsort((self.fo_cam, self.fo_pt))          # free observations grouped by point
        pts = self.fo_pt[order]
        starts = np.r_[0, np.flatnonzero(np.diff(pts)) + 1]
        ends = np.r_[starts[1:], len(order)]
        first_cam = self.fo_cam[order][starts]
        by_cam = np.argsort(first_cam, kind="stable")
        # free-observation rows in chunk order, and where each point's rows start
        counts = (ends - starts)[by_cam]
        rows = order[np.repeat(starts[by_cam], counts) + np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)]
        point_start = np.r_[0, np.cumsum(counts)]
        # cut into runs of whole points of about SCHUR_CHUNK_OBS observations
        cuts = [0]
        while cuts[-1] < len(counts):
            k0 = cuts[-1]
            k1 = int(np.searchsorted(point_start, point_start[k0] + SCHUR_CHUNK_OBS, side="right")) - 1
            cuts.append(max(k1, k0 + 1) if k1 < len(counts) else len(counts))
        pending = [(cuts[i], cuts[i + 1]) for i in range(len(cuts) - 1)]
        while pending:
            k0, k1 = pending.pop(0)
            r = rows[point_start[k0]:point_start[k1]]
            cams, local_cam = np.unique(self.fo_cam[r], return_inverse=True)
            n_pts = k1 - k0
            units = len(r) + int(2 * 3 * n_pts * (6 * len(cams)) ** 2 / GEMM_FLOPS_PER_UNIT)
            if units > self.slice_units and n_pts > 1:
                mid = (k0 + k1) // 2                # too much for one slice: halve it
                pending[:0] = [(k0, mid), (mid, k1)]
                continue
            local_pt = np.repeat(np.arange(n_pts), counts[k0:k1])
            self.chunks.append((r, local_pt, local_cam.astype(np.int64), cams, n_pts, units))

    # -------------------------------------------------------------- residuals
    def _residuals_range(self, T: np.ndarray, X: np.ndarray, s: slice) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points P (n,3) and residuals r (n,2, pixels) of observations s;
        a point behind the camera gets a huge residual (an outlier for Tukey)."""
        cam, pt = self.cam[s], self.pt[s]
        Xp = X[pt]
        R = T[cam, :3, :3]
        P = (R @ Xp[:, :, None])[:, :, 0] + T[cam, :3, 3]
        z = P[:, 2]
        valid = z > 1e-6
        zs = np.where(valid, z, 1.0)
        r = self.fs[s, None] * (P[:, :2] / zs[:, None] - self.xy[s])
        r[~valid] = 1e6
        return P, r

    def _residual_pass(self, T: np.ndarray, X: np.ndarray):
        """Generator: residuals of every observation in chunks; returns (P, r)."""
        M = len(self.cam)
        P = np.empty((M, 3))
        r = np.empty((M, 2))
        for k0, k1 in _ranges(M, self.obs_chunk):
            yield k1 - k0
            P[k0:k1], r[k0:k1] = self._residuals_range(T, X, slice(k0, k1))
        return P, r

    def _robust(self, P: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
        """(residual norms, valid, sigma, Tukey weights) at a linearisation point."""
        e = np.sqrt(r[:, 0] ** 2 + r[:, 1] ** 2)
        valid = P[:, 2] > 1e-6
        sigma = self._sigma(e[valid]) if valid.any() else self.min_sigma_px
        return e, valid, sigma, tukey_weights(e, sigma) * valid

    def _sigma(self, e: np.ndarray) -> float:
        return max(SIGMA_FROM_MEDIAN * float(np.median(e)), self.min_sigma_px)

    def residual_rms_px(self) -> float:
        """RMS of all residuals in front of the cameras (no robust weighting)."""
        if len(self.cam) == 0:
            return 0.0
        P, r = self._residuals_range(self.T, self.X, slice(None))
        valid = P[:, 2] > 1e-6
        return float(np.sqrt(np.mean(np.sum(r[valid] ** 2, axis=1)))) if valid.any() else 0.0

    # -------------------------------------------------------------- the iterations, as chunks
    def _iterations(self):
        """Generator of the whole optimisation: yields the work units of the chunk it
        is about to do; `_advance` does that chunk on the next resume."""
        Np, M, nf = len(self.X), len(self.cam), self.n_free
        P, r = yield from self._residual_pass(self.T, self.X)
        while True:
            e, _, sigma, w = self._robust(P, r)
            cost0 = tukey_cost(e, sigma)
            if self.result.iterations == 0:
                self.result.initial_cost = cost0
                self.result.initial_rms_px = float(np.sqrt(np.mean(e[w > 0] ** 2))) if (w > 0).any() else 0.0
            # linearise: Hessian blocks of the points (Hpp, bp) and free cameras (Hcc, bc),
            # and the camera-point coupling W of each free observation
            Hpp = np.zeros((Np, 3, 3))
            bp = np.zeros((Np, 3))
            Hcc = np.zeros((nf, 6, 6))
            bc = np.zeros((nf, 6))
            Wm = np.zeros((len(self.fo), 6, 3))
            for k0, k1 in _ranges(M, self.lin_chunk):
                yield LINEARISE_UNITS * (k1 - k0)
                self._linearise(slice(k0, k1), P[k0:k1], r[k0:k1], w[k0:k1], Hpp, bp, Hcc, bc, Wm)
            accepted = False
            for _ in range(MAX_DAMPING_TRIES):
                dc, dp = yield from self._solve(Hcc, bc, Hpp, bp, Wm)
                if dc is None:
                    self.lam *= 10.0
                    continue
                T_new = self.T.copy()
                for k, c in enumerate(self.free_cams):
                    T_new[c] = se3_exp(dc[k]) @ self.T[c]
                X_new = self.X + dp
                P_new, r_new = yield from self._residual_pass(T_new, X_new)
                cost_new = tukey_cost(np.sqrt(r_new[:, 0] ** 2 + r_new[:, 1] ** 2), sigma)
                if cost_new < cost0:
                    step_norm = float(np.sqrt(np.sum(dc ** 2) + np.sum(dp ** 2)))
                    self.T, self.X, P, r = T_new, X_new, P_new, r_new
                    self.lam = max(self.lam * 0.1, 1e-9)
                    accepted = True
                    if step_norm < self.min_step or (cost0 - cost_new) < self.rel_tol * max(cost0, 1e-12):
                        self.result.converged = True
                    break
                self.lam *= 10.0
            self.result.iterations += 1
            if not accepted:
                self.result.converged = True   # no downhill step at this damping: at a minimum
            if self.result.converged or self.result.iterations >= self.max_iterations:
                self._finish(P, r)
                return

    def _linearise(self, s: slice, P, r, w, Hpp, bp, Hcc, bc, Wm) -> None:
        """Adds observations s to the normal equations. (Batched `@` on the small
        blocks: several times faster than einsum for 2x3 / 6x3 matrices.)"""
        valid = P[:, 2] > 1e-6
        z = np.where(valid, P[:, 2], 1.0)
        g = self.fs[s] / z
        # d r / d P (camera frame), rows g (1, 0, -x) and g (0, 1, -y)
        n = len(z)
        U = np.zeros((n, 2, 3))
        U[:, 0, 0] = U[:, 1, 1] = g
        U[:, 0, 2] = -g * P[:, 0] / z
        U[:, 1, 2] = -g * P[:, 1] / z
        Jp = U @ self.T[self.cam[s], :3, :3]                    # d r / d X (n,2,3)
        wJpT = Jp.transpose(0, 2, 1) * w[:, None, None]         # (n,3,2)
        pt = self.pt[s]
        Hpp += _bincount_blocks(pt, wJpT @ Jp, len(Hpp))
        bp += _bincount_blocks(pt, (wJpT @ r[:, :, None])[:, :, 0], len(bp))
        rows = self.to_free[s]
        f = rows >= 0
        if not f.any():
            return
        # camera twist (v, w): d P / d xi = [I, -[P]x], so a row u of U becomes (u, P x u)
        Uf = U[f]
        Jc = np.concatenate([Uf, np.cross(P[f, None, :], Uf)], axis=2)   # (nf,2,6)
        wJcT = Jc.transpose(0, 2, 1) * w[f, None, None]                  # (nf,6,2)
        fc = self.free_index[self.cam[s][f]]
        Hcc += _bincount_blocks(fc, wJcT @ Jc, len(Hcc))
        bc += _bincount_blocks(fc, (wJcT @ r[f, :, None])[:, :, 0], len(bc))
        Wm[rows[f]] = wJcT @ Jp[f]

    def _solve(self, Hcc, bc, Hpp, bp, Wm):
        """Generator: the damped step (dc (n_free,6), dp (Np,3)) by the Schur complement,
        or (None, None) when the system is singular at this damping."""
        # Marquardt damping: lam scales each diagonal entry (the blocks mix metres and radians)
        lam = self.lam
        Np, nf, Mf = len(self.X), self.n_free, len(self.fo)
        eye3 = np.eye(3)
        Hpp_inv = np.empty((Np, 3, 3))
        for k0, k1 in _ranges(Np, self.point_chunk):
            yield POINT_UNITS * (k1 - k0)
            H = Hpp[k0:k1]
            try:
                Hpp_inv[k0:k1] = np.linalg.inv(H + (lam + 1e-9) * H * eye3 + 1e-12 * eye3)
            except np.linalg.LinAlgError:
                return None, None
        if nf == 0:
            return np.zeros((0, 6)), -(Hpp_inv @ bp[:, :, None])[:, :, 0]
        # Y = W Hpp^-1 per free observation, and the reduced right-hand side
        # -bc + sum W Hpp^-1 bp
        Y = np.empty((Mf, 6, 3))
        rhs = -bc.copy()
        for k0, k1 in _ranges(Mf, self.obs_chunk):
            yield k1 - k0
            Y[k0:k1] = Wm[k0:k1] @ Hpp_inv[self.fo_pt[k0:k1]]
            corr = (Y[k0:k1] @ bp[self.fo_pt[k0:k1], :, None])[:, :, 0]
            rhs += _bincount_blocks(self.fo_cam[k0:k1], corr, nf)
        S4 = np.zeros((nf, nf, 6, 6))         # block (i, j): rows of camera i, columns of camera j
        for rows, local_pt, local_cam, cams, n_pts, units in self.chunks:
            yield units
            nt = len(cams)
            Yc = np.zeros((n_pts, 3, nt, 6))
            Wc = np.zeros((n_pts, 3, nt, 6))
            Yc[local_pt, :, local_cam, :] = Y[rows].transpose(0, 2, 1)
            Wc[local_pt, :, local_cam, :] = Wm[rows].transpose(0, 2, 1)
            Sl = Yc.reshape(3 * n_pts, 6 * nt).T @ Wc.reshape(3 * n_pts, 6 * nt)
            S4[np.ix_(cams, cams)] -= Sl.reshape(nt, 6, nt, 6).transpose(0, 2, 1, 3)
        yield max(1, int((6 * nf) ** 3 / 3 / SOLVE_FLOPS_PER_UNIT))
        eye6 = np.eye(6)
        S4[np.arange(nf), np.arange(nf)] += Hcc + (lam + 1e-9) * Hcc * eye6 + 1e-12 * eye6
        S = S4.transpose(0, 2, 1, 3).reshape(6 * nf, 6 * nf)
        try:
            dc = np.linalg.solve(S, rhs.reshape(-1)).reshape(nf, 6)
        except np.linalg.LinAlgError:
            return None, None
        if not np.all(np.isfinite(dc)):
            return None, None
        # back-substitute the points: Hpp dp = -bp - W^T dc
        rhs_p = -bp.copy()
        for k0, k1 in _ranges(Mf, self.obs_chunk):
            yield k1 - k0
            wt_dc = (dc[self.fo_cam[k0:k1], None, :] @ Wm[k0:k1])[:, 0, :]
            rhs_p -= _bincount_blocks(self.fo_pt[k0:k1], wt_dc, Np)
        dp = np.empty((Np, 3))
        for k0, k1 in _ranges(Np, self.obs_chunk):
            yield k1 - k0
            dp[k0:k1] = (Hpp_inv[k0:k1] @ rhs_p[k0:k1, :, None])[:, :, 0]
        return dc, dp

    def _finish(self, P: np.ndarray | None = None, r: np.ndarray | None = None) -> None:
        self.done = True
        self._gen = None
        if len(self.cam) == 0:
            self.result.outliers = np.zeros(0, bool)
            return
        if P is None or r is None:
            P, r = self._residuals_range(self.T, self.X, slice(None))
        e, valid, sigma, w = self._robust(P, r)
        self.result.final_cost = tukey_cost(e, sigma)
        self.result.final_rms_px = float(np.sqrt(np.mean(e[w > 0] ** 2))) if (w > 0).any() else 0.0
        self.result.outliers = w <= 0

    # -------------------------------------------------------------- driving
    def _advance(self) -> int:
        """Does the next chunk; returns its work units (0 when finished)."""
        if self.done or self._gen is None:
            return 0
        units = self._next_units
        try:
            self._next_units = next(self._gen)
        except StopIteration:
            self._next_units = None
            self.done = True
        return units

    def work_slice(self) -> bool:
        """Whole chunks while they fit in `slice_units` (at least one chunk).
        Returns False once the adjustment has finished."""
        if self.done:
            return False
        used = 0
        while not self.done:
            if used and used + self._next_units > self.slice_units:
                break
            used += self._advance()
        self.last_slice_units = used
        self.units_total += used
        self.max_slice_units = max(self.max_slice_units, used)
        return not self.done

    def step(self) -> bool:
        """One whole LM iteration (re-linearise, re-weight, solve; retry with more
        damping until the robust cost drops). Returns False once converged or out
        of iterations."""
        it = self.result.iterations
        while not self.done and self.result.iterations == it:
            self.units_total += self._advance()
        return not self.done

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


def _ranges(n: int, chunk: int):
    """(start, end) of consecutive chunks of range(n)."""
    for k0 in range(0, n, chunk):
        yield k0, min(n, k0 + chunk)


def _bincount_blocks(index: np.ndarray, blocks: np.ndarray, n: int) -> np.ndarray:
    """Sum `blocks` (M, ...) into n slots by `index` (M,) — a fast np.add.at."""
    shape = blocks.shape[1:]
    size = int(np.prod(shape))
    if len(index) == 0:
        return np.zeros((n, *shape))
    flat = (index[:, None] * size + np.arange(size)[None, :]).ravel()
    return np.bincount(flat, blocks.reshape(len(index), size).ravel(), minlength=n * size).reshape(n, *shape)

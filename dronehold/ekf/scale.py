"""Metric scale of the monocular map: closed-form maximum-likelihood estimate.

The EKF stage feeds it, per good visual pose, the camera displacement in map
units (rotated into world axes) and the metric displacement over the same
interval from integrated navdata velocities and ultrasonic increments (the
positions themselves: every 6 consecutive poses are averaged into a window end).
Window ends `window_s` to 3 `window_s` apart form one pair (p_i map units, m_i
metres) — also across a short vision blackout, the odometry goes on. With
p_i ~ N(mu_i, sigma_p^2 I) and m_i ~ N(lambda mu_i, sigma_m^2 I) the maximum
likelihood lambda (metres per map unit) is (tum_ardrone, Engel et al. 2012):

    sMM = sigma_p^2 * sum |m_i|^2,   sPP = sigma_m^2 * sum |p_i|^2,
    sPM = sigma_p * sigma_m * sum p_i . m_i
    lambda = [(sMM - sPP) + sqrt((sMM - sPP)^2 + 4 sPM^2)] / (2 sigma_p^2 sum p_i . m_i)

z components are multiplied by `z_weight` first (altitude is the best metric
sensor). A pair whose own single-pair estimate lies outside [0.2x, 5x] of the
median of all pairs is an outlier and left out. The linearised variance of
lambda, sigma_d^2 = (sigma_m^2 + lambda^2 sigma_p^2) / sum |p_i|^2, weighs it against
the prior (the initial value, relative sigma `prior_sigma`: the mapper's assumed
baseline): lambda_post = (lambda/sigma_d^2 + lambda_0/sigma_0^2) / (1/sigma_d^2 + 1/sigma_0^2),
confidence = 1 / (1 + (sigma_post / (0.05 lambda_post))^2), 0.5 at 5 % relative error.

No timing inside: the caller supplies capture times.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from dronehold.config import EkfSettings


def ml_scale(p: np.ndarray, m: np.ndarray, sigma_p: float, sigma_m: float) -> float | None:
    """The closed-form estimate over pairs p (n,3) map units and m (n,3) metres;
    None when the pairs carry no information (no common motion)."""
    spm_raw = float(np.sum(p * m))
    if spm_raw <= 1e-12:
        return None
    smm = sigma_p ** 2 * float(np.sum(m * m))
    spp = sigma_m ** 2 * float(np.sum(p * p))
    spm = sigma_p * sigma_m * spm_raw
    d = smm - spp
    return (d + math.sqrt(d * d + 4.0 * spm * spm)) / (2.0 * sigma_p ** 2 * spm_raw)


@dataclass
class ScaleEstimate:
    scale: float
    confidence: float
    pairs: int
    rejected: int
    sigma: float = 0.0      # 1-sigma uncertainty of `scale` (metres per map unit)


class ScaleEstimator:
    def __init__(self, window_s: float, sigma_p: float, sigma_m: float, z_weight: float, min_motion_m: float,
                 prior_sigma: float, max_pairs: int = 60, initial: float = 1.0, average: int = 6) -> None:
        self.window_s = window_s
        self.sigma_p = sigma_p        # visual displacement noise per pair, map units
        self.sigma_m = sigma_m        # metric displacement noise per pair, metres
        self.z_weight = z_weight
        self.min_motion_m = min_motion_m  # pairs with less motion say nothing about scale
        self.initial = initial
        self.prior_sigma = prior_sigma  # relative sigma of the initial value (the assumed baseline)
        self.max_span_factor = 3.0    # a pair spans window_s .. 3 window_s
        self.average = average        # samples averaged into one window end
        self._group: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._last_t = -math.inf
        self._pairs: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=max_pairs)
        self._start: tuple[float, np.ndarray, np.ndarray] | None = None   # t, visual, metric at window start
        self.estimate = ScaleEstimate(initial, 0.0, 0, 0, prior_sigma * initial)

    def reset(self) -> None:
        """New map: forget every pair, back to the initial scale."""
        self._pairs.clear()
        self.break_window()
        self.estimate = ScaleEstimate(self.initial, 0.0, 0, 0, self.prior_sigma * self.initial)

    def break_group(self) -> None:
        """Vision lost for a moment: the samples being averaged are not consecutive any
        more. The window stays open: the navdata odometry goes on, so a pair across a
        short blackout is valid (and, after a drift, a very informative one)."""
        self._group = []

    def break_window(self) -> None:
        """The map frame jumped (new map, re-anchoring): no pair across this point."""
        self._start = None
        self._group = []
        self._last_t = -math.inf

    def add(self, t: float, visual_map_units: np.ndarray, metric_m: np.ndarray) -> bool:
        """One good visual pose at capture time t: its camera position (map units,
        world axes) and the metric odometry position at the same time. Every
        `average` consecutive samples make one node (their mean: less visual
        noise); nodes `window_s` apart make a pair. Returns True when a new pair
        changed the estimate."""
        v = np.asarray(visual_map_units, float)
        m = np.asarray(metric_m, float)
        if t <= self._last_t:
            return False          # an older pose than one already used: nothing new
        self._last_t = t
        if self._group and t - self._group[0][0] > 0.5:
            self._group = []
        self._group.append((t, v, m))
        if len(self._group) < self.average:
            return False
        node = (float(np.mean([g[0] for g in self._group])), np.mean([g[1] for g in self._group], axis=0),
                np.mean([g[2] for g in self._group], axis=0))
        self._group = []
        if self._start is None or node[0] - self._start[0] > self.max_span_factor * self.window_s:
            self._start = node     # too long: the odometry's drift would dominate the pair
            return False
        if node[0] - self._start[0] < self.window_s:
            return False
        dp, dm = node[1] - self._start[1], node[2] - self._start[2]
        # the odometry's drift grows with the span: a longer pair counts for less
        weight = math.sqrt(self.window_s / (node[0] - self._start[0]))
        self._start = node
        return self.add_pair(dp, dm, weight)

    @classmethod
    def from_settings(cls, e: EkfSettings) -> "ScaleEstimator":
        """The estimator the [ekf] settings describe (the one place its noise and window default)."""
        return cls(e.scale_window_s, e.scale_sigma_visual, e.scale_sigma_metric_m, e.scale_z_weight,
                   e.scale_min_motion_m, e.scale_prior_sigma)

    def add_pair(self, dp: np.ndarray, dm: np.ndarray, weight: float = 1.0) -> bool:
        """One pair (map units, metres). `weight` scales both (its noise stays in the
        sigma_p : sigma_m ratio the estimator assumes, so it is a proper weighting)."""
        w = np.array([1.0, 1.0, self.z_weight])
        dp, dm = np.asarray(dp, float) * w, np.asarray(dm, float) * w
        if not (np.all(np.isfinite(dp)) and np.all(np.isfinite(dm))):
            return False
        if max(np.linalg.norm(dp), np.linalg.norm(dm)) < self.min_motion_m:
            return False
        self._pairs.append((weight * dp, weight * dm))
        return self._solve()

    def _solve(self) -> bool:
        P = np.array([p for p, _ in self._pairs])
        M = np.array([m for _, m in self._pairs])
        singles = np.array([ml_scale(P[i:i + 1], M[i:i + 1], self.sigma_p, self.sigma_m) or 0.0
                            for i in range(len(P))])
        valid = singles > 0.0
        if not np.any(valid):
            return False
        med = float(np.median(singles[valid]))
        keep = valid & (singles >= 0.2 * med) & (singles <= 5.0 * med)
        lam = ml_scale(P[keep], M[keep], self.sigma_p, self.sigma_m)
        if lam is None or not math.isfinite(lam) or lam <= 0.0:
            return False
        spp = float(np.sum(P[keep] ** 2))
        var_data = (self.sigma_m ** 2 + lam ** 2 * self.sigma_p ** 2) / max(spp, 1e-12)
        # the assumed baseline is a prior: a few weak pairs must not throw the scale about
        w_data, w_prior = 1.0 / var_data, 1.0 / (self.prior_sigma * self.initial) ** 2
        lam = (w_data * lam + w_prior * self.initial) / (w_data + w_prior)
        sigma_lam = 1.0 / math.sqrt(w_data + w_prior)
        conf = 1.0 / (1.0 + (sigma_lam / (0.05 * lam)) ** 2)
        self.estimate = ScaleEstimate(lam, conf, int(np.sum(keep)), int(len(P) - np.sum(keep)), sigma_lam)
        return True

"""Metric scale of the monocular map: maximum likelihood from every metric source.

A monocular map has no scale. The mapper gives it one from the init move (the
EKF's navdata-only displacement between the two init keyframes, `mapper/stage.py`):
that is this estimator's prior, 1.0 with relative sigma `prior_sigma` (before the
map the EKF drifts; 0.65x..2x has been seen). After init the EKF stage feeds it,
per good visual pose, the camera position in map units (world axes) and the
metric odometry position at the same capture time (integrated navdata velocities,
ultrasonic altitude increments without floor steps). Every `average` consecutive
samples are averaged into a node. Two channels, because the two metric sensors
fail differently:

Vertical (sonar). The ultrasonic altitude has mm noise and no drift or scale
error, so every node of the last `vertical_window_s` counts, not only displacements
over a window: visual height v_i (map units) and sonar height m_i (m) are
m_i = lambda * mu_i + c + e_m, v_i = mu_i + e_v. The maximum-likelihood line through
such errors-in-variables pairs (Deming regression) is Engel et al.'s closed form
(`ml_scale`) on the nodes' deviations from their means (the unknown offset c is
profiled out by centring). Its variance, from the Fisher information of the
slope, is s^2 / Sxx with s^2 = sum of squared residuals / (n - 2) (the residuals
measure the noise sigma_m^2 + lambda^2 sigma_v^2 of this flight, no assumed sensor
figure) and Sxx = sum of squared visual deviations; the nodes' errors are
correlated over `correlation_s` (the map's error at one spot, the flow's lag), so
the effective count is n * node period / correlation_s. Small motions count:
the firmware's height hold bobs by 1-3 cm, an init move or a climb more, and the
information simply grows with Sxx. Nodes whose residual is > 4 s are outliers
(a missed floor step) and left out. Below MIN_CORRELATION between the two
heights the motion is buried in noise: the errors-in-variables slope is then
heavy-tailed and its linearised sigma a lie, so the channel says nothing.

Horizontal (optical flow). Integrated flow velocities drift (bias) and carry
the flow's own scale error (a few %, the same for the whole flight), so these
are displacement pairs over `window_s` .. 3 `window_s` as in tum_ardrone, with
Engel's closed form, pairs with less than `min_motion_m` left out (their bias
drift outweighs the motion), single-pair ratios outside [0.2x, 5x] of the median
rejected, and a variance that never falls below (flow_scale_sigma * lambda)^2:
averaging many pairs does not average the flow's scale error away.

The three (prior, vertical, horizontal) are independent estimates of lambda;
the posterior is their inverse-variance mean, sigma its 1-sigma, and the
confidence the probability, under that Gaussian, that the scale is within 3 %
of the truth (`dronehold bench scale` checks that claim against the simulator).

No timing inside: the caller supplies capture times.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from dronehold.config import EkfSettings

CONFIDENCE_BAND = 0.03          # confidence = P(|scale error| <= 3 %)
MIN_VERTICAL_NODES = 20          # 4 s of nodes: fewer give a residual noise no one should trust
MIN_CORRELATION = 0.5            # visual and sonar heights must correlate this well to say anything


def ml_scale(p: np.ndarray, m: np.ndarray, sigma_p: float, sigma_m: float) -> float | None:
    """Engel et al.'s closed-form maximum-likelihood lambda (m ~ lambda p, both noisy)
    over pairs p (map units) and m (metres), any shape; None when the pairs carry no
    information (no common motion):

        sMM = sigma_p^2 sum m^2,  sPP = sigma_m^2 sum p^2,  sPM = sigma_p sigma_m sum p.m
        lambda = [(sMM - sPP) + sqrt((sMM - sPP)^2 + 4 sPM^2)] / (2 sigma_p^2 sum p.m)
    """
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
    pairs: int                  # horizontal pairs used
    rejected: int               # horizontal pairs + vertical nodes left out as outliers
    sigma: float = 0.0          # 1-sigma uncertainty of `scale` (metres per map unit)
    vertical_nodes: int = 0
    vertical_sigma: float = math.inf    # each channel's own 1-sigma (inf: no information)
    horizontal_sigma: float = math.inf


def confidence_of(scale: float, sigma: float) -> float:
    """P(|error| <= CONFIDENCE_BAND * scale) for a Gaussian error of sigma."""
    if sigma <= 0.0:
        return 1.0
    return math.erf(CONFIDENCE_BAND * scale / (sigma * math.sqrt(2.0)))


def vertical_fit(v: np.ndarray, m: np.ndarray, sigma_v: float, sigma_m: float,
                 node_period_s: float, correlation_s: float,
                 floor: tuple[float, float] | None = None) -> tuple[float, float, int] | None:
    """(lambda, sigma, outliers) of sonar heights m against visual heights v (Deming
    line with offset, noise ratio sigma_v : sigma_m), or None without information.
    The residual noise is never taken below that of the node noises `floor`
    (visual, sonar; default sigma_v, sigma_m)."""
    floor_v, floor_m = floor or (sigma_v, sigma_m)
    keep = np.ones(len(v), bool)
    for _ in range(2):                       # fit, drop > 4 s residuals, fit again
        if int(keep.sum()) < MIN_VERTICAL_NODES:
            return None
        dv, dm = v[keep] - v[keep].mean(), m[keep] - m[keep].mean()
        if float(np.sum(dv * dm)) < MIN_CORRELATION * math.sqrt(float(np.sum(dv * dv) * np.sum(dm * dm))):
            return None     # the heights barely move together: noise, and the slope of noise is anything
        lam = ml_scale(dv, dm, sigma_v, sigma_m)
        if lam is None or not math.isfinite(lam) or lam <= 0.0:
            return None
        n = int(keep.sum())
        res_all = (m - m[keep].mean()) - lam * (v - v[keep].mean())
        s2 = float(np.sum(res_all[keep] ** 2)) / (n - 2)
        s = math.sqrt(max(s2, floor_m ** 2 + (lam * floor_v) ** 2))
        new_keep = np.abs(res_all) <= 4.0 * s
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    sxx = float(np.sum(dv ** 2))
    if sxx <= 1e-12:
        return None
    n_eff = max(1.0, n * min(1.0, node_period_s / correlation_s))
    var = s * s / sxx * (n / n_eff)
    return lam, math.sqrt(var), int(len(v) - keep.sum())


def node_noise_var(t: np.ndarray, z: np.ndarray) -> float:
    """Variance of the mean of one node's samples z (taken at times t) from their
    scatter about a straight line in time: the motion within a node (0.2 s) is close
    to linear, what remains is the sensor's noise."""
    n = len(z)
    if n < 3:
        return 0.0
    A = np.stack([t - t.mean(), np.ones(n)], axis=1)
    res = z - A @ np.linalg.lstsq(A, z, rcond=None)[0]
    return float(res @ res) / (n - 2) / n


class ScaleEstimator:
    def __init__(self, *, window_s: float, sigma_p: float, sigma_m: float, min_motion_m: float, prior_sigma: float,
                 flow_scale_sigma: float, sigma_visual_z: float, sigma_sonar_m: float, vertical_window_s: float,
                 correlation_s: float, max_pairs: int = 60, initial: float = 1.0, average: int = 6) -> None:
        self.window_s = window_s
        self.sigma_p = sigma_p        # horizontal pair: visual displacement noise, map units
        self.sigma_m = sigma_m        # horizontal pair: flow-odometry displacement noise, metres
        self.min_motion_m = min_motion_m
        self.initial = initial
        self.prior_sigma = prior_sigma            # relative sigma of the init move's scale
        self.flow_scale_sigma = flow_scale_sigma  # relative: the optical flow's own scale error
        self.sigma_visual_z = sigma_visual_z      # vertical node noise ratio (Deming's delta) ...
        self.sigma_sonar_m = sigma_sonar_m        # ... and the floor of the residual noise
        self.vertical_window_s = vertical_window_s
        self.correlation_s = correlation_s
        self.max_span_factor = 3.0    # a horizontal pair spans window_s .. 3 window_s
        self.average = average        # samples averaged into one node
        self._group: list[tuple[float, np.ndarray, np.ndarray]] = []
        self._last_t = -math.inf
        self._pairs: deque[tuple[np.ndarray, np.ndarray]] = deque(maxlen=max_pairs)
        self._nodes: deque[tuple[float, float, float, float, float]] = deque()   # t, visual z, sonar z, their noise variances
        self._start: tuple[float, np.ndarray, np.ndarray] | None = None   # t, visual, metric at pair start
        self._horizontal: tuple[float, float, int, int] | None = None      # lambda, sigma, used, rejected
        self._vertical: tuple[float, float, int] | None = None             # lambda, sigma, outliers
        self.estimate = self._prior_estimate()

    @classmethod
    def from_settings(cls, e: EkfSettings, **overrides) -> "ScaleEstimator":
        """The estimator the [ekf] settings describe (the one place its noise and windows
        default); `overrides` replace single arguments (tests)."""
        kw = dict(window_s=e.scale_window_s, sigma_p=e.scale_sigma_visual, sigma_m=e.scale_sigma_metric_m,
                  min_motion_m=e.scale_min_motion_m, prior_sigma=e.scale_prior_sigma,
                  flow_scale_sigma=e.scale_flow_scale_sigma, sigma_visual_z=e.scale_sigma_visual_z,
                  sigma_sonar_m=e.scale_sigma_sonar_m, vertical_window_s=e.scale_vertical_window_s,
                  correlation_s=e.scale_correlation_s)
        kw.update(overrides)
        return cls(**kw)

    def _prior_estimate(self) -> ScaleEstimate:
        sigma = self.prior_sigma * self.initial
        return ScaleEstimate(self.initial, confidence_of(self.initial, sigma), 0, 0, sigma)

    def reset(self) -> None:
        """New map: forget everything, back to the init move's scale."""
        self._pairs.clear()
        self._nodes.clear()
        self._horizontal = self._vertical = None
        self.break_window()
        self.estimate = self._prior_estimate()

    def break_group(self) -> None:
        """Vision lost for a moment: the samples being averaged are not consecutive any
        more. Pairs and nodes stay: the odometry goes on, so a pair across a short
        blackout is valid (and, after a drift, a very informative one)."""
        self._group = []

    def break_window(self) -> None:
        """The filter re-anchored: no horizontal pair across this point (the sonar
        heights and the map are untouched, so the vertical nodes stay)."""
        self._start = None
        self._group = []
        self._last_t = -math.inf

    def add(self, t: float, visual_map_units: np.ndarray, metric_m: np.ndarray, horizontal: bool = True) -> bool:
        """One good visual pose at capture time t: its camera position (map units,
        world axes) and the metric odometry position at the same time;
        `horizontal` False when the flow odometry says nothing (no lock). Returns
        True when the estimate changed."""
        v = np.asarray(visual_map_units, float)
        m = np.asarray(metric_m, float)
        if t <= self._last_t or not (np.all(np.isfinite(v)) and np.all(np.isfinite(m))):
            return False          # an older pose than one already used: nothing new
        self._last_t = t
        if self._group and t - self._group[0][0] > 0.5:
            self._group = []
        self._group.append((t, v, m))
        if len(self._group) < self.average:
            return False
        tg = np.array([g[0] for g in self._group])
        vg, mg = np.array([g[1] for g in self._group]), np.array([g[2] for g in self._group])
        self._group = []
        tn, vn, mn = float(tg.mean()), vg.mean(axis=0), mg.mean(axis=0)
        self._add_node(tn, float(vn[2]), float(mn[2]), node_noise_var(tg, vg[:, 2]), node_noise_var(tg, mg[:, 2]))
        if horizontal:
            self._add_horizontal(tn, vn, mn)
        else:
            self._start = None
        return self._combine()

    # ------------------------------------------------------------------ vertical
    def _add_node(self, t: float, v_z: float, m_z: float, var_v: float, var_m: float) -> None:
        self._nodes.append((t, v_z, m_z, var_v, var_m))
        while self._nodes and t - self._nodes[0][0] > self.vertical_window_s:
            self._nodes.popleft()
        if len(self._nodes) < MIN_VERTICAL_NODES:
            self._vertical = None
            return
        arr = np.array(self._nodes)
        period = (arr[-1, 0] - arr[0, 0]) / max(1, len(arr) - 1)
        # Deming's noise ratio as this flight's heights show it: the vision's height is several
        # times noisier than the sonar's, and a wrong ratio biases the slope (by up to the
        # attenuation of an ordinary fit: 4.6 % low for a 3 cm visual noise on a 4 cm bob)
        sigma_v = math.sqrt(float(np.mean(arr[:, 3]))) or self.sigma_visual_z
        sigma_m = math.sqrt(float(np.mean(arr[:, 4]))) or self.sigma_sonar_m
        self._vertical = vertical_fit(arr[:, 1], arr[:, 2], max(sigma_v, 1e-4), max(sigma_m, 1e-4), period,
                                      self.correlation_s, floor=(self.sigma_visual_z, self.sigma_sonar_m))

    # ---------------------------------------------------------------- horizontal
    def _add_horizontal(self, t: float, v: np.ndarray, m: np.ndarray) -> None:
        node = (t, v, m)
        if self._start is None or t - self._start[0] > self.max_span_factor * self.window_s:
            self._start = node     # too long: the odometry's drift would dominate the pair
            return
        if t - self._start[0] < self.window_s:
            return
        dp, dm = (v - self._start[1])[:2], (m - self._start[2])[:2]
        # the odometry's drift grows with the span: a longer pair counts for less
        weight = math.sqrt(self.window_s / (t - self._start[0]))
        self._start = node
        self.add_pair(dp, dm, weight)

    def add_pair(self, dp: np.ndarray, dm: np.ndarray, weight: float = 1.0) -> bool:
        """One horizontal displacement pair (map units, metres). `weight` scales both
        (its noise stays in the sigma_p : sigma_m ratio the estimator assumes, so it is
        a proper weighting). Returns True when the estimate changed."""
        dp, dm = np.asarray(dp, float), np.asarray(dm, float)
        if not (np.all(np.isfinite(dp)) and np.all(np.isfinite(dm))):
            return False
        if max(np.linalg.norm(dp), np.linalg.norm(dm)) < self.min_motion_m:
            return False
        self._pairs.append((weight * dp, weight * dm))
        self._horizontal = self._solve_horizontal()
        return self._combine()

    def _solve_horizontal(self) -> tuple[float, float, int, int] | None:
        P = np.array([p for p, _ in self._pairs])
        M = np.array([m for _, m in self._pairs])
        singles = np.array([ml_scale(P[i], M[i], self.sigma_p, self.sigma_m) or 0.0 for i in range(len(P))])
        valid = singles > 0.0
        if not np.any(valid):
            return None
        med = float(np.median(singles[valid]))
        keep = valid & (singles >= 0.2 * med) & (singles <= 5.0 * med)
        lam = ml_scale(P[keep], M[keep], self.sigma_p, self.sigma_m)
        if lam is None or not math.isfinite(lam) or lam <= 0.0:
            return None
        var_stat = (self.sigma_m ** 2 + lam ** 2 * self.sigma_p ** 2) / max(float(np.sum(P[keep] ** 2)), 1e-12)
        sigma = math.sqrt(var_stat + (self.flow_scale_sigma * lam) ** 2)
        return lam, sigma, int(np.sum(keep)), int(len(P) - np.sum(keep))

    # ------------------------------------------------------------------- combine
    def _combine(self) -> bool:
        """Inverse-variance mean of the prior and the two channels."""
        parts = [(self.initial, self.prior_sigma * self.initial)]
        if self._vertical is not None:
            parts.append(self._vertical[:2])
        if self._horizontal is not None:
            parts.append(self._horizontal[:2])
        w = [1.0 / (s * s) for _, s in parts]
        lam = sum(wi * li for wi, (li, _) in zip(w, parts)) / sum(w)
        sigma = 1.0 / math.sqrt(sum(w))
        h, v = self._horizontal, self._vertical
        old = self.estimate
        self.estimate = ScaleEstimate(
            lam, confidence_of(lam, sigma), h[2] if h else 0, (h[3] if h else 0) + (v[2] if v else 0), sigma,
            vertical_nodes=len(self._nodes) if v else 0, vertical_sigma=v[1] if v else math.inf,
            horizontal_sigma=h[1] if h else math.inf)
        return lam != old.scale or sigma != old.sigma

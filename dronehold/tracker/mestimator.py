"""Tukey's biweight M-estimator, as PTAM uses it to down-weight outlier matches.

    sigma = max(1.4826 * median(|r|), sigma_min)
    w(r)  = (1 - (r / (c sigma))^2)^2   for |r| < c sigma, else 0,   c = 4.6851

The pose optimiser (`dronehold.tracker.pose`) calls `tukey_sigma` once per
iteration on the current residual norms and `tukey_weights` to re-weight the
Gauss-Newton normal equations. The mapper's bundle adjustment may use it too.
"""

from __future__ import annotations

import numpy as np

TUKEY_C = 4.6851            # 95 % efficiency on Gaussian noise
MAD_TO_SIGMA = 1.4826       # median absolute deviation -> standard deviation for a Gaussian


def tukey_sigma(residuals: np.ndarray, sigma_min: float = 0.4) -> float:
    """Robust scale of residual magnitudes (any shape); sigma_min when empty."""
    r = np.abs(np.asarray(residuals, float)).ravel()
    if r.size == 0:
        return float(sigma_min)
    return max(MAD_TO_SIGMA * float(np.median(r)), float(sigma_min))


def tukey_weights(residuals: np.ndarray, sigma: float, c: float = TUKEY_C) -> np.ndarray:
    """Per-residual weights in [0, 1]; zero beyond c * sigma."""
    if sigma <= 0.0:
        raise ValueError("Tukey sigma must be positive")
    u = np.asarray(residuals, float) / (c * sigma)
    w = (1.0 - u * u) ** 2
    return np.where(np.abs(u) < 1.0, w, 0.0)

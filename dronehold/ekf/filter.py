"""A thin interface over filterpy's ExtendedKalmanFilter for the 10-state model.

The delay compensator (`dronehold.ekf.delay`) is its only caller: it predicts
with the flight model (`dronehold.ekf.model`), updates with the sensor models
(`dronehold.ekf.sensors`), gates visual poses by Mahalanobis distance, and saves
and restores (x, P) to re-propagate late measurements. Nothing else in
dronehold touches filterpy, so the library could be swapped here alone.

filterpy's EKF predicts x = F x linearly; `_FlightEkf.predict_x` replaces that
with the non-linear f, and `predict` then does P = F P F^T + Q. Update is
filterpy's Joseph form (`_FlightEkf.update_with`: S inverted by numpy) with
K = P H^T S^-1, S = H P H^T + R, and a residual that wraps the yaw row:

    y = z - h(x)  (yaw row wrapped to [-180, 180))
    x = x + K y,  P = (I - K H) P (I - K H)^T + K R K^T
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from dronehold.ekf.model import N_STATE, YAW, FlightModel
from dronehold.ekf.sensors import Measurement
from dronehold.geometry import wrap_deg


class _FlightEkf(ExtendedKalmanFilter):
    """filterpy's EKF with the flight model as its state transition."""

    def predict_x(self, u=0):  # noqa: D401 - filterpy's hook
        # u carries the already computed x+ (the Jacobian had to be evaluated at x)
        self.x = u

    def predict(self, u=0):
        """filterpy's `predict` (x from `predict_x`, P = F P F^T + Q, the same
        products) without its copies of the prior, which nothing reads: the
        re-propagation over late measurements predicts ~40 000 times a minute."""
        self.x = u
        self.P = np.dot(self.F, self.P).dot(self.F.T) + self.Q

    def update_with(self, z: np.ndarray, H: np.ndarray, hx: np.ndarray, R: np.ndarray, residual) -> None:
        """filterpy's `update` (the same products in the same order) but S inverted by
        numpy: filterpy's calls scipy.linalg.inv, whose threaded OpenBLAS stalls on a busy
        2-core machine (6x6 inverse: median 8 us, p90 36 ms measured at load 15), numpy's
        does not (4 us, p90 4.5 us). Takes H and h(x) as arrays, not filterpy's callables;
        z, x_post and P_post (copies nothing here reads) are not kept."""
        PHT = np.dot(self.P, H.T)
        self.S = np.dot(H, PHT) + R
        self.SI = np.linalg.inv(self.S)
        self.K = PHT.dot(self.SI)
        self.y = residual(z, hx)
        self.x = self.x + np.dot(self.K, self.y)
        I_KH = self._I - np.dot(self.K, H)
        self.P = np.dot(I_KH, self.P).dot(I_KH.T) + np.dot(self.K, R).dot(self.K.T)
        self._log_likelihood = self._likelihood = self._mahalanobis = None   # filterpy's lazy figures: stale now


class Ekf:
    def __init__(self, model: FlightModel, x0: np.ndarray | None = None, P0: np.ndarray | None = None) -> None:
        self.model = model
        self._kf = _FlightEkf(dim_x=N_STATE, dim_z=1)
        self._kf.x = np.zeros((N_STATE, 1)) if x0 is None else np.asarray(x0, float).reshape(N_STATE, 1)
        self._kf.P = np.eye(N_STATE) if P0 is None else np.array(P0, float)
        self._q_cache: dict[float, np.ndarray] = {}

    # ------------------------------------------------------------------ state
    @property
    def x(self) -> np.ndarray:
        """Flat (10,) view of the state."""
        return self._kf.x[:, 0]

    @property
    def P(self) -> np.ndarray:
        return self._kf.P

    def set(self, x: np.ndarray, P: np.ndarray) -> None:
        self._kf.x = np.array(x, float).reshape(N_STATE, 1)
        self._kf.P = np.array(P, float)

    def snapshot(self) -> tuple[np.ndarray, np.ndarray]:
        return self._kf.x.copy(), self._kf.P.copy()

    def restore(self, snap: tuple[np.ndarray, np.ndarray]) -> None:
        self._kf.x = snap[0].copy()
        self._kf.P = snap[1].copy()

    # ---------------------------------------------------------------- predict
    def _Q(self, dt: float) -> np.ndarray:
        key = int(dt * 1e7 + 0.5)     # dt to 0.1 us: steps of one length share one Q
        Q = self._q_cache.get(key)
        if Q is None:
            if len(self._q_cache) > 256:
                self._q_cache.clear()
            Q = self._q_cache[key] = self.model.process_noise(dt)
        return Q

    def predict(self, dt: float, u: tuple[float, float, float, float] | None, flying: bool) -> None:
        """x = f(x, u, dt), P = F P F^T + Q(dt); dt in seconds (one step)."""
        if dt <= 0.0:
            return
        xn, F = self.model.step(self._kf.x[:, 0], u, dt, flying)
        self._kf.F = F
        self._kf.Q = self._Q(dt)
        self._kf.predict(u=xn.reshape(N_STATE, 1))

    # ----------------------------------------------------------------- update
    def mahalanobis2(self, m: Measurement) -> float:
        """Squared Mahalanobis distance y^T S^-1 y of a measurement before fusing it."""
        y = m.z - m.hx
        if m.yaw_row >= 0:
            y[m.yaw_row] = wrap_deg(y[m.yaw_row])
        S = m.H @ self._kf.P @ m.H.T + m.R
        return float(y @ np.linalg.solve(S, y))

    def update(self, m: Measurement) -> None:
        k = len(m.z)
        if k == 0:
            return
        self._kf.dim_z = k
        H, hx, yaw_row = m.H, m.hx.reshape(k, 1), m.yaw_row

        def residual(z: np.ndarray, h: np.ndarray) -> np.ndarray:
            y = z - h
            if yaw_row >= 0:
                y[yaw_row, 0] = wrap_deg(y[yaw_row, 0])
            return y

        self._kf.update_with(m.z.reshape(k, 1), H, hx, m.R, residual)
        x = self._kf.x
        x[YAW, 0] = wrap_deg(x[YAW, 0])
        # keep P exactly symmetric: round-off would otherwise accumulate over replays
        P = self._kf.P
        self._kf.P = 0.5 * (P + P.T)

    def inflate(self, indices: list[int], variance: float) -> None:
        """Forget what the filter knows about these components (re-anchoring):
        their rows/columns of P become variance * I."""
        P = self._kf.P
        for i in indices:
            P[i, :] = 0.0
            P[:, i] = 0.0
            P[i, i] = variance

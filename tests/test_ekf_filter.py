import copy

import numpy as np
import scipy.linalg

from dronehold.ekf import filter as ekf_filter
from dronehold.ekf.model import N_STATE


def test_filterpy_is_left_as_it_is():
    import filterpy.kalman.EKF as filterpy_ekf
    assert filterpy_ekf.linalg is scipy.linalg


def test_update_with_is_filterpys_update():
    rng = np.random.default_rng(3)
    kf = ekf_filter._FlightEkf(dim_x=N_STATE, dim_z=4)
    kf.x = rng.normal(size=(N_STATE, 1))
    A = rng.normal(size=(N_STATE, N_STATE))
    kf.P = A @ A.T + np.eye(N_STATE)
    H = rng.normal(size=(4, N_STATE))
    z, hx = rng.normal(size=(4, 1)), rng.normal(size=(4, 1))
    R = np.diag([0.1, 0.2, 0.3, 0.4])
    ours, theirs = copy.deepcopy(kf), copy.deepcopy(kf)
    ours.update_with(z, H, hx, R, np.subtract)
    theirs.update(z, lambda _x: H, lambda _x: hx, R=R)
    np.testing.assert_allclose(ours.x, theirs.x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ours.P, theirs.P, rtol=1e-12, atol=1e-12)

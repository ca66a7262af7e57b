"""Umeyama Sim(3) alignment and ATE."""

import numpy as np
import pytest

from dronehold.errors import DroneholdError
from dronehold.geometry import so3_exp
from dronehold.mapper.align import ate_rmse, path_length, umeyama_sim3


def test_umeyama_recovers_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(50, 3))
    R = so3_exp(np.array([0.3, -0.5, 1.2]))
    dst = 2.5 * src @ R.T + np.array([1.0, -2.0, 0.5])
    s, R_est, t = umeyama_sim3(src, dst)
    assert s == pytest.approx(2.5)
    np.testing.assert_allclose(R_est, R, atol=1e-9)
    np.testing.assert_allclose(t, [1.0, -2.0, 0.5], atol=1e-9)
    assert ate_rmse(src, dst) < 1e-9


def test_ate_measures_residual_noise():
    rng = np.random.default_rng(1)
    true = np.cumsum(rng.normal(0.0, 0.1, (200, 3)), axis=0)
    est = 0.5 * (true + rng.normal(0.0, 0.01, true.shape))
    # 1 cm per axis -> sqrt(3) cm in 3-D
    assert 0.014 < ate_rmse(est, true) < 0.021
    assert path_length(np.array([[0, 0, 0], [3, 4, 0], [3, 4, 1]])) == pytest.approx(6.0)


def test_umeyama_bad_input():
    with pytest.raises(DroneholdError):
        umeyama_sim3(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(DroneholdError):
        umeyama_sim3(np.zeros((5, 3)), np.ones((5, 3)))

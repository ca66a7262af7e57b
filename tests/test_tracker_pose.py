"""Tukey weights and the robust SE(3) pose optimisation."""

import numpy as np
import pytest

from dronehold.camera import Camera
from dronehold.config import Settings
from dronehold.geometry import invert, se3_exp, so3_log
from dronehold.tracker.mestimator import TUKEY_C, tukey_sigma, tukey_weights
from dronehold.tracker.pose import optimise_pose


def test_tukey_weights_shape():
    w = tukey_weights(np.array([0.0, 1.0, 2.0, TUKEY_C * 0.999, TUKEY_C, 10.0, -1.0]), 1.0)
    assert w[0] == 1.0
    assert w[1] == pytest.approx((1 - (1 / TUKEY_C) ** 2) ** 2)
    assert w[1] > w[2] > w[3] > 0.0
    assert w[4] == 0.0 and w[5] == 0.0
    assert w[6] == w[1]                                      # symmetric
    assert tukey_sigma(np.array([1.0, -1.0, 1.0, 100.0])) == pytest.approx(1.4826)
    assert tukey_sigma(np.zeros(5)) == 0.4                  # the floor
    with pytest.raises(ValueError):
        tukey_weights(np.ones(3), 0.0)


def _scene(seed=0, n=300):
    rng = np.random.default_rng(seed)
    cam = Camera.from_settings(Settings().camera)
    X = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1, 1, n), rng.uniform(2, 5, n)])
    return cam, X, rng


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pose_optimisation_recovers_a_perturbed_pose_with_outliers(seed):
    cam, X, rng = _scene(seed)
    T_true = se3_exp(np.array([0.05, -0.03, 0.1, 0.02, -0.04, 0.01]))
    Xc = X @ T_true[:3, :3].T + T_true[:3, 3]
    uv = cam.project(Xc)
    ok = cam.in_image(np.nan_to_num(uv, nan=-1), 2.0)
    X, uv = X[ok], uv[ok]
    levels = rng.integers(0, 4, len(X))
    uv = uv + rng.normal(0, 0.3, uv.shape) * (2.0 ** levels)[:, None]
    bad = rng.random(len(X)) < 0.25                        # a quarter are wrong matches
    ang = rng.uniform(0, 2 * np.pi, int(bad.sum()))
    uv[bad] += (rng.uniform(20, 60, len(ang)) * (2.0 ** levels[bad]))[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    T0 = se3_exp(np.array([0.15, 0.1, -0.1, -0.05, 0.06, 0.04])) @ T_true
    res = optimise_pose(cam, T0, X, uv, levels, iterations=20)
    dT = res.T_cam_from_map @ invert(T_true)
    assert np.linalg.norm(dT[:3, 3]) < 0.01
    assert np.degrees(np.linalg.norm(so3_log(dT[:3, :3]))) < 0.2
    # outliers are rejected (most get zero weight), inliers kept
    assert (res.weights[bad] == 0).mean() > 0.9
    assert (res.weights[~bad] > 0).mean() > 0.95
    # covariance: symmetric positive definite, and the true error is within a few sigma
    assert np.allclose(res.covariance_map, res.covariance_map.T)
    assert np.all(np.linalg.eigvalsh(res.covariance_map) > 0)
    c_true = invert(T_true)[:3, 3]
    c_est = invert(res.T_cam_from_map)[:3, 3]
    sd = np.sqrt(np.diag(res.covariance_map)[:3])
    assert np.all(np.abs(c_est - c_true) < 6 * sd + 1e-4)


def test_pose_optimisation_needs_enough_points():
    cam, X, _ = _scene()
    with pytest.raises(ValueError):
        optimise_pose(cam, np.eye(4), X[:3], np.zeros((3, 2)))


def test_projection_jacobian_matches_finite_differences():
    from dronehold.tracker.pose import projection_jacobian

    cam = Camera.from_settings(Settings().camera)            # strong barrel distortion
    Xc = np.array([[0.5, -0.3, 2.0], [-1.0, 0.4, 1.5], [0.0, 0.0, 3.0], [1.2, 0.6, 1.8]])
    uv, J = projection_jacobian(cam, Xc)
    assert np.allclose(uv, cam.project(Xc))
    eps = 1e-6
    num = np.stack([(cam.project(Xc + eps * np.eye(3)[k]) - uv) / eps for k in range(3)], axis=-1)
    assert np.allclose(J, num, atol=1e-3 * np.abs(num).max())

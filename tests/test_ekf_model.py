"""Flight model and measurement models: Jacobians against finite differences,
process noise shape, command mapping, angle unwrapping."""

import math

import numpy as np
import pytest

from dronehold.config import Settings
from dronehold.ekf import sensors
from dronehold.ekf.model import DZ, FlightModel, N_STATE, ROLL, YAW, control_from_command


def _numeric_jacobian(fn, x, eps=1e-6):
    J = np.zeros((len(fn(x)), len(x)))
    for k in range(len(x)):
        d = np.zeros(len(x))
        d[k] = eps
        J[:, k] = (fn(x + d) - fn(x - d)) / (2 * eps)
    return J


@pytest.mark.parametrize("u, flying", [((0.3, -0.4, 0.2, -0.5), True), (None, True), ((0.1, 0.1, 0.0, 0.4), False),
                                       ((0.9, -0.9, 1.0, 1.0), True)])
def test_flight_model_jacobian_matches_finite_differences(u, flying):
    model = FlightModel.from_settings(Settings().ekf)
    rng = np.random.default_rng(3)
    for _ in range(5):
        x = rng.normal(size=N_STATE) * np.array([1, 1, 1, 0.5, 0.5, 0.3, 8, 8, 60, 30])
        xn, F = model.step(x, u, 0.01, flying)
        J = _numeric_jacobian(lambda v: model.step(v, u, 0.01, flying)[0], x)
        assert np.allclose(F, J, atol=1e-6), np.abs(F - J).max()


def test_flight_model_tilt_accelerates_in_the_heading_frame():
    model = FlightModel.from_settings(Settings().ekf)
    # yaw 90 deg = facing world +x; nose down (negative pitch) accelerates forward = +x
    x = np.zeros(N_STATE)
    x[YAW] = 90.0
    x[ROLL + 1] = -5.0
    for _ in range(50):
        x, _ = model.step(x, None, 0.01, True)
    assert x[3] > 0.3 and abs(x[4]) < 1e-6
    # descent commands are doubled (tum_ardrone), so they settle at twice the speed
    up, down = np.zeros(N_STATE), np.zeros(N_STATE)
    for _ in range(1000):
        up, _ = model.step(up, (0, 0, 0, 0.5), 0.01, True)
        down, _ = model.step(down, (0, 0, 0, -0.5), 0.01, True)
    assert up[DZ] == pytest.approx(0.3, rel=1e-3) and down[DZ] == pytest.approx(-0.6, rel=1e-3)


def test_process_noise_is_symmetric_positive_semidefinite():
    Q = FlightModel.from_settings(Settings().ekf).process_noise(0.01)
    assert np.allclose(Q, Q.T)
    assert np.linalg.eigvalsh(Q).min() >= -1e-15
    assert Q[0, 0] > 0 and Q[YAW, YAW] > 0


def test_navdata_velocity_jacobian_matches_finite_differences():
    rng = np.random.default_rng(5)
    for _ in range(5):
        x = rng.normal(size=N_STATE) * 50
        fn = lambda v: sensors.navdata_measurement(v, 0, 0, 0, 0, 0.0, 0.0, 1, 1, 1, 1).hx  # noqa: E731
        m = sensors.navdata_measurement(x, 0, 0, 0, 0, 0.0, 0.0, 1, 1, 1, 1)
        assert np.allclose(m.H, _numeric_jacobian(fn, x), atol=1e-6)


def test_body_velocity_model_matches_the_frame_convention():
    # heading (sin psi, cos psi): at yaw 90 world +x is forward, world -y is right
    x = np.zeros(N_STATE)
    x[YAW] = 90.0
    x[3], x[4] = 1.0, -2.0
    m = sensors.navdata_measurement(x, 0, 0, 0, 0, None, None, 1, 1, 1, 1)
    assert m.hx[0] == pytest.approx(1.0) and m.hx[1] == pytest.approx(2.0)


def test_yaw_observation_is_unwrapped_next_to_the_state():
    assert sensors.unwrap_near(-179.0, 179.0) == pytest.approx(181.0)
    assert sensors.unwrap_near(179.0, -179.0) == pytest.approx(-181.0)
    x = np.zeros(N_STATE)
    x[YAW] = 179.5
    m = sensors.visual_measurement(x, np.zeros(3), -179.5, np.eye(3), 3.0)
    assert m.z[3] - m.hx[3] == pytest.approx(1.0)


def test_control_from_command():
    assert control_from_command("hover", 1, 1, 1, 1) == (0.0, 0.0, 0.0, 0.0)
    assert control_from_command("move", 0.1, -0.2, 0.3, 0.4) == (0.1, -0.2, 0.3, 0.4)
    assert control_from_command("move", 1.5, 0, 0, 0) is None
    assert control_from_command("move", math.nan, 0, 0, 0) is None
    assert control_from_command("land", 0, 0, 0, 0) is None


def test_models_take_every_value_from_the_ekf_settings():
    import dataclasses

    from dronehold.ekf.delay import NoiseModel
    from dronehold.ekf.scale import ScaleEstimator
    e = Settings().ekf
    # a distinct value per key, so a crossed wire in a from_settings shows
    names = [f.name for f in dataclasses.fields(e) if f.type in ("float", float)]
    e = dataclasses.replace(e, **{n: 1.0 + 0.01 * i for i, n in enumerate(names)}, vision_reanchor_after=7)
    noise = NoiseModel.from_settings(e)
    assert (noise.nav_velocity_good_m_s, noise.nav_velocity_lost_m_s, noise.nav_velocity_unlocked_m_s) == \
        (e.nav_velocity_sigma_m_s, e.nav_velocity_lost_sigma_m_s, e.nav_velocity_unlocked_sigma_m_s)
    assert (noise.nav_attitude_deg, noise.nav_yaw_deg, noise.nav_altitude_m, noise.vision_yaw_deg) == \
        (e.nav_attitude_sigma_deg, e.nav_yaw_sigma_deg, e.nav_altitude_sigma_m, e.vision_yaw_sigma_deg)
    assert (noise.reanchor_after, noise.reanchor_spread_m, noise.flow_unverified_drift_m_s) == \
        (7, e.vision_reanchor_spread_m, e.flow_unverified_drift_m_s)
    model = FlightModel.from_settings(e)
    assert (model.accel_sigma_xy, model.accel_sigma_z, model.attitude_sigma_deg_s, model.yaw_rate_sigma_deg_s2) == \
        (e.accel_sigma_xy, e.accel_sigma_z, e.attitude_sigma_deg_s, e.yaw_rate_sigma_deg_s2)
    est = ScaleEstimator.from_settings(e)
    assert (est.window_s, est.sigma_p, est.sigma_m, est.z_weight, est.min_motion_m, est.prior_sigma) == \
        (e.scale_window_s, e.scale_sigma_visual, e.scale_sigma_metric_m, e.scale_z_weight, e.scale_min_motion_m,
         e.scale_prior_sigma)

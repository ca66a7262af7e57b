"""Metric scale: the closed-form ML estimate, outlier pairs, and convergence in the
stage from a 30 % wrong start after a short vertical move (against the generator's
true scale)."""

import numpy as np
import pytest

from dronehold.bench import ekf_scenario as sc
from dronehold.config import EkfSettings
from dronehold.ekf.scale import ScaleEstimator, ml_scale


def estimator(**overrides) -> ScaleEstimator:
    """The shipped [ekf] estimator with some arguments replaced."""
    return ScaleEstimator.from_settings(EkfSettings(), **overrides)


def test_ml_scale_recovers_the_true_factor_from_exact_pairs():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(10, 3))
    for lam in (0.5, 1.0, 1.3, 4.0):
        for sp, sm in ((0.05, 0.1), (0.2, 0.01)):
            assert ml_scale(p, lam * p, sp, sm) == pytest.approx(lam, rel=1e-9)
    assert ml_scale(p, -p, 0.05, 0.1) is None   # no common motion: no estimate


def test_ml_scale_under_noise_is_close():
    rng = np.random.default_rng(1)
    mu = rng.normal(size=(200, 3))
    p = mu + 0.05 * rng.normal(size=mu.shape)
    m = 1.3 * mu + 0.1 * rng.normal(size=mu.shape)
    assert ml_scale(p, m, 0.05, 0.1) == pytest.approx(1.3, rel=0.02)


def test_outlier_pairs_are_rejected():
    rng = np.random.default_rng(2)
    est = estimator(sigma_m=0.1, prior_sigma=10.0)
    for i in range(30):
        d = rng.normal(size=3) * 0.5
        if i % 6 == 5:
            est.add_pair(d, 12.0 * d)           # a relocalisation jump: a wild single-pair ratio
        else:
            est.add_pair(d, 1.3 * d + 0.01 * rng.normal(size=3))
    assert est.estimate.rejected == 5
    assert est.estimate.scale == pytest.approx(1.3, rel=0.02)


def test_window_pairs_and_reset():
    est = estimator(window_s=1.0, sigma_m=0.1, prior_sigma=10.0, average=1)
    changed = [est.add(t, np.array([0, 0, t]), np.array([0, 0, 1.5 * t])) for t in np.arange(0.0, 5.01, 0.1)]
    assert sum(changed) >= 4
    assert est.estimate.scale == pytest.approx(1.5, rel=1e-4)   # (the weak prior pulls a hair)
    assert not est.add(4.0, np.zeros(3), np.zeros(3))      # older than what it has: ignored
    est.reset()
    assert est.estimate.scale == 1.0 and est.estimate.pairs == 0


@pytest.fixture(scope="module")
def scale_run():
    s = sc.Scenario(duration_s=14, true_scale=1.3, seed=4, navdata_hz=100,
                    waypoints=[(0, 0, 1.0, 0), (0, 0, 2.0, 0), (0, 0, 1.0, 0), (0, 0, 1.0, 0)],
                    waypoint_period_s=3.0)
    return sc.run_stage(sc.generate(s))


def test_scale_converges_from_30_percent_off_after_a_vertical_move(scale_run):
    truth = scale_run.flight.scenario.true_scale
    st = scale_run.states
    assert st[0].scale == 1.0
    within = [abs(s.scale / truth - 1.0) <= 0.05 for s in st]
    first = next(i for i, ok in enumerate(within) if ok)
    t_conv = st[first].t
    final_err = abs(st[-1].scale / truth - 1.0)
    print(f"scale: 1.0 -> {st[-1].scale:.3f} (true {truth}), within 5 % at t = {t_conv:.2f} s "
          f"(climb starts at 3 s), final error {100 * final_err:.1f} %")
    assert t_conv < 8.0
    assert all(within[first:])                 # and it stays there
    assert st[-1].scale_confidence > 0.4


def test_scaled_positions_track_truth_once_converged(scale_run):
    fig = sc.figures(scale_run, t_from=8.0)
    assert fig["filtered"] < 0.08
    assert fig["filtered"] < fig["navdata_integrated"]


# ---------------------------------------------------------------- vertical channel, confidence
from dronehold.ekf.scale import confidence_of, vertical_fit  # noqa: E402


def test_vertical_fit_recovers_the_slope_through_an_unknown_offset():
    rng = np.random.default_rng(5)
    mu = 0.02 * np.sin(np.linspace(0, 12, 120))           # a 2 cm bob (map units)
    v = mu + 0.001 * rng.normal(size=mu.size)
    m = 0.65 * mu + 1.1 + 0.001 * rng.normal(size=mu.size)   # the sonar height has its own zero
    lam, sigma, outliers = vertical_fit(v, m, 0.001, 0.001, 0.2, 0.2)
    assert lam == pytest.approx(0.65, rel=0.03)
    assert 0.0 < sigma < 0.03 * 0.65 and outliers == 0


def test_vertical_fit_sigma_is_honest_over_many_flights():
    """The claimed sigma matches the spread of the error: RMS of error / sigma ~ 1."""
    rng = np.random.default_rng(6)
    z = []
    for _ in range(300):
        mu = 0.03 * rng.normal(size=60)
        v = mu + 0.004 * rng.normal(size=60)
        m = 1.4 * mu + 0.003 * rng.normal(size=60)
        lam, sigma, _ = vertical_fit(v, m, 0.004, 0.003, 0.2, 0.2)
        z.append((lam - 1.4) / sigma)
    rms = float(np.sqrt(np.mean(np.square(z))))
    assert 0.8 < rms < 1.25, rms


def test_vertical_fit_leaves_a_missed_floor_step_out():
    rng = np.random.default_rng(7)
    mu = 0.05 * np.sin(np.linspace(0, 10, 100))
    v = mu + 0.001 * rng.normal(size=100)
    m = 0.8 * mu + 0.001 * rng.normal(size=100)
    m[40:43] += 0.15                                       # a table edge the odometry did not catch
    lam, _, outliers = vertical_fit(v, m, 0.001, 0.001, 0.2, 0.2)
    assert outliers == 3 and lam == pytest.approx(0.8, rel=0.02)


def test_vertical_fit_without_motion_says_nothing_or_little():
    rng = np.random.default_rng(8)
    v, m = 0.001 * rng.normal(size=50), 0.001 * rng.normal(size=50)
    r = vertical_fit(v, m, 0.001, 0.001, 0.2, 0.2)
    assert r is None or r[1] > 0.5      # pure noise: no confident scale


def test_confidence_is_the_probability_of_a_3_percent_error():
    assert confidence_of(1.0, 0.03) == pytest.approx(0.6827, abs=1e-3)   # 1 sigma = 3 %
    assert confidence_of(2.0, 0.03) == pytest.approx(0.9545, abs=1e-3)   # 2 sigma
    assert confidence_of(1.0, 0.3) < 0.1


def test_small_vertical_bobbing_alone_fixes_the_scale():
    """A hover: the height hold bobs 1.5 cm, no horizontal motion; the sonar heights
    still pull a 40 % wrong prior to the truth, with a confidence that says so."""
    rng = np.random.default_rng(9)
    est = estimator(average=1, correlation_s=0.05)    # this noise is white: every node counts
    true = 0.6
    for i in range(400):                                   # 20 s of nodes at 20 Hz
        t = 0.05 * i
        mu_z = 0.015 * np.sin(2 * np.pi * t / 3.0) / true  # map units
        vis = np.array([0.0, 0.0, mu_z + 0.002 * rng.normal()])
        met = np.array([0.01 * t, 0.0, 1.0 + true * mu_z + 0.003 * rng.normal()])   # flow drift in x
        est.add(t, vis, met)
    e = est.estimate
    assert e.scale == pytest.approx(true, rel=0.03)
    assert e.confidence > 0.5 and e.vertical_nodes > 100
    assert abs(e.scale - true) < 3 * e.sigma


def test_vertical_channel_is_unbiased_when_vision_is_much_noisier_than_the_sonar():
    """30 Hz visual heights with 3 cm noise, sonar heights with 5 mm, a 4 cm bob: the
    Deming ratio is measured from the nodes' own scatter, so the slope is not
    attenuated (with the configured 1 : 1 ratio it came out 4.6 % low)."""
    true, found = 0.7, []
    for seed in range(40):
        rng = np.random.default_rng(100 + seed)
        est = estimator(prior_sigma=10.0)                 # the data alone, no pull to 1.0
        for i in range(900):                              # 30 s
            t = i / 30.0
            mu = 0.04 * np.sin(2 * np.pi * t / 4.0) / true
            est.add(t, np.array([0.0, 0.0, mu + 0.03 * rng.normal()]),
                    np.array([0.0, 0.0, 1.0 + true * mu + 0.005 * rng.normal()]))
        found.append(est.estimate.scale)
    assert np.mean(found) == pytest.approx(true, rel=0.02)


def test_horizontal_pairs_never_claim_better_than_the_flow_scale_error():
    est = estimator(flow_scale_sigma=0.05, prior_sigma=10.0)
    rng = np.random.default_rng(10)
    for _ in range(60):
        d = np.append(rng.normal(size=2) * 0.5, 0.0)
        est.add_pair(d[:2], 1.05 * 0.9 * d[:2])            # a flow reading 5 % high
    e = est.estimate
    assert e.horizontal_sigma >= 0.05 * e.scale * 0.999
    assert abs(e.scale / 0.9 - 1.0) < 2 * e.sigma / 0.9    # the 5 % bias is inside the claim


@pytest.fixture(scope="module")
def climb_run():
    """The scale manoeuvre (30 cm up and down) in a map 35 % too large (true 0.65 m/unit)."""
    s = sc.Scenario(duration_s=16, true_scale=0.65, seed=11, navdata_hz=100, vision_sigma_m=0.005,
                    waypoints=[(0, 0, 1.0, 0), (0, 0, 1.3, 0), (0, 0, 1.0, 0), (0, 0, 1.0, 0), (0, 0, 1.0, 0)],
                    waypoint_period_s=3.0)
    return sc.run_stage(sc.generate(s))


def test_stage_scale_from_the_climb_and_its_sigma(climb_run):
    truth = climb_run.flight.scenario.true_scale
    last = climb_run.states[-1]
    print(f"scale {last.scale:.3f} +- {last.scale_sigma:.3f} (true {truth}), confidence {last.scale_confidence:.2f}")
    assert abs(last.scale / truth - 1.0) < 0.03
    assert last.scale_sigma > 0.0 and abs(last.scale - truth) < 3 * last.scale_sigma
    assert climb_run.states[0].scale_sigma == pytest.approx(0.3)    # the prior's, before any data

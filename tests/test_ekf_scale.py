"""Metric scale: the closed-form ML estimate, outlier pairs, and convergence in the
stage from a 30 % wrong start after a short vertical move (against the generator's
true scale)."""

import numpy as np
import pytest

from dronehold.bench import ekf_scenario as sc
from dronehold.ekf.scale import ScaleEstimator, ml_scale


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
    est = ScaleEstimator(window_s=2.0, sigma_p=0.05, sigma_m=0.1, z_weight=3.0, min_motion_m=0.1, prior_sigma=10.0)
    for i in range(30):
        d = rng.normal(size=3) * 0.5
        if i % 6 == 5:
            est.add_pair(d, 12.0 * d)           # a relocalisation jump: a wild single-pair ratio
        else:
            est.add_pair(d, 1.3 * d + 0.01 * rng.normal(size=3))
    assert est.estimate.rejected == 5
    assert est.estimate.scale == pytest.approx(1.3, rel=0.02)


def test_window_pairs_and_reset():
    est = ScaleEstimator(window_s=1.0, sigma_p=0.05, sigma_m=0.1, z_weight=3.0, min_motion_m=0.1, prior_sigma=10.0,
                         average=1)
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

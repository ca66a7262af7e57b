"""Coasting without vision over an optical flow the flow check has not verified
yet (no moving windows: right after the map starts tracking). A dead flow reads
~0 while the drone drifts; the filter's position sigma must say so, or the
controller's covariance failsafe has nothing to act on. Synthetic flights from
dronehold.bench.ekf_scenario (vision blacked out and the pilot hovering for 2 s in a
steady wind), figures against its truth."""

from __future__ import annotations

import numpy as np
import pytest

from dronehold.config import Settings
from dronehold.bench import ekf_scenario as scenario

BLACKOUT = (2.0, 4.0)


def _sigma_xy(s) -> float:
    P = np.array(s.covariance).reshape(10, 10)
    return float(np.sqrt(np.linalg.eigvalsh(P[:2, :2])[-1]))


def _fly(flow_locked: bool, drift_m_s: float | None = None, **kw):
    sc = scenario.Scenario(duration_s=5.0, seed=5, nav_flow_locked=flow_locked, waypoints=[(0.0, 0.0, 1.0, 0.0)],
                           blackouts=[BLACKOUT], hover_windows=[BLACKOUT], wind_mean_m_s2=(0.3, 0.0), **kw)
    settings = Settings() if drift_m_s is None else Settings().replace(ekf={"flow_unverified_drift_m_s": drift_m_s})
    return scenario.run_stage(scenario.generate(sc), settings)


def _at(run, t: float):
    """(sigma_xy, horizontal error) of the State at filter time t."""
    s = min(run.states, key=lambda s: abs(s.t - t))
    tr = run.flight.truth.position_at(s.t)[0]
    return _sigma_xy(s), float(np.hypot(s.x - tr[0], s.y - tr[1]))


@pytest.fixture(scope="module")
def dead():
    return _fly(False), _fly(False, 0.0)


def test_dead_flow_before_the_check_decided_grows_the_sigma_with_the_drift(dead):
    run, unchecked = dead
    s_mid, e_mid = _at(run, 3.0)
    s_end, e_end = _at(run, 3.9)
    u_end, ue_end = _at(unchecked, 3.9)
    print(f"dead flow, 1.0/1.9 s into the coast: sigma {s_mid:.2f}/{s_end:.2f} m, error {e_mid:.2f}/{e_end:.2f} m; "
          f"without the drift term sigma {u_end:.3f} m at error {ue_end:.2f} m")
    assert e_end > 0.5                              # the drone really drifted
    assert u_end < 0.05                             # ... and the old filter claimed a few cm
    assert s_end > 0.5 * e_end and s_mid > 0.5 * e_mid   # now within a factor 2 of the truth
    # the controller's bound (0.15 m) is crossed well before vision_coast_s (1 s)
    t_cross = next(s.t for s in run.states if s.t > BLACKOUT[0] and _sigma_xy(s) > Settings().failsafe.max_position_sigma_m)
    assert t_cross - BLACKOUT[0] < 0.7


def test_the_consider_term_leaves_the_coast_estimate_alone(dead):
    run, unchecked = dead
    a = np.array([[s.x, s.y, s.z] for s in run.states if s.t < BLACKOUT[1]])
    b = np.array([[s.x, s.y, s.z] for s in unchecked.states if s.t < BLACKOUT[1]])
    assert a.shape == b.shape and np.abs(a - b).max() < 1e-9


def test_vision_after_the_coast_is_taken_at_once_not_gated_out(dead):
    run, unchecked = dead
    s_after, e_after = _at(run, BLACKOUT[1] + 0.3)
    _, ue_after = _at(unchecked, BLACKOUT[1] + 0.3)
    # the overconfident filter gates the returning poses (metres off 6 sigma of 3 cm)
    assert ue_after > 0.8
    assert e_after < 0.3 and s_after < 0.08


def test_verified_flow_coasts_without_inflation():
    # the default synthetic flight moves between waypoints: the check verifies the lock first
    run = scenario.run_stage(scenario.generate(scenario.Scenario(duration_s=9.0, seed=5, blackouts=[(6.0, 8.0)],
                                                                 hover_windows=[(6.0, 8.0)])), Settings())
    assert run.stage.fusion.flow_verified
    sig = [_sigma_xy(s) for s in run.states if 6.0 <= s.t < 8.0]
    assert max(sig) < 0.05
    assert scenario.figures(run, t_from=6.0, t_to=8.0)["filtered"] < 0.1

"""The filter against the synthetic flight's ground truth: accuracy with late noisy
vision, prediction to command-effect time, blackout coasting and recovery, yaw
across +-180, a floor step, a navdata gap, out-of-order and duplicate packets,
gating and re-anchoring, and covariance health under random input (hypothesis)."""

import math

import numpy as np
import pytest
from hypothesis import given, settings as hsettings, strategies as st

from dronehold.config import Settings
from dronehold.bench import ekf_scenario as sc
from dronehold.ekf.delay import DelayedFusion, NavEntry, NoiseModel, VisionEntry
from dronehold.ekf.model import FlightModel
from dronehold.geometry import wrap_deg


def _errors(run):
    t = np.array([s.t for s in run.states])
    p = np.array([[s.x, s.y, s.z] for s in run.states])
    return t, np.linalg.norm(p - run.flight.truth.position_at(t), axis=1)


def _errors_at_own_scale(run):
    """Position errors against where the truth lies at the scale the filter applied: a
    visual position is anchor + scale * map position, so a scale off by k puts it
    k * (distance from the map's origin) off the truth, which is the scale estimator's
    error and not the fusion's."""
    t = np.array([s.t for s in run.states])
    p = np.array([[s.x, s.y, s.z] for s in run.states])
    k = np.array([s.scale for s in run.states]) / run.flight.scenario.true_scale - 1.0
    truth = run.flight.truth.position_at(t)
    return t, np.linalg.norm(p - (truth + k[:, None] * (truth - run.flight.anchor.t)), axis=1)


@pytest.fixture(scope="module")
def clean():
    return sc.run_stage(sc.generate(sc.Scenario(duration_s=11, seed=2)))


def test_filter_beats_raw_vision_and_navdata_integration(clean):
    fig = sc.figures(clean, t_from=3.0)
    print("RMSE m:", {k: round(v, 4) for k, v in fig.items()})
    assert fig["filtered"] < fig["raw_visual"]
    assert fig["filtered"] < fig["latest_visual_at_now"]
    assert fig["filtered"] < 0.5 * fig["navdata_integrated"]


def test_prediction_to_command_effect_time_beats_the_current_estimate(clean):
    fig = sc.figures(clean, t_from=3.0)
    assert clean.predicted[0].horizon_s == pytest.approx(0.1)
    assert clean.predicted[0].t == pytest.approx(clean.states[0].t + 0.1)
    print(f"at effect time: predicted {fig['predicted_at_effect']:.4f} m, current {fig['current_at_effect']:.4f} m")
    assert fig["predicted_at_effect"] < 0.85 * fig["current_at_effect"]


def _same_time_states_name_a_newer_pose(states) -> bool:
    """A State at the time of the one before it is the fast path's, right after a fused
    visual pose: it must name a newer pose than the one before it."""
    return all(b.vision_fused_t > a.vision_fused_t for a, b in zip(states, states[1:]) if b.t == a.t)


def test_one_state_and_prediction_per_navdata_and_per_fused_pose(clean):
    navs = sum(1 for _, m in clean.flight.deliveries if type(m).__name__ == "Navdata")
    poses = sum(1 for _, m in clean.flight.deliveries if type(m).__name__ == "VisualPose")
    assert len(clean.states) == len(clean.predicted)
    assert navs < len(clean.states) <= navs + poses
    assert _same_time_states_name_a_newer_pose(clean.states)
    s = clean.states[-1]
    P = np.array(s.covariance).reshape(10, 10)
    assert np.allclose(P, P.T) and np.linalg.eigvalsh(P).min() > 0
    assert s.flying and s.battery_pct == 80 and s.vision == "good"


def test_vision_blackout_coasts_and_recovers():
    # the pilot lets go (hover) and a steady wind pushes the drone during a 2 s blackout;
    # "back" is measured against the same flight without the blackout. 4 m from the map's
    # origin each flight's error is mostly its scale estimate's (0.5 % = 2 cm), and the
    # twins' estimates differ (the blackout flight misses 2 s of height nodes and a
    # horizontal pair), so both are measured at their own applied scale
    common = dict(duration_s=12, seed=3, navdata_hz=100, hover_windows=[(7.5, 10.0)], wind_mean_m_s2=(0.4, -0.3))
    run = sc.run_stage(sc.generate(sc.Scenario(blackouts=[(8.0, 10.0)], **common)))
    twin = sc.run_stage(sc.generate(sc.Scenario(**common)))
    t, err = _errors_at_own_scale(run)
    t_twin, err_twin = _errors_at_own_scale(twin)
    excess = err - np.interp(t, t_twin, err_twin)
    drift = float(np.linalg.norm(run.flight.truth.position_at(10.0) - run.flight.truth.position_at(8.0)))
    before = float(np.sqrt(np.mean(err[(t > 5) & (t < 8)] ** 2)))
    at_end = sc.error_at(run, 9.99)
    nav_only = sc.figures(run, t_from=8.0, t_to=10.0)["navdata_integrated"]
    back = next((float(tt - 10.0) for tt in t[t >= 10.0] if np.all(excess[(t >= tt) & (t < tt + 0.5)] < 0.02)), None)
    print(f"blackout: drone drifted {drift:.2f} m; error before {before:.3f} m, at the end of 2 s {at_end:.3f} m "
          f"(navdata-only {nav_only:.3f} m RMSE); within 2 cm of the no-blackout flight {back} s after vision returns")
    assert drift > 1.0
    assert {x.vision for x in run.states if 8.7 < x.t < 10.0} == {"lost"}
    # no scale update without vision: the scale in use stays what it was when vision went
    assert len({x.scale for x in run.states if 8.3 < x.t < 10.0}) == 1
    assert at_end < 0.25
    print(f"excess after 11 s {excess[t >= 11.0].max():.3f} m")
    assert back is not None and back < 1.0
    assert excess[t >= 11.0].max() < 0.03
    jumps = np.abs(np.diff(np.array([[x.x, x.y, x.z] for x in run.states]), axis=0)).max()
    assert jumps < 0.05


def test_yaw_across_180_has_no_jump():
    run = sc.run_stage(sc.generate(sc.Scenario(duration_s=10, navdata_hz=50, start_yaw_deg=170.0, waypoints=[
        (0.3, 0.3, 1.0, -170.0), (0.0, 0.5, 1.0, 175.0), (0.2, 0.0, 1.0, -160.0)])))
    yaw = np.array([s.yaw_deg for s in run.states])
    assert yaw.min() < -170 and yaw.max() > 170        # it did cross
    assert np.all((yaw >= -180) & (yaw < 180))
    steps = np.abs([wrap_deg(a - b) for a, b in zip(yaw[1:], yaw[:-1])])
    assert steps.max() < 2.0
    t = np.array([s.t for s in run.states])
    yerr = np.abs([wrap_deg(a - b) for a, b in zip(yaw, run.flight.truth.yaw_at(t))])
    assert yerr[t > 2].max() < 5.0
    assert sc.figures(run)["filtered"] < 0.08


def test_floor_step_is_not_motion():
    # a 0.5 m table under the drone's path: the ultrasonic jumps, the height does not
    run = sc.run_stage(sc.generate(sc.Scenario(duration_s=10, navdata_hz=50, floor_boxes=[(0.2, 5.0, -5.0, 5.0, 0.5)])))
    assert run.stage.fusion.counters.floor_steps >= 2
    t = np.array([s.t for s in run.states])
    zerr = np.abs(np.array([s.z for s in run.states]) - run.flight.truth.position_at(t)[:, 2])
    assert zerr[t > 1].max() < 0.1


def test_floor_step_without_vision_keeps_height():
    s = sc.Scenario(duration_s=8, navdata_hz=50, floor_boxes=[(0.2, 5.0, -5.0, 5.0, 0.5)], blackouts=[(0.0, 8.0)])
    run = sc.run_stage(sc.generate(s))
    t = np.array([x.t for x in run.states])
    zerr = np.abs(np.array([x.z for x in run.states]) - run.flight.truth.position_at(t)[:, 2])
    assert run.stage.fusion.counters.floor_steps >= 1
    assert zerr.max() < 0.1


def test_navdata_gap_no_jump_and_recovers():
    run = sc.run_stage(sc.generate(sc.Scenario(duration_s=10, navdata_hz=50, nav_gaps=[(6.0, 6.5)])))
    t, err = _errors(run)
    gap = np.flatnonzero(np.diff(t) > 0.4)
    assert len(gap) == 1
    i = gap[0]
    assert err[i + 1] < 0.15                         # the first state after the gap
    assert err[(t > 7.0)].max() < 0.1


def test_out_of_order_and_duplicate_navdata_match_a_clean_run():
    base = sc.Scenario(duration_s=10, seed=5, navdata_hz=50)
    clean_run = sc.run_stage(sc.generate(base))
    messy = sc.run_stage(sc.generate(sc.Scenario(duration_s=10, seed=5, navdata_hz=50, swap_every=7, duplicate_every=5)))
    assert messy.stage.duplicates > 0
    assert messy.stage.fusion.counters.navdata_late > 0
    t = np.array([s.t for s in messy.states])
    assert np.all(np.diff(t) >= 0)                    # published states never go back in time
    assert _same_time_states_name_a_newer_pose(messy.states)
    a, b = sc.figures(clean_run)["filtered"], sc.figures(messy)["filtered"]
    assert b < a + 0.01


def test_outlier_poses_are_gated_and_counted():
    base = sc.Scenario(duration_s=10, navdata_hz=50)
    clean_fig = sc.figures(sc.run_stage(sc.generate(base)))
    s = sc.Scenario(duration_s=10, navdata_hz=50, vision_outlier_every=10)
    run = sc.run_stage(sc.generate(s))
    n_outliers = sum(1 for _, m in run.flight.deliveries
                     if type(m).__name__ == "VisualPose" and m.quality == "good" and m.frame_number % 10 == 0)
    info = run.stage.info()
    assert n_outliers - 1 <= info["vision_gated"] <= n_outliers + 5 and info["vision_reanchored"] == 0
    fig = sc.figures(run)
    assert fig["raw_visual"] > 0.3                      # the outliers are big ...
    assert fig["filtered"] < clean_fig["filtered"] + 0.01   # ... and leave no mark
    events = [e for e in run.stage._events]
    assert events == []                                  # all handed out already


def test_relocalisation_into_a_shifted_map_reanchors():
    shift = np.array([0.6, -0.4, 0.0])
    run = sc.run_stage(sc.generate(sc.Scenario(duration_s=10, navdata_hz=50, relocalise_at_s=5.0, relocalise_shift_m=tuple(shift))))
    assert run.stage.info()["vision_reanchored"] == 1
    t = np.array([s.t for s in run.states])
    p = np.array([[s.x, s.y, s.z] for s in run.states])
    err_to_map = np.linalg.norm(p - run.flight.truth.position_at(t) - shift, axis=1)
    assert err_to_map[t > 6.5].max() < 0.12


def _fusion():
    e = Settings().ekf
    return DelayedFusion(FlightModel.from_settings(e), NoiseModel.from_settings(e), 0.01, 1.0)


@hsettings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["nav", "vis", "late_vis", "late_nav"]),
                          st.floats(0.0, 0.05), st.floats(-3, 3), st.floats(-20, 20),
                          st.floats(-400, 400), st.floats(0, 3)), min_size=5, max_size=60))
def test_covariance_stays_symmetric_positive_definite(seq):
    f = _fusion()
    t = 0.0
    for kind, dt, v, ang, yaw, alt in seq:
        t += dt
        if kind in ("nav", "late_nav"):
            tt = t - 0.2 if kind == "late_nav" else t
            f.add_navdata(NavEntry(tt, v, -v, ang, -ang, wrap_deg(yaw), alt, True, kind == "nav"))
        else:
            tt = t - 0.12 if kind == "late_vis" else t
            f.add_vision(VisionEntry(tt, np.array([v, -v, alt]), yaw, np.eye(3) * 0.03 ** 2))
        P = f.ekf.P
        assert np.all(np.isfinite(P)) and np.all(np.isfinite(f.ekf.x))
        assert np.allclose(P, P.T, atol=1e-9)
        assert np.linalg.eigvalsh(P).min() > 0
        assert -180.0 <= f.ekf.x[8] < 180.0
    xp, Pp = f.predict_ahead(0.1, 0.025)
    assert np.linalg.eigvalsh(0.5 * (Pp + Pp.T)).min() > 0 and math.isfinite(xp[0])


def _nav_entry(t, k):
    return NavEntry(t, 0.2 + 0.01 * math.sin(k), 0.05, 1.0, -2.0, wrap_deg(179.0 + 2.0 * t * 10), 1.0 + 0.1 * t, True, True)


def test_late_measurements_give_the_in_order_result():
    """Re-propagation applies every measurement at its time: delivering a navdata packet
    late, and a visual pose 120 ms late, ends in the same filter as delivering both in
    time order (a pose at exactly a navdata's time included)."""
    times = [round(0.005 * k, 6) for k in range(60)]
    pose = VisionEntry(times[20], np.array([0.1, 0.0, 1.05]), -179.0, np.eye(3) * 0.03 ** 2)
    in_order = _fusion()
    for k, t in enumerate(times):
        in_order.add_navdata(_nav_entry(t, k))
        if k == 20:
            in_order.add_vision(VisionEntry(pose.t, pose.position_m, pose.yaw_deg, pose.R_position))
            in_order.add_navdata(_nav_entry(times[20] + 0.0025, 99))
    late = _fusion()
    for k, t in enumerate(times):
        if k == 30:
            continue                                   # packet 30 arrives after packet 40
        late.add_navdata(_nav_entry(t, k))
        if k == 40:
            late.add_navdata(_nav_entry(times[30], 30))
        if k == 44:                                    # the pose arrives 120 ms after its capture
            late.add_vision(VisionEntry(pose.t, pose.position_m, pose.yaw_deg, pose.R_position))
        if k == 50:                                    # a packet between the pose and the next one, late:
            late.add_navdata(_nav_entry(times[20] + 0.0025, 99))   # replays from the snapshot at the pose's time
    assert late.counters.replays == 3 and late.counters.navdata_late == 2
    assert np.allclose(late.ekf.x, in_order.ekf.x, atol=1e-9)
    assert np.allclose(late.ekf.P, in_order.ekf.P, atol=1e-12)

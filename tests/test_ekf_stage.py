"""EkfStage as a pipeline stage: message shapes, flying/battery, bad input as
MessageError, a map without an anchor, a new map resetting the scale, sparse
events, and the bench's command line."""

import json

import numpy as np
import pytest

from dronehold.config import Settings
from dronehold.bench import ekf as bench
from dronehold.bench import ekf_scenario as sc
from dronehold.ekf.stage import EkfStage, is_flying
from dronehold.errors import MessageError
from dronehold.messages import Command, Event, MapUpdate, Navdata, PredictedState, State, VisualPose, decode, encode


def _nav(t, seq, **kw):
    base = dict(t=t, drone_seq=seq, state=1, ctrl_state=4 << 16, battery_pct=55, altitude_m=1.0)
    base.update(kw)
    return Navdata(**base)


def test_navdata_gives_state_and_prediction_that_encode():
    stage = EkfStage(Settings())
    assert stage.name == "ekf" and set(stage.inputs) == {Navdata, VisualPose, Command, MapUpdate}
    out = []
    for i in range(20):
        out = stage.handle(_nav(i * 0.005, i + 1))
    state, pred = out
    assert isinstance(state, State) and type(pred) is PredictedState
    assert pred.horizon_s == Settings().delays.control_s and pred.t == pytest.approx(state.t + pred.horizon_s)
    assert len(state.covariance) == 100 and state.flying and state.battery_pct == 55
    assert state.z == pytest.approx(1.0, abs=0.02) and state.vision == "lost" and state.scale == 1.0
    for m in (state, pred):
        assert decode(encode(m)) == m


def test_flying_from_state_bit_or_ctrl_state():
    assert is_flying(Navdata(state=1, ctrl_state=2 << 16))
    assert is_flying(Navdata(state=0, ctrl_state=3 << 16))
    assert not is_flying(Navdata(state=0, ctrl_state=2 << 16))


def test_commands_drive_the_prediction():
    stage = EkfStage(Settings())
    for i in range(10):
        stage.handle(_nav(i * 0.005, i + 1))
    # a hard nose-down command acting within the horizon tilts the predicted state forward
    stage.handle(Command(t=0.0, kind="move", pitch=-0.5))
    _, pred = stage.handle(_nav(0.05, 11))
    assert pred.pitch_deg < -3.0
    stage2 = EkfStage(Settings())
    for i in range(11):
        out = stage2.handle(_nav(i * 0.005, i + 1))
    assert abs(out[1].pitch_deg) < 0.5


@pytest.mark.parametrize("msg", [
    VisualPose(t=0.01, quality="good", T_map_from_cam=[1.0] * 15),
    VisualPose(t=0.01, quality="good", T_map_from_cam=[float("nan")] * 16),
    MapUpdate(map_id=2, world_from_map=[1.0, 0, 0]),
    MapUpdate(map_id=2, world_from_map=[-1.0, 0, 0, 0, 1, 0, 0, 0]),
    Command(t=float("nan"), kind="move"),
    VisualPose(t=0.01, quality="good", T_map_from_cam=[1.0] * 16),
    VisualPose(t=float("inf"), quality="good", T_map_from_cam=[1.0] * 16),
])
def test_bad_input_is_a_message_error(msg):
    stage = EkfStage(Settings())
    stage.handle(_nav(0.0, 1))
    with pytest.raises(MessageError):
        stage.handle(msg)


def test_non_finite_navdata_is_a_message_error():
    stage = EkfStage(Settings())
    with pytest.raises(MessageError):
        stage.handle(_nav(0.0, 1, vx_m_s=float("inf")))


def test_map_without_anchor_is_anchored_at_the_filter():
    flight = sc.generate(sc.Scenario(duration_s=6, navdata_hz=50))
    flight.deliveries = [d for d in flight.deliveries if not isinstance(d[1], MapUpdate)]
    run = sc.run_stage(flight)
    info = run.stage.info()
    assert info["self_anchored"] == [1] and info["vision_fused"] > 100
    assert sc.figures(run)["filtered"] < 0.1


def test_new_map_resets_scale_and_reports_it():
    flight = sc.generate(sc.Scenario(duration_s=8, navdata_hz=50, true_scale=1.3,
                                     waypoints=[(0, 0, 1.0, 0), (0, 0, 2.0, 0)], waypoint_period_s=2.0))
    run = sc.run_stage(flight)
    stage = run.stage
    assert stage.scale > 1.1
    out = stage.handle(MapUpdate(t=8.0, map_id=2, reset=True, world_from_map=flight.anchor.to_list()))
    assert stage.scale == 1.0 and stage.map_id == 2 and stage.scale_confidence == 0.0
    assert any(isinstance(e, Event) and e.name == "map_changed" for e in out)


def test_events_are_sparse():
    flight = sc.generate(sc.Scenario(duration_s=8, navdata_hz=50, vision_outlier_every=5))
    stage = EkfStage(Settings())
    events = [o for _, m in flight.deliveries for o in stage.handle(m) if isinstance(o, Event)]
    gated = [e for e in events if e.name == "vision_gated"]
    assert stage.info()["vision_gated"] > 20
    assert 1 <= len(gated) <= 8 / 2.0 + 1
    assert stage.info()["navdata_us"] > 0


def test_bench_json(capsys):
    assert bench.main(["--json", "--duration", "5", "--navdata-hz", "50"]) == 0
    data = json.loads(capsys.readouterr().out)
    acc = data["accuracy"]
    assert acc["filtered"] < acc["navdata_integrated"]
    assert data["timing_us"]["predict"] > 0 and data["timing_us"]["replay_per_visual_pose"] > 0
    assert "error_at_end_m" in data["blackout"] and "converged_after_s" in data["scale"]


def test_bench_rejects_bad_arguments():
    assert bench.main(["--duration", "nope"]) == 2


def test_tick_bridges_demo_mode_navdata_to_30_hz_but_not_a_silent_link():
    s = Settings()
    stage = EkfStage(s)
    published = []
    navdata_period = 13 * 0.005                     # demo mode: every 13th 200 Hz sample
    k_nav = 0
    for i in range(int(3.0 * 60)):                  # host clock, ticks at 60 Hz
        now = i / 60.0
        while k_nav * navdata_period + s.delays.navdata_s <= now and k_nav * navdata_period < 2.0:
            published += stage.handle(_nav(k_nav * navdata_period, k_nav + 1, demo=True, vx_m_s=0.5))
            k_nav += 1
        published += stage.tick(now)
    states = [m for m in published if type(m) is State]
    preds = [m for m in published if type(m) is PredictedState]
    t = np.array([m.t for m in states])
    in_flight = t[(t > 0.5) & (t < 1.9)]
    assert len(in_flight) / 1.4 >= 30.0               # >= 30 Hz with 15 Hz navdata
    assert np.all(np.diff(t) > 0) and len(preds) == len(states)
    assert t.max() < 2.0 + 0.1                         # navdata stopped at 2 s: no states beyond 0.1 s
    bridged = [m for m in states if m.t > m.source_t + 1e-9]
    assert bridged and all(m.t - m.source_t <= 0.1 for m in bridged)

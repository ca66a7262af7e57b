"""The short path from a frame to its command, and the cheaper replay that must
compute exactly what it computed before:

- the EKF publishes right after it fuses a visual pose, the state naming it;
- the controller answers a state naming a new frame at once (send_now);
- the link sends a command the drone does not have yet at once, the same PCMD
  again waits for the cadence; its meter times its own hop and hands out every
  sample once;
- the flight model's F built from floats, the prediction without filterpy's
  prior copies, the field validators compiled once: the same numbers / verdicts
  as the straightforward forms they replace;
- replay loading decodes only what it replays and counts the rest right."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dronehold.bench import ekf_scenario as sc
from dronehold.config import Settings
from dronehold.controller.stage import ControllerStage
from dronehold.ekf.filter import Ekf
from dronehold.ekf.stage import EkfStage
from dronehold.ekf.model import DEG, DX, DY, DYAW, DZ, PITCH, ROLL, X, YAW, Z, FlightModel
from dronehold.errors import MessageError
from dronehold.link.core import LinkCore
from dronehold.link.latency import LatencyMeter
from dronehold.messages import (Command, Navdata, PredictedState, State, VisualPose, decode, encode, from_dict)


# ----------------------------------------------------------------------- ekf

def test_ekf_publishes_a_state_naming_the_pose_right_after_fusing_it():
    flight = sc.generate(sc.Scenario(duration_s=4, navdata_hz=50))
    stage = EkfStage(Settings())
    last_nav_t = None
    answered = 0
    for arrival, msg in flight.deliveries:
        if isinstance(msg, VisualPose):
            msg = msg.replace(t_arrival=arrival)
        fused_before = stage.fusion.counters.vision_fused
        out = stage.handle(msg)
        states = [o for o in out if type(o) is State]
        preds = [o for o in out if type(o) is PredictedState]
        if isinstance(msg, Navdata) and states:
            last_nav_t = states[0].t
        if not isinstance(msg, VisualPose):
            continue
        if stage.fusion.counters.vision_fused > fused_before:
            # at once, at the same "now" as the navdata before, the pose named
            assert len(states) == 1 and len(preds) == 1
            assert states[0].t == last_nav_t and states[0].vision_fused_t == msg.t
            assert preds[0].pose_t_arrival == msg.t_arrival == arrival
            answered += 1
    assert answered > 50
    # a lost pose is not fused: no state for it
    assert stage.handle(VisualPose(t=last_nav_t - 0.1, t_arrival=last_nav_t, quality="lost")) == []


# ----------------------------------------------------------------- controller

def _pred(t: float, frame_t: float = 0.0) -> PredictedState:
    return PredictedState(t=t + 0.1, horizon_s=0.1, vision="good", flying=True, pose_t_arrival=frame_t)


def test_controller_answers_a_state_naming_a_new_frame_at_once():
    c = ControllerStage(Settings())
    c.handle(Navdata(t=1.0, t_arrival=1.03, ctrl_state=4 << 16, battery_pct=80))
    assert [m for m in c.handle(_pred(1.0)) if isinstance(m, Command)]        # the first state: a command
    # the EKF's state on the pose, same navdata time, 2 ms after the last command: at once
    cmds = [m for m in c.handle(_pred(1.0, frame_t=1.002)) if isinstance(m, Command)]
    assert len(cmds) == 1 and cmds[0].send_now and cmds[0].frame_t_arrival == 1.002
    # the same frame named again (the next navdata's state) is not new: nothing before the period
    assert [m for m in c.handle(_pred(1.005, frame_t=1.002)) if isinstance(m, Command)] == []
    # the pose message itself, arriving after the state that holds it, claims nothing more
    c.handle(VisualPose(t=0.9, t_arrival=1.002, quality="good"))
    assert [m for m in c.handle(_pred(1.010, frame_t=1.002)) if isinstance(m, Command)] == []


# ----------------------------------------------------------------------- link

def test_link_sends_a_new_command_at_once_and_the_same_one_at_its_slot():
    core = LinkCore(Settings())
    core.on_message(Command(t=1.0, kind="move", pitch=-0.1, state_t=0.99), now=1.001)
    assert core.urgent and core.urgent_gap_s == pytest.approx(Settings().link.early_send_gap_s)
    core.datagrams_due(1.002)
    assert not core.urgent
    # the same PCMD again changes nothing on the drone: it waits for the cadence
    core.on_message(Command(t=1.02, kind="move", pitch=-0.1, state_t=1.01), now=1.021)
    assert not core.urgent
    core.datagrams_due(1.032)
    core.on_message(Command(t=1.04, kind="move", pitch=-0.2, state_t=1.03), now=1.041)
    assert core.urgent
    off = LinkCore(Settings().replace(link={"send_early": False}))
    off.on_message(Command(t=1.0, kind="move", pitch=-0.1), now=1.0)
    assert not off.urgent


def test_meter_times_the_link_hop_and_hands_every_sample_out_once():
    m = LatencyMeter()
    m.navdata(Navdata(t=0.99, t_arrival=1.0))
    a = Command(t=1.0, state_t=0.99, frame_t_arrival=0.98)
    m.command(a, 1.004)
    m.sent(a, 1.010)
    new = m.take_new()
    assert new["command_to_at"] == pytest.approx([6.0]) and new["frame_to_at"] == pytest.approx([30.0])
    assert new["navdata_to_at"] == pytest.approx([10.0]) and new["frame_to_command"] == pytest.approx([24.0])
    assert m.take_new() == {}
    # a command sent after a newer one replaced it at hand-off has no link hop of its own
    b, c = Command(t=1.02, state_t=1.0), Command(t=1.021, state_t=1.0)
    m.command(b, 1.021)
    m.command(c, 1.022)
    m.sent(b, 1.03)
    assert "command_to_at" not in m.take_new()
    # the summary (TUI, status) keeps its four figures
    assert {k.rsplit("_", 1)[0] for k in m.summary()} <= {"frame_to_command", "navdata_to_command",
                                                           "frame_to_at", "navdata_to_at"}


# ------------------------------------------------------------ replay equivalence

def _step_by_elements(model: FlightModel, x, u, dt, flying):
    """The flight model's step the way it was written before (F by element
    assignment): the float-built F must equal it bit for bit."""
    c1, c2, c3, c4, c5, c6, c7, c8 = model.c
    px, py, pz, vx, vy, vz, phi, theta, psi, dpsi = x.tolist()
    F = np.eye(10)
    if u is not None:
        F[ROLL, ROLL] = F[PITCH, PITCH] = 1.0 - dt * c3
        F[DYAW, DYAW] = 1.0 - dt * c5
        F[DZ, DZ] = 1.0 - dt * c7
    F[YAW, DYAW] = dt
    if flying:
        sp, cp = math.sin(phi * DEG), math.cos(phi * DEG)
        st, ct = math.sin(theta * DEG), math.cos(theta * DEG)
        ss, cs = math.sin(psi * DEG), math.cos(psi * DEG)
        k = dt * c1 * c2 * DEG
        F[DX, DX] = F[DY, DY] = 1.0 - dt * c1
        F[DX, ROLL], F[DX, PITCH], F[DX, YAW] = k * (cs * cp * ct), k * (-cs * sp * st - ss * ct), k * (-ss * sp * ct - cs * st)
        F[DY, ROLL], F[DY, PITCH], F[DY, YAW] = k * (-ss * cp * ct), k * (ss * sp * st - cs * ct), k * (-cs * sp * ct + ss * st)
    half = 0.5 * dt
    F[X:Z + 1] = half * F[DX:DZ + 1]
    F[X:Z + 1, DX:DZ + 1] += half * np.eye(3)
    F[0, 0] = F[1, 1] = F[2, 2] = 1.0
    return F


def test_flight_model_jacobian_is_the_element_wise_one_bit_for_bit():
    model = FlightModel.from_settings(Settings().ekf)
    rng = np.random.default_rng(7)
    for _ in range(200):
        x = rng.normal(size=10) * np.array([1, 1, 1, 0.5, 0.5, 0.3, 8, 8, 120, 30])
        u = None if rng.random() < 0.3 else tuple(rng.uniform(-1, 1, 4))
        dt, flying = float(rng.uniform(0.001, 0.02)), bool(rng.random() < 0.7)
        _, F = model.step(x, u, dt, flying)
        assert np.array_equal(F, _step_by_elements(model, x, u, dt, flying))


def test_prediction_is_filterpys_bit_for_bit():
    from filterpy.kalman import ExtendedKalmanFilter

    model = FlightModel.from_settings(Settings().ekf)
    ekf = Ekf(model, x0=np.arange(10) * 0.1, P0=np.diag(np.arange(1, 11) * 0.01))
    ref = ExtendedKalmanFilter(dim_x=10, dim_z=1)
    ref.x, ref.P = ekf._kf.x.copy(), ekf.P.copy()
    for i in range(50):
        u = (0.1, -0.2, 0.05, 0.3) if i % 3 else None
        xn, F = model.step(ref.x[:, 0], u, 0.005, True)
        ref.F, ref.Q = F, model.process_noise(0.005)
        ExtendedKalmanFilter.predict(ref)       # filterpy's own: x = F x, then the same P
        ref.x = xn.reshape(10, 1)               # ... with the non-linear x, as the EKF's hook does
        ekf.predict(0.005, u, True)
        assert np.array_equal(ekf.P, ref.P) and np.array_equal(ekf.x, ref.x[:, 0])


@pytest.mark.parametrize("d, ok", [
    ({"t": 1, "x": 2, "flying": True, "battery_pct": 3, "vision": "good"}, True),
    ({"t": True}, False), ({"battery_pct": 1.5}, False), ({"battery_pct": True}, False),
    ({"flying": 1}, False), ({"vision": 3}, False), ({"covariance": [1, 2.5]}, True),
    ({"covariance": [1, "a"]}, False), ({"nope": 1}, False),
])
def test_compiled_validators_keep_the_verdicts(d, ok):
    full = {"type": "state", "v": 1, **d}
    if ok:
        st = from_dict(full)
        assert type(st.t) is float and decode(encode(st)) == st
    else:
        with pytest.raises(MessageError):
            from_dict(full)


def test_replay_loading_decodes_what_it_replays_and_counts_the_rest(tmp_path):
    from dronehold.messages import LinkBytes, OperatorRequest
    from dronehold.recorder.mcapfile import RecordingWriter
    from dronehold.recorder.replay import load_recording

    path = tmp_path / "r.mcap"
    w = RecordingWriter(path, Settings())
    for i in range(5):
        w.write(LinkBytes(t=0.1 * i, channel="navdata", data=b"n%d" % i))
        w.write(State(t=0.1 * i, x=float(i)))
        w.write(PredictedState(t=0.1 * i))
    w.write(LinkBytes(t=0.6, channel="at", data=b"AT*REF=1,0\r"))
    w.write(OperatorRequest(t=0.2, action="hold"))
    w.close()
    rec = load_recording(path)
    assert [p.data for p in rec.inbound] == [b"n%d" % i for i in range(5)]
    assert len(rec.at_sent) == 1 and [r.action for r in rec.requests] == ["hold"]
    assert rec.outputs == {"predicted_state": 5, "state": 5}


# ------------------------------------------------------------------ bench latency

def test_bench_latency_follows_each_frame_hop_by_hop(tmp_path):
    from dronehold.bench.latency import BusWatch, percentiles
    from dronehold.messages import Frame, Heartbeat

    watch = BusWatch(f"ipc://{tmp_path}/nobody.sock")       # never started: fed by hand
    try:
        watch.measuring = True
        for i in range(3):
            f = 1.0 + 0.033 * i
            watch._take(Navdata(t=f - 0.01, t_arrival=f), f)
            watch._take(Frame(t=f - 0.1, t_arrival=f), f + 0.008)
            watch._take(VisualPose(t=f - 0.1, t_arrival=f, quality="good"), f + 0.020)
            watch._take(PredictedState(t=f + 0.09, source_t=f - 0.01, pose_t_arrival=f), f + 0.023)
            watch._take(PredictedState(t=f + 0.09, source_t=f - 0.01, pose_t_arrival=f), f + 0.030)  # not the first
            watch._take(Command(t=f + 0.025, frame_t_arrival=f), f + 0.025)
        watch._take(VisualPose(t=2.0, t_arrival=2.0, quality="lost"), 2.01)       # a lost pose: no frame
        for k, n in ((1, 100), (2, 130)):
            watch._take(Heartbeat(t=float(k), stage="link", info={"video_frames": n, "latency_samples_ms": {
                "frame_to_at": [float(k)], "command_to_at": [2.0 * k]}}), float(k))
    finally:
        watch.stop()
    hops = watch.hops()
    assert hops["link_decode"] == pytest.approx([8.0] * 3) and hops["tracker"] == pytest.approx([12.0] * 3)
    assert hops["ekf"] == pytest.approx([3.0] * 3) and hops["controller"] == pytest.approx([2.0] * 3)
    assert hops["navdata_ekf"] == pytest.approx([23.0] * 3)
    # the first link heartbeat of the window carries samples from before it: only the second counts
    assert watch.samples == {"frame_to_at": [2.0], "command_to_at": [4.0]} and hops["link_send"] == [4.0]
    assert watch.sim_fps() == pytest.approx(30.0)
    assert percentiles([]) == {"p50": None, "p95": None, "p99": None}
    assert percentiles([1.0, 2.0, 3.0])["p50"] == 2.0

"""ApiStage logic: request validation (every action, bad args), forwarding,
status and the telemetry aggregate built from heartbeats, events and states."""

from __future__ import annotations

import random

import pytest

from dronehold import config, messages
from dronehold.api.stage import ApiStage, validate
from dronehold.messages import (REQUEST_ACTIONS, Event, Frame, Heartbeat, Navdata, OperatorReply, OperatorRequest,
                                State, Telemetry, VisualPose)


@pytest.fixture
def api():
    return ApiStage(config.Settings())


GOOD = {"takeoff": {}, "land": {}, "emergency": {}, "ftrim": {}, "hold": {"on": True},
        "goto": {"x": 1, "y": 2.0, "z": 1.0, "yaw_deg": 90}, "teleop": {"pitch": -0.3},
        "keyframe": {}, "init_map": {}, "set_gains": {"axis": "xy", "pid": [0.5, 0, 0.35]},
        "status": {}, "ping": {}}

BAD = [("fly", {}), ("", {}), (3, {}), ("hold", {}), ("hold", {"on": 1}), ("goto", {"x": 1, "y": 2, "z": 1}),
       ("goto", {"x": float("nan"), "y": 0, "z": 1, "yaw_deg": 0}), ("teleop", {"roll": 2.0}),
       ("teleop", {"roll": True}), ("teleop", {"spin": 0.1}), ("set_gains", {"axis": "roll", "pid": [1, 0, 0]}),
       ("set_gains", {"axis": "z", "pid": [1, 0]}), ("set_gains", {"axis": "z", "pid": [1, "0", 0]}),
       ("takeoff", {"now": True}), ("land", [])]


def test_every_action_has_a_good_example():
    assert set(GOOD) == set(REQUEST_ACTIONS)


@pytest.mark.parametrize("action", sorted(GOOD))
def test_valid_requests_are_acknowledged_and_forwarded(api, action):
    out = api.handle(OperatorRequest(request_id="r1", action=action, args=GOOD[action]))
    reply = out[0]
    assert isinstance(reply, OperatorReply) and reply.ok and reply.request_id == "r1"
    if action in ("status", "ping"):
        assert len(out) == 1
    else:
        assert len(out) == 2 and isinstance(out[1], OperatorRequest) and out[1].action == action


@pytest.mark.parametrize("action,args", BAD)
def test_bad_requests_get_an_error_reply(api, action, args):
    with pytest.raises(ValueError):
        validate(action, args)


def test_bad_request_via_handle_is_refused_not_forwarded(api):
    out = api.handle(OperatorRequest(request_id="x", action="goto", args={"x": 1}))
    assert len(out) == 1 and not out[0].ok and "missing argument" in out[0].error
    assert api.status(0.0)["rejected"] == 1


def test_teleop_is_normalised_to_four_axes(api):
    fwd = api.handle(OperatorRequest(request_id="t", action="teleop", args={"gaz": 0.5}))[1]
    assert fwd.args == {"roll": 0.0, "pitch": 0.0, "gaz": 0.5, "yaw": 0.0}


def test_random_args_never_raise_anything_but_a_reply(api):
    rng = random.Random(7)
    values = [None, True, 1, -1e9, 0.5, "x", [1, 2, 3], {"a": 1}, b"\x00", float("inf")]
    for _ in range(500):
        action = rng.choice([*REQUEST_ACTIONS, "nope"])
        args = {rng.choice(["on", "x", "y", "z", "yaw_deg", "roll", "axis", "pid", "q"]): rng.choice(values)
                for _ in range(rng.randint(0, 4))}
        out = api.handle(OperatorRequest(request_id="f", action=action, args=args))
        assert isinstance(out[0], OperatorReply)
        messages.encode(out[0])      # every reply must be sendable


def test_heartbeats_give_rates_cpu_and_liveness(api):
    api.handle(Heartbeat(t=10.0, stage="ekf", pid=5, cpu_s=1.0, msgs_in=100, msgs_out=50, dropped=0))
    api.handle(Heartbeat(t=10.5, stage="ekf", pid=5, cpu_s=1.1, msgs_in=200, msgs_out=100, dropped=3))
    api.handle(Heartbeat(t=10.5, stage="supervisor", pid=1, info={"stages": {"ekf": {"restarts": 2, "state": "running"},
                                                                            "tracker": {"restarts": 1, "state": "backoff"}}}))
    st = api.status(10.6)["stages"]
    assert st["ekf"]["alive"] and st["ekf"]["rate_in_hz"] == pytest.approx(200.0)
    assert st["ekf"]["cpu_pct"] == pytest.approx(20.0) and st["ekf"]["dropped"] == 3 and st["ekf"]["restarts"] == 2
    assert not st["tracker"]["alive"] and st["tracker"]["restarts"] == 1
    assert not api.status(12.0)["stages"]["ekf"]["alive"]     # stage_dead_s = 1 s


def test_failsafe_events_and_telemetry(api):
    api.handle(Navdata(t=1.0, t_arrival=1.03, ctrl_state=4 << 16, battery_pct=80))
    api.handle(State(t=1.0, x=0.5, y=-0.2, z=1.0, vision="good"))
    api.handle(VisualPose(t=1.0, quality="good", map_points=120, keyframes=3, points_2d=[64.0, 32.0]))
    api.handle(Frame(t=1.0, width=64, height=32, image=bytes(range(256)) * 8))
    api.handle(Event(t=1.1, source="controller", kind="failsafe", name="stale_state", active=True))
    api.handle(Event(t=1.1, source="link", kind="failsafe", name="link_lost", active=True))
    api.handle(Event(t=1.2, source="link", kind="failsafe", name="link_lost", active=False))
    api.handle(Heartbeat(t=1.2, stage="controller", pid=9, info={"mode": "HOLD", "target": [0.4, -0.1, 1.0, 0.0]}))
    api.handle(Heartbeat(t=1.2, stage="link", pid=8, info={"latency_ms": {"frame_to_command_p50": 150.0}}))
    (tel,) = api.tick(1.25)
    assert isinstance(tel, Telemetry)
    assert tel.mode == "HOLD" and tel.flight_state == "hovering" and tel.link_ok and tel.battery_pct == 80
    assert tel.failsafes == ["stale_state"] and tel.hold_point == [0.4, -0.1, 1.0, 0.0]
    assert tel.hold_history == [0.4, -0.1] and tel.trajectory == [0.5, -0.2]
    assert tel.state["x"] == 0.5 and "covariance" not in tel.state
    assert tel.thumbnail_size == [8, 4] and len(tel.thumbnail) == 32 and tel.points_2d == [64.0, 32.0]
    assert tel.latency_ms == {"frame_to_command_p50": 150.0} and tel.quality == "good" and tel.map_points == 120
    assert messages.decode(messages.encode(tel)) == tel
    assert not api.link_ok(2.0)           # navdata older than link_lost_s
    assert [e["name"] for e in api.status(1.3)["last_failsafes"]] == ["stale_state", "link_lost", "link_lost"]

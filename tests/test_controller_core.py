"""Controller unit tests on synthetic state streams: geometry of the error,
PID limits and anti-windup, the modes and every failsafe's on/off Event."""

from __future__ import annotations


import pytest

from dronehold.config import Settings
from dronehold.controller.pid import Pid
from dronehold.controller.position import PositionController, Target, world_to_body_xy
from dronehold.controller.stage import ControllerStage
from dronehold.errors import ConfigError
from dronehold.messages import Command, Event, Heartbeat, Navdata, OperatorRequest, PredictedState, State

FLYING = 3 << 16
LANDED = 2 << 16


def pstate(t: float, **kw) -> PredictedState:
    kw.setdefault("vision", "good")
    kw.setdefault("flying", True)
    kw.setdefault("z", 1.0)
    return PredictedState(t=t + 0.1, horizon_s=0.1, **kw)


def nav(t: float, ctrl=FLYING, battery=80) -> Navdata:
    return Navdata(t=t - 0.03, t_arrival=t, ctrl_state=ctrl, battery_pct=battery)


def req(t: float, action: str, **args) -> OperatorRequest:
    return OperatorRequest(t=t, request_id=f"r{t}", action=action, args=args)


def commands(msgs) -> list[Command]:
    return [m for m in msgs if isinstance(m, Command)]


def failsafe_events(msgs, name) -> list[Event]:
    return [m for m in msgs if isinstance(m, Event) and m.kind == "failsafe" and m.name == name]


class Flight:
    """Drive a ControllerStage at 100 Hz with a synthetic predicted state."""

    def __init__(self, settings: Settings | None = None) -> None:
        self.stage = ControllerStage(settings or Settings())
        self.t = 0.0
        self.out: list = []

    def feed(self, msg):
        res = self.stage.handle(msg)
        self.out += res
        return res

    def run(self, duration_s: float, state=None, navdata=True, state_on=True, battery=80, ctrl=FLYING):
        res = []
        end = self.t + duration_s
        while self.t < end - 1e-9:
            self.t = round(self.t + 0.01, 6)
            if navdata:
                res += self.feed(nav(self.t, ctrl, battery))
            if state_on:
                res += self.feed(pstate(self.t, **(state or {})))
            tick = self.stage.tick(self.t)
            self.out += tick
            res += tick
        return res


# ------------------------------------------------------------------ geometry, PID

def test_world_to_body_at_yaw_0_and_90():
    assert world_to_body_xy(1.0, 0.0, 0.0) == pytest.approx((1.0, 0.0))
    # yaw 90 deg (clockwise): the nose points along world +x, the right side along world -y
    right, fwd = world_to_body_xy(1.0, 0.0, 90.0)
    assert (right, fwd) == pytest.approx((0.0, 1.0), abs=1e-12)
    right, fwd = world_to_body_xy(0.0, 1.0, 90.0)
    assert (right, fwd) == pytest.approx((-1.0, 0.0), abs=1e-12)


def test_hold_error_rotated_into_body_frame_at_yaw_90():
    pc = PositionController(Settings().control)
    # target 0.2 m along world +x; drone at yaw 90 -> target is straight ahead: pitch forward (-), no roll
    move = pc.step(Target(0.2, 0.0, 1.0, 90.0), State(x=0.0, y=0.0, z=1.0, yaw_deg=90.0), 0.02)
    assert move.pitch < -0.05 and abs(move.roll) < 1e-9
    # target 0.2 m along world +y at yaw 90 -> it lies to the left: roll negative
    pc.reset()
    move = pc.step(Target(0.0, 0.2, 1.0, 90.0), State(x=0.0, y=0.0, z=1.0, yaw_deg=90.0), 0.02)
    assert move.roll < -0.05 and abs(move.pitch) < 1e-9
    # at yaw 0 the same target is ahead
    pc.reset()
    move = pc.step(Target(0.0, 0.2, 1.0, 0.0), State(x=0.0, y=0.0, z=1.0, yaw_deg=0.0), 0.02)
    assert move.pitch < -0.05 and abs(move.roll) < 1e-9


def test_velocity_damps_and_yaw_error_wraps():
    pc = PositionController(Settings().control)
    move = pc.step(Target(0.0, 0.0, 1.0, 0.0), State(z=1.0, vx=0.5, yaw_deg=0.0), 0.02)
    assert move.roll < 0.0                   # moving right at the target: lean left (D on velocity)
    move = pc.step(Target(0.0, 0.0, 1.0, 179.0), State(z=1.0, vx=0.5, yaw_deg=-179.0), 0.02)
    assert move.roll > 0.0                   # facing backwards, world +x is the body's left
    assert move.yaw < 0.0                    # 179 is 2 deg counter-clockwise from -179, not 358 clockwise


def test_pid_output_limits():
    pid = Pid((1.0, 0.0, 0.0), -0.25, 0.8, 0.2)
    assert pid.update(5.0, 0.0, 0.01).output == 0.8
    assert pid.update(-5.0, 0.0, 0.01).output == -0.25
    assert pid.update(0.1, 0.0, 0.01).output == pytest.approx(0.1)


def test_pid_integral_capped_and_reset_at_zero_crossing():
    pid = Pid((0.0, 1.0, 0.0), -1.0, 1.0, 0.2)
    for _ in range(1000):
        terms = pid.update(1.0, 0.0, 0.01)
    assert terms.i == pytest.approx(0.2)            # capped, not 10
    terms = pid.update(-0.01, 0.0, 0.01)            # first zero crossing: integral dropped
    assert terms.i == pytest.approx(-0.0001)
    terms = pid.update(-0.01, 0.0, 0.01)
    assert terms.i == pytest.approx(-0.0002)        # integrates again after the reset
    for _ in range(10):
        terms = pid.update(0.05, 0.0, 0.01)         # later crossings keep the integral (steady wind)
    assert terms.i == pytest.approx(-0.0002 + 10 * 0.0005)
    pid.reset()                                     # a new target: the next crossing resets again
    pid.update(1.0, 0.0, 0.1)
    assert pid.update(-1.0, 0.0, 0.1).i == pytest.approx(-0.1)


def test_pid_rejects_bad_gains():
    with pytest.raises(ConfigError):
        Pid((1.0, 2.0), -1, 1, 0.1)
    with pytest.raises(ConfigError):
        Pid((1.0, float("nan"), 0.0), -1, 1, 0.1)


# ------------------------------------------------------------------------- modes

def test_hold_point_is_predicted_pose_when_x_pressed():
    f = Flight()
    f.run(0.2, state={"x": 0.3, "y": -0.2, "z": 1.1, "yaw_deg": 20.0})
    f.feed(req(f.t, "hold", on=True))
    out = f.run(0.1, state={"x": 0.3, "y": -0.2, "z": 1.1, "yaw_deg": 20.0})
    cmd = commands(out)[-1]
    assert cmd.mode == "HOLD" and cmd.kind == "move"
    assert cmd.target == pytest.approx([0.3, -0.2, 1.1, 20.0])
    # at the hold point nothing moves
    assert abs(cmd.roll) < 1e-6 and abs(cmd.pitch) < 1e-6
    # pushed 0.2 m to the right: lean left to come back
    out = f.run(0.1, state={"x": 0.5, "y": -0.2, "z": 1.1, "yaw_deg": 20.0})
    cmd = commands(out)[-1]
    assert cmd.roll < -0.05 and cmd.mode == "HOLD"


def test_teleop_tilt_leaves_hold_but_gaz_does_not():
    f = Flight()
    f.run(0.1)
    f.feed(req(f.t, "hold"))
    f.run(0.1)
    f.feed(req(f.t, "teleop", gaz=0.5))
    out = f.run(0.05, state={"z": 1.2})
    cmd = commands(out)[-1]
    assert cmd.mode == "HOLD" and cmd.gaz == pytest.approx(0.5)
    assert cmd.target[2] == pytest.approx(1.2)       # the hold height followed the stick
    f.feed(req(f.t, "teleop", pitch=-1.0))
    out = f.run(0.05)
    cmd = commands(out)[-1]
    assert cmd.mode == "MANUAL" and cmd.kind == "move" and cmd.pitch == pytest.approx(-0.3)


def test_teleop_expires_to_hover():
    f = Flight()
    f.run(0.1)
    f.feed(req(f.t, "teleop", roll=1.0))
    out = f.run(0.2)
    assert commands(out)[-1].kind == "move" and commands(out)[-1].roll == pytest.approx(0.3)
    out = f.run(0.2)       # 0.4 s after the last repeat > teleop_expiry_s = 0.3
    assert commands(out)[-1].kind == "hover"
    f.feed(req(f.t, "teleop", roll=1.0))
    out = f.run(0.05)
    assert commands(out)[-1].kind == "move"          # a repeat restarts it


def test_goto_reaches_waypoint_then_holds():
    f = Flight()
    f.run(0.1)
    f.feed(req(f.t, "goto", x=1.0, y=0.0, z=1.0, yaw_deg=0.0))
    out = f.run(0.1)
    cmd = commands(out)[-1]
    assert cmd.mode == "GOTO" and cmd.roll > 0.0
    out = f.run(0.1, state={"x": 0.9})
    reached = [m for m in out if isinstance(m, Event) and m.kind == "goto" and m.name == "reached"]
    assert len(reached) == 1
    assert commands(out)[-1].mode == "HOLD" and commands(out)[-1].target[:2] == [1.0, 0.0]


def test_takeoff_until_airborne_land_until_landed():
    f = Flight()
    f.run(0.1, ctrl=LANDED, state={"flying": False})
    f.feed(req(f.t, "takeoff"))
    out = f.run(0.1, ctrl=LANDED, state={"flying": False})
    assert {c.kind for c in commands(out)} == {"takeoff"}
    out = f.run(0.1)
    assert commands(out)[-1].mode == "MANUAL" and commands(out)[-1].kind == "hover"
    f.feed(req(f.t, "land"))
    out = f.run(0.1)
    assert commands(out)[-1].kind == "land"
    f.run(0.1, ctrl=LANDED)
    assert f.stage.core.mode.name == "MANUAL"


def test_emergency_command_at_once_then_silence():
    f = Flight()
    f.run(0.1)
    out = f.feed(req(f.t, "emergency"))      # in handle, not at the next period
    assert [c.kind for c in commands(out)] == ["emergency"]
    assert commands(f.run(0.2)) == []


def test_set_gains_live_and_bad_requests_give_error_events():
    f = Flight()
    f.run(0.1)
    f.feed(req(f.t, "hold"))
    f.feed(req(f.t, "set_gains", axis="xy", pid=[0.5, 0.0, 0.35]))
    f.run(0.1)
    before = commands(f.run(0.03, state={"x": 0.1}))[-1].roll
    f.feed(req(f.t, "set_gains", axis="xy", pid=[1.0, 0.0, 0.35]))
    after = commands(f.run(0.03, state={"x": 0.1}))[-1].roll
    assert after == pytest.approx(2 * before)
    for bad in (req(f.t, "set_gains", axis="roll", pid=[1, 0, 0]), req(f.t, "set_gains", axis="xy", pid=[1, 0]),
                req(f.t, "goto", x="far", y=0), req(f.t, "teleop", roll=3.0), req(f.t, "hold", on="yes")):
        out = f.feed(bad)
        assert [(m.kind, m.name) for m in out] == [("error", "request_refused")], bad


# --------------------------------------------------------------------- failsafes

def test_stale_state_hovers_and_clears():
    f = Flight()
    f.run(0.1)
    f.feed(req(f.t, "hold"))
    f.run(0.1)
    out = f.run(0.3, state_on=False)
    on = failsafe_events(out, "stale_state")
    assert len(on) == 1 and on[0].active
    assert commands(out)[-1].kind == "hover" and "stale_state" in commands(out)[-1].cause
    out = f.run(0.1)
    off = failsafe_events(out, "stale_state")
    assert len(off) == 1 and not off[0].active
    assert commands(out)[-1].kind == "move" and commands(out)[-1].mode == "HOLD"


def test_vision_lost_in_hold_coasts_then_hovers_then_resumes():
    f = Flight()
    f.run(0.1)
    f.feed(req(f.t, "hold"))
    f.run(0.1)
    out = f.run(0.5, state={"vision": "lost", "x": 0.1})
    assert failsafe_events(out, "vision_coast")[0].active
    assert commands(out)[-1].kind == "move" and "vision_coast" in commands(out)[-1].cause   # coasting: still holding
    out = f.run(0.7, state={"vision": "lost", "x": 0.1})       # > vision_coast_s = 1.0 s in total
    assert failsafe_events(out, "vision_lost")[0].active
    assert commands(out)[-1].kind == "hover"
    out = f.run(0.1)
    assert not failsafe_events(out, "vision_lost")[0].active
    assert commands(out)[-1].kind == "move" and commands(out)[-1].mode == "HOLD"


def test_longer_dead_reckoning_before_vision_was_ever_good():
    # before the first map the filter runs on navdata only; the init move of the reference thesis (Škoda 2014) is flown that way
    f = Flight()
    f.run(0.1, state={"vision": "lost"})
    f.feed(req(f.t, "goto", x=0.1, y=0.0))
    out = f.run(2.0, state={"vision": "lost"})
    assert [(m.name, m.active) for m in out if isinstance(m, Event) and m.kind == "failsafe"] == [("vision_coast", True)]
    assert commands(out)[-1].kind == "move"
    out = f.run(3.5, state={"vision": "lost"})     # past dead_reckoning_s = 5 s: no runaway on navdata alone
    assert failsafe_events(out, "vision_lost")[0].active and commands(out)[-1].kind == "hover"


def test_link_lost_hovers_then_lands():
    f = Flight()
    f.run(0.1)
    f.feed(req(f.t, "hold"))
    f.run(0.1)
    out = f.run(1.0, navdata=False)
    assert failsafe_events(out, "link_lost")[0].active
    assert commands(out)[-1].kind == "hover"
    out = f.run(4.5, navdata=False)
    assert failsafe_events(out, "link_lost_land")[0].active
    assert commands(out)[-1].kind == "land" and f.stage.core.mode.name == "LAND"
    out = f.run(0.1)
    assert not failsafe_events(out, "link_lost")[0].active
    assert commands(out)[-1].kind == "land"          # once landing, it keeps landing


def test_low_battery_lands_and_blocks_takeoff():
    f = Flight()
    f.run(0.1)
    out = f.run(0.1, battery=10)
    assert failsafe_events(out, "low_battery")[0].active
    assert commands(out)[-1].kind == "land"
    f.run(0.1, battery=10, ctrl=LANDED)
    out = f.feed(req(f.t, "takeoff"))
    assert out[0].kind == "error"
    out = f.run(0.1, battery=90, ctrl=LANDED)
    assert not failsafe_events(out, "low_battery")[0].active


def test_dead_stage_hovers_until_heartbeat_returns():
    f = Flight()
    f.feed(Heartbeat(t=0.0, stage="ekf"))
    f.feed(Heartbeat(t=0.0, stage="link"))
    f.feed(Heartbeat(t=0.0, stage="tracker"))
    f.feed(req(0.0, "hold"))          # no state yet -> refused
    f.run(0.1)
    f.feed(req(f.t, "hold"))
    out = []
    for _ in range(15):               # link and tracker beat every 0.1 s, ekf went silent
        f.feed(Heartbeat(t=f.t, stage="link"))
        f.feed(Heartbeat(t=f.t, stage="tracker"))
        out += f.run(0.1)
    on = failsafe_events(out, "stage_dead")
    assert len(on) == 1 and on[0].active and "ekf" in on[0].text and "tracker" not in on[0].text
    assert commands(out)[-1].kind == "hover"
    f.feed(Heartbeat(t=f.t, stage="ekf"))
    f.feed(Heartbeat(t=f.t, stage="link"))
    out = f.run(0.05)
    assert not failsafe_events(out, "stage_dead")[0].active
    assert commands(out)[-1].mode == "HOLD" and commands(out)[-1].kind == "move"


def test_supervisor_stage_down_event_hovers_at_once():
    f = Flight()
    f.run(0.1)
    f.feed(req(f.t, "hold"))
    f.feed(Event(t=f.t, source="daemon", kind="stage", name="ekf", active=False, text="exit code 1"))
    out = f.run(0.03)
    assert failsafe_events(out, "stage_dead")[0].active and commands(out)[-1].kind == "hover"
    f.feed(Event(t=f.t, source="daemon", kind="stage", name="ekf", active=True, text="restarted"))
    out = f.run(0.03)
    assert not failsafe_events(out, "stage_dead")[0].active and commands(out)[-1].mode == "HOLD"


def test_steer_on_state_uses_latest_state_not_prediction():
    s = Settings().replace(control={"steer_on": "state"})
    f = Flight(s)
    f.feed(State(t=0.0, x=0.0, z=1.0, vision="good", flying=True))
    f.feed(req(0.0, "hold"))
    f.feed(nav(0.01))
    out = f.feed(State(t=0.03, x=0.2, z=1.0, vision="good", flying=True))
    out += f.feed(PredictedState(t=0.13, horizon_s=0.1, x=-0.2, z=1.0, vision="good", flying=True))
    cmd = commands(out)[-1]
    assert cmd.roll < 0.0 and cmd.state_t == pytest.approx(0.03)

"""The disturbance observer (dronehold.controller.disturbance) and its feed-forward in the
position controller: a constant force on an airframe that flies the flight model is found
from the velocity and the commanded tilt, and the feed-forward tilt cancels it."""

from __future__ import annotations

import math

import pytest

from dronehold.config import Settings
from dronehold.controller import disturbance
from dronehold.controller.disturbance import DisturbanceObserver
from dronehold.controller.pid import Pid
from dronehold.controller.position import PositionController, Target
from dronehold.messages import PredictedState, State

C = Settings().ekf.model_c
TILT = 0.21           # rad per PCMD 1.0
DELAY = 0.1


def _fly(obs: DisturbanceObserver, force, seconds: float, command=lambda t, obs: (0.0, 0.0), kind="move",
         yaw_deg: float = 0.0, dt: float = 0.005, t0: float = 0.0, vision: str = "good", flow: str = "unverified",
         velocity=None):
    """An airframe that flies the flight model (c1, c2, c3, the command delay) plus a world
    force (constant, or force(t)); kind may be kind(t); vision "good": a pose fused 0.15 s
    before every State (its usual latency), "stale": still "good" in the State (its 0.5 s
    timeout) but none fused since t0, "lost": none since t0; velocity(t, v) is what
    the EKF reports (default the truth). Returns its velocity at the end."""
    v, tilt, t, queue = [0.0, 0.0], [0.0, 0.0], t0, []
    c1, c2, c3 = C[0], C[1], C[2]
    psi = math.radians(yaw_deg)
    for _ in range(int(seconds / dt)):
        t += dt
        roll, pitch = command(t, obs)
        obs.on_command(t, kind(t) if callable(kind) else kind, roll, pitch)
        queue.append((t + DELAY, roll, pitch))
        while len(queue) > 1 and queue[1][0] <= t:
            queue.pop(0)
        acting = queue[0] if queue[0][0] <= t else (0.0, 0.0, 0.0)
        for i in (0, 1):
            tilt[i] += dt * c3 * (TILT * acting[1 + i] - tilt[i])
        phi, theta = tilt
        F = (math.cos(psi) * math.sin(phi) * math.cos(theta) - math.sin(psi) * math.sin(theta),
             -math.sin(psi) * math.sin(phi) * math.cos(theta) - math.cos(psi) * math.sin(theta))
        f = force(t) if callable(force) else force
        for i in (0, 1):
            v[i] += dt * (c1 * (c2 * F[i] - v[i]) + f[i])
        fused_t = t - 0.15 if vision == "good" else max(0.0, t0 - 0.15)
        vx, vy = velocity(t, v) if velocity else v
        obs.update(State(t=t, vx=vx, vy=vy, yaw_deg=yaw_deg, roll_deg=math.degrees(phi),
                         pitch_deg=math.degrees(theta), flying=True, vision="good" if vision == "stale" else vision, flow=flow,
                         vision_fused_t=fused_t))
    return v


def test_observer_finds_a_constant_force_while_the_drone_manoeuvres():
    obs = DisturbanceObserver(C, TILT, DELAY, 2.0)
    wobble = lambda t, obs: (0.2 * math.sin(1.3 * t), 0.15 * math.cos(0.7 * t))
    _fly(obs, (0.2, -0.1), 8.0, wobble, yaw_deg=30.0)
    assert obs.d == pytest.approx([0.2, -0.1], abs=0.01)
    assert obs.tracking


def test_feedforward_cancels_the_force_and_is_capped():
    s = Settings()
    pc = PositionController(s.control, TILT)
    obs = DisturbanceObserver(C, TILT, DELAY, 2.0)

    def cancel(t, obs):
        roll, fwd = pc.feedforward(obs, 0.0)
        return roll, -fwd                     # forward command = negative pitch
    v = _fly(obs, (0.15, 0.1), 10.0, cancel)
    assert v == pytest.approx([0.0, 0.0], abs=0.01)          # the force is cancelled: no drift
    roll, fwd = pc.feedforward(obs, 0.0)
    g = C[0] * C[1]
    assert roll * TILT == pytest.approx(-math.asin(0.15 / g), abs=0.002)
    assert fwd * TILT == pytest.approx(-math.asin(0.1 / g), abs=0.002)
    obs.d = [20.0, 0.0]                                        # a storm: capped, direction kept
    roll, fwd = pc.feedforward(obs, 0.0)
    assert math.hypot(roll, fwd) == pytest.approx(s.control.disturbance_max_tilt)


def test_observer_holds_through_firmware_hover_then_decays_and_resets_on_the_ground():
    obs = DisturbanceObserver(C, TILT, DELAY, 2.0)
    # hover commands from 6 s (ours act for control_s more), the force changes at 6.5 s
    _fly(obs, lambda t: (0.2, 0.0) if t < 6.5 else (-0.5, 0.0), 6.4, kind=lambda t: "move" if t < 6.0 else "hover")
    d = list(obs.d)
    assert d[0] == pytest.approx(0.2, abs=0.01) and not obs.tracking
    _fly(obs, (-0.5, 0.0), 0.6, kind="hover", t0=6.4)         # the firmware flies: its tilt is unknown
    assert obs.d == d and not obs.tracking                     # held through a short spell
    _fly(obs, (-0.5, 0.0), 4.0, kind="hover", t0=7.0)         # 4.9 s without learning: 3.9 s of decay
    k = math.exp(-(11.0 - (6.0 + DELAY) - disturbance.HOLD_S) / disturbance.DECAY_S)   # learnt until 6.1 s
    assert obs.d[0] == pytest.approx(d[0] * k, rel=0.05) and obs.d[0] > 0.0   # fades, never learns the hover
    obs.update(State(t=100.0, flying=False))
    assert obs.d == [0.0, 0.0]


def test_predicted_state_corrected_for_the_disturbance_over_its_horizon():
    pc = PositionController(Settings().control, TILT)
    obs = DisturbanceObserver(C, TILT, DELAY, 2.0)
    obs.d = [0.0, 0.0]
    plain = pc.step(Target(0.0, 0.0, 1.0, 0.0), PredictedState(z=1.0, horizon_s=0.2), 0.02, obs)
    pc.reset()
    obs.d = [0.5, 0.0]
    # pushed toward +x: over the horizon it gains 0.1 m/s and 1 cm, so it leans left more
    # than the feed-forward alone would
    ff_roll, _ = pc.feedforward(obs, 0.0)
    pushed = pc.step(Target(0.0, 0.0, 1.0, 0.0), PredictedState(z=1.0, horizon_s=0.2), 0.02, obs)
    expected = ff_roll + pc.pid_x.kp * -0.01 + pc.pid_x.kd * -0.1
    assert pushed.roll == pytest.approx(expected, abs=1e-3) and plain.roll == pytest.approx(0.0, abs=1e-9)


def test_pid_does_not_wind_up_while_saturated():
    pid = Pid((1.0, 1.0, 0.0), -0.5, 0.5, 0.2)
    for _ in range(100):
        terms = pid.update(1.0, 0.0, 0.01)                     # P alone saturates
    assert terms.saturated and terms.i == pytest.approx(0.0)
    pid.reset()
    for _ in range(100):
        terms = pid.update(0.1, 0.0, 0.01, feedforward=0.45)  # the feed-forward fills the range
    assert terms.output == 0.5 and terms.i < 0.06


def test_observer_takes_back_what_it_learnt_on_a_velocity_blind_to_the_world():
    # vision lost: the EKF's velocity is the optical flow's, which over a plain floor reads ~0
    # (no lock); learning from it would invent a force against every command. The State
    # says so a few frames late (no fused pose for VISION_FRESH_S): what was learnt after the
    # newest fused pose is taken back
    obs = DisturbanceObserver(C, TILT, DELAY, 5.0)
    push = lambda t, obs: (0.3, 0.0)
    _fly(obs, (0.2, 0.0), 6.0, push)
    learned = list(obs.d)
    assert learned[0] == pytest.approx(0.2, abs=0.03)
    dead_flow = lambda t, v: (0.0, 0.0)
    # the last pose fused at 5.85 s; from 6.0 s the velocity reads the dead flow's 0
    _fly(obs, (0.2, 0.0), 0.5, push, t0=6.0, vision="stale", velocity=dead_flow)
    assert not obs.tracking and obs.d[0] == pytest.approx(learned[0], abs=0.01)
    # without the take-back the 0.15 s learnt on the dead flow would have moved it far
    again = DisturbanceObserver(C, TILT, DELAY, 5.0)
    _fly(again, (0.2, 0.0), 6.0, push)
    _fly(again, (0.2, 0.0), 0.14, push, t0=6.0, vision="stale", velocity=dead_flow)
    assert again.tracking and again.d[0] < learned[0] - 0.3


@pytest.mark.parametrize("flow", ["unlocked", "suspect", "locked"])
def test_observer_learns_only_while_the_flow_check_does_not_find_the_flow_unlocked(flow):
    # an unlocked flow: the velocity is the visual positions' rate, shrunk by a map scale the
    # EKF has not found (the corridor: 0.6x); it must not be read as a force against the command
    obs = DisturbanceObserver(C, TILT, DELAY, 5.0)
    shrunk = lambda t, v: (0.6 * v[0], 0.6 * v[1])
    _fly(obs, (0.0, 0.0), 4.0, lambda t, obs: (0.3 * math.sin(2.0 * t), 0.0), flow=flow, velocity=shrunk)
    if flow in ("unlocked", "suspect"):
        assert obs.d == [0.0, 0.0] and not obs.tracking
    else:
        assert obs.tracking and max(abs(v) for v in obs.d) > 0.05     # locked: it learns (here the fake force)


def test_an_old_recordings_state_teaches_nothing():
    # States recorded before the flow/vision_fused_t fields decode with their defaults
    import msgpack

    from dronehold.messages import decode
    old = State(t=1.0, vx=0.3, flying=True, vision="good").to_dict()
    del old["flow"], old["vision_fused_t"]
    st = decode(msgpack.packb(old, use_bin_type=True))
    assert st.flow == "unverified" and st.vision_fused_t == 0.0
    assert not disturbance.sees_world(st)

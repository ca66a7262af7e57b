"""Physics and firmware flight behaviour, in lockstep (no video)."""

import math

import numpy as np
import pytest

from dronehold.config import Settings
from dronehold.sim import physics
from dronehold.sim.core import SimDrone
from dronehold.sim.physics import Actuation, Body
from dronehold.bench.pilot import Pilot
from dronehold.sim.scene import Scene


def _drone(seed=0, **kw):
    scene = Scene(light=0.6)
    scene.add_room((8.0, 8.0, 3.0), floor={"type": "wood", "scale_m": 0.2, "contrast": 0.6})
    return SimDrone(scene, Settings(), seed=seed, video=False, **kw)


def _airborne(seed=0, **kw):
    d = _drone(seed, **kw)
    p = Pilot(d)
    p.configure(navdata_demo=True)
    p.takeoff()
    p.fly(5.0)
    return d, p


def test_commanded_tilt_gives_the_expected_acceleration():
    b = Body(position_m=np.array([0.0, 0.0, 1.0]), on_ground=False)
    act = Actuation(motors_on=True, pitch_cmd_rad=-0.21)
    for _ in range(200):   # 1 s: tilt settled (tau 0.16 s)
        b.step(act, physics.DT_S, np.zeros(3), 0.0)
    v1 = b.velocity_m_s[1]
    b.step(act, physics.DT_S, np.zeros(3), 0.0)
    a = (b.velocity_m_s[1] - v1) / physics.DT_S
    drag = physics.DRAG_LINEAR_1_S * v1 + physics.DRAG_QUADRATIC_1_M * v1 * v1
    assert b.pitch == pytest.approx(-0.21, abs=0.002)
    assert a + drag == pytest.approx(9.81 * math.tan(0.21), rel=0.02)
    assert b.velocity_m_s[0] == pytest.approx(0.0, abs=1e-9)   # pitch only: straight ahead (+y)


def test_drag_bounds_the_speed():
    b = Body(position_m=np.array([0.0, 0.0, 1.0]), on_ground=False)
    act = Actuation(motors_on=True, roll_cmd_rad=0.21)
    speeds = []
    for i in range(4000):   # 20 s at full tilt to the right
        b.step(act, physics.DT_S, np.zeros(3), 0.0)
        speeds.append(b.velocity_m_s[0])
    assert 2.0 < speeds[-1] < 3.0
    assert abs(speeds[-1] - speeds[-400]) < 0.01   # terminal speed reached


def test_takeoff_altitude_hover_and_landing():
    d, p = _airborne()
    tr = d.truth()
    assert tr.ctrl_state >> 16 == 4 and tr.flying      # hovering
    assert 0.75 <= tr.position_m[2] <= 1.0
    assert 750 <= p.last_demo().altitude_mm <= 1000
    p.land()
    p.fly(4.0)
    tr = d.truth()
    assert tr.ctrl_state >> 16 == 2 and not tr.flying and tr.position_m[2] == 0.0


def test_firmware_hover_drifts_only_slowly():
    d, p = _airborne(seed=3)
    start = d.truth().position_m.copy()
    p.fly(5.0)
    drift = np.linalg.norm(d.truth().position_m[:2] - start[:2])
    assert drift < 0.4          # a few cm/s from the optical-flow bias
    assert np.linalg.norm(d.truth().velocity_m_s[:2]) < 0.15


def test_wind_pushes_a_firmware_hovering_drone():
    calm, pc = _airborne(seed=4)
    windy, pw = _airborne(seed=4)
    windy.set_wind((1.5, 0.0))
    x0c, x0w = calm.truth().position_m[0], windy.truth().position_m[0]
    pc.fly(6.0)
    pw.fly(6.0)
    moved_calm = calm.truth().position_m[0] - x0c
    moved_windy = windy.truth().position_m[0] - x0w
    assert moved_windy - moved_calm > 0.8     # blown downwind (+x), the flow-based hover only slows it
    assert windy.truth().roll < -0.02          # leaning into the wind


@pytest.mark.parametrize("distance_m, direction_deg", [(0.2, 90.0), (0.5, 0.0)])
def test_push_displaces_by_roughly_the_asked_distance(distance_m, direction_deg):
    d, p = _airborne(seed=5)
    # attitude held level (PCMD flag 1, zeros): nothing brakes but the drag, as the push is defined
    p.fly(1.0, hover=False)
    before = d.truth().position_m.copy()
    d.push(distance_m, direction_deg, p.t + 0.1)
    p.fly(8.0, hover=False)
    delta = d.truth().position_m[:2] - before[:2]
    a = math.radians(direction_deg)
    along = delta @ np.array([math.sin(a), math.cos(a)])
    assert along == pytest.approx(distance_m, rel=0.3, abs=0.05)


def test_emergency_stops_the_motors_and_the_drone_falls():
    d, p = _airborne(seed=6)
    z0 = d.truth().position_m[2]
    p.send(p.enc.ref(True, emergency=True))     # emergency toggle
    p.fly(0.3)
    tr = d.truth()
    assert tr.velocity_m_s[2] < -1.0 or tr.position_m[2] < z0 - 0.3
    p.fly(1.0)
    tr = d.truth()
    assert tr.position_m[2] == 0.0 and not tr.flying
    assert p.navdata[-1][1].state & (1 << 31)
    p.land()
    p.fly(0.2)
    p.send(p.enc.ref(False, emergency=True))     # toggled back on the ground
    p.fly(0.3)
    assert not p.navdata[-1][1].state & (1 << 31) and d.truth().ctrl_state >> 16 == 2
    p.takeoff()
    p.fly(4.0)
    assert d.truth().flying                      # and it can take off again


def test_push_speed_inverts_the_coasting_distance():
    v0 = physics.push_speed_m_s(0.3)
    c_l, c_q = physics.DRAG_LINEAR_1_S, physics.DRAG_QUADRATIC_1_M
    assert math.log(1 + c_q * v0 / c_l) / c_q == pytest.approx(0.3)

"""The simulated drone's own sensors: ultrasonic floor steps, optical flow that
fails over a plain floor or in the dark, attitude bias and FTRIM."""

import math

import numpy as np
import pytest

from dronehold.config import SCENES_DIR
from dronehold.sim.physics import Body
from dronehold.sim.scene import Scene
from dronehold.sim.sensors import Sensors


def _scene(floor="wood", light=0.6):
    s = Scene(light=light)
    s.add_room((8.0, 8.0, 3.0), floor=floor)
    s.add_box((0.0, 2.0), (1.0, 1.0, 0.4), texture="wood")
    return s


def _body(x, y, z, v=(0.0, 0.0, 0.0), yaw=0.0):
    return Body(position_m=np.array([x, y, z]), velocity_m_s=np.array(v, float), yaw=yaw, on_ground=False)


def _series(sensors, body, n=200, t0=0.0):
    return [sensors.sample(body, t0 + 0.005 * (i + 1), True) for i in range(n)]


def test_ultrasonic_sees_the_table_as_a_floor_step():
    s = Sensors(_scene(), np.random.default_rng(0))
    over_floor = np.mean([r.altitude_m for r in _series(s, _body(0.0, 0.0, 1.0))])
    over_table = np.mean([r.altitude_m for r in _series(s, _body(0.0, 2.0, 1.0), t0=1.0)])
    assert over_floor == pytest.approx(1.0, abs=0.01)
    assert over_table == pytest.approx(0.6, abs=0.01)


def test_optical_flow_measures_body_velocity_over_a_textured_floor():
    s = Sensors(_scene(), np.random.default_rng(1))
    # yaw 90 deg (facing +x): world velocity +x is forward
    rs = _series(s, _body(-2.0, -2.0, 1.0, v=(0.5, 0.0, 0.0), yaw=math.pi / 2), n=400)
    vx = np.mean([r.vx_fwd_m_s for r in rs[100:]])
    vy = np.mean([r.vy_right_m_s for r in rs[100:]])
    assert all(r.flow_ok for r in rs)
    assert vx == pytest.approx(0.5, abs=0.06) and abs(vy) < 0.05


@pytest.mark.parametrize("floor, light", [({"type": "plain", "contrast": 0.1}, 0.6), ("wood", 0.03)])
def test_optical_flow_fails_over_a_plain_floor_or_in_the_dark(floor, light):
    s = Sensors(_scene(floor, light), np.random.default_rng(2))
    rs = _series(s, _body(-2.0, -2.0, 1.0, v=(0.0, 0.5, 0.0)), n=400)
    assert not any(r.flow_ok for r in rs)
    err = np.array([r.vx_fwd_m_s for r in rs]) - 0.5
    assert np.sqrt(np.mean(err ** 2)) > 0.3     # inertial fallback: far from the truth


def test_corridor_floor_gives_no_flow_lock():
    s = Sensors(Scene.load(SCENES_DIR / "corridor.toml"), np.random.default_rng(3))
    assert not s.sample(_body(0.0, 3.0, 1.0), 0.01, True).flow_ok


def test_attitude_bias_and_ftrim():
    s = Sensors(_scene(), np.random.default_rng(4))
    level = _body(-2.0, -2.0, 1.0)
    bias = np.mean([[r.roll, r.pitch] for r in _series(s, level)], axis=0)
    assert np.abs(bias).max() > math.radians(0.02)          # some bias before FTRIM
    s.ftrim()
    after = np.mean([[r.roll, r.pitch] for r in _series(s, level, t0=1.0)], axis=0)
    assert np.abs(after).max() < np.abs(bias).max() * 0.3


def test_yaw_drifts_slowly():
    s = Sensors(_scene(), np.random.default_rng(5))
    body = _body(-2.0, -2.0, 1.0)
    rs = _series(s, body, n=200 * 30)      # half a minute
    err_deg = math.degrees(abs(math.remainder(rs[-1].yaw - body.yaw, 2 * math.pi)))
    assert 0.02 < err_deg < 3.0


@pytest.mark.parametrize("minutes", [12.0, 40.0])
def test_battery_drains_over_the_flight_minutes_of_a_full_pack(minutes):
    """12 min is the AR.Drone 2's pack; a long benchmark flies on a longer one (a tethered supply)."""
    s = Sensors(_scene(), np.random.default_rng(2), battery_pct=100.0, flight_minutes=minutes)
    body = _body(0.0, 0.0, 1.0)
    s.sample(body, 0.0, True)
    s.sample(body, 60.0, True)                     # one minute of flight
    assert s.battery_pct == pytest.approx(100.0 - 100.0 / minutes, abs=1e-6)

"""The optical flow's yaw-rate offset (`[ekf] flow_lever_arm_m`): fitted on the real flight's
first turn (tools/real_flow_analysis.py), checked here on the second, which it was not fitted
on; and the simulator's "ardrone2" flow showing the same offset."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from dronehold import config
from dronehold.bench import ekf_real
from dronehold.sim.physics import Body
from dronehold.sim.scene import Scene
from dronehold.sim.sensors import SENSOR_MODELS, Sensors

# the start of the second turn (counter-clockwise at ~1.6 rad/s from 19.0 s), before its flow failure at 20.5 s
HELD_OUT_S = (18.3, 20.5)


@pytest.fixture(scope="module")
def flight_dir(ardrone_data):
    d = ardrone_data.parent / "ardrone2_flight"
    if not (d / "navdata.csv").exists():
        pytest.skip(f"{d}: the real flight is not there (../shared/data/ardrone2_flight)")
    return d


def _ekf_velocity_rmse(flight_dir, lever_m: float) -> float:
    s = config.Settings()
    s = dataclasses.replace(s, ekf=dataclasses.replace(s.ekf, flow_lever_arm_m=lever_m))
    r = ekf_real.run(flight_dir, s, t_from=HELD_OUT_S[0], t_to=HELD_OUT_S[1])
    return r["centre"]["tracks"]["EKF (navdata only)"]["velocity_rmse_m_s"]


def test_the_flow_lever_arm_fitted_on_the_first_turn_halves_the_ekf_velocity_error_in_the_second(flight_dir):
    measured = SENSOR_MODELS["ardrone2"].flow_lever_arm_m     # fitted on the first turn (docs/real-drone.md)
    assert -0.15 < measured < 0.0          # behind the yaw axis, within the hull
    with_lever = _ekf_velocity_rmse(flight_dir, measured)
    without = _ekf_velocity_rmse(flight_dir, 0.0)
    # measured: 0.08 against 0.16 m/s (the drone's centre from the mocap pivot, ekf_real.centre_truth)
    assert with_lever < 0.7 * without
    assert with_lever < 0.11


def test_simulated_ardrone2_flow_swings_sideways_while_yawing():
    scene = Scene(light=0.6)
    scene.add_room((8.0, 8.0, 3.0), floor="wood")
    # its noise off: the mean of its slow (0.25 s) noise over 2 s would hide the offset
    model = dataclasses.replace(SENSOR_MODELS["ardrone2"], flow_noise_m_s=0.001, flow_noise_per_yaw_rate=0.0)
    sensors = Sensors(scene, np.random.default_rng(3), model=model)
    for rate in (1.6, -1.6):
        body = Body(position_m=np.array([0.0, 0.0, 0.8]), yaw_rate=rate, on_ground=False)
        vy = [sensors.sample(body, 0.005 * (i + 1), True).vy_right_m_s for i in range(400)]
        # the hovering drone's flow reads the lever arm's sideways speed (within its bias)
        assert np.mean(vy[100:]) == pytest.approx(model.flow_lever_arm_m * rate, abs=0.015)
        sensors.last_t = None

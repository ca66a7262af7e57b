"""What the simulated drone's own sensors report about the true `Body` state.

    attitude:  roll/pitch + a small bias (reset by FTRIM on the ground) + noise
    yaw:       magnetometer-fused heading = true yaw + slowly drifting error + noise
    velocity:  bottom-camera optical flow, body frame (vx forward, vy right), lagged,
               with a scale error, bias and noise; fails (inertial drift, big noise)
               over a low-texture floor, in low light, or too low/high
    altitude:  ultrasonic range to the surface below (a table gives a step), bias, noise,
               optionally renewed at a lower rate and held between

The error parameters are a `SensorModel`, chosen by `[sim] sensor_model`: the
hand-set "synthetic" one, or "ardrone2", fitted to a real flight (docs/real-drone.md).
    battery:   drains with flight time

`Sensors.sample(body, t)` returns a `Reading`; it is called at 200 Hz by
`sim.core`, whose firmware uses the same reading for its own hover loop (that is
why the firmware hover drifts) and whose navdata reports it. Randomness comes
from the generator given at construction (deterministic under the sim's seed).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dronehold.sim.physics import Body
from dronehold.sim.scene import Scene

YAW_NOISE_RAD = math.radians(0.15)
YAW_DRIFT_RAD_PER_SQRT_S = math.radians(0.08)
YAW_DRIFT_RATE_RAD_S = math.radians(0.4) / 60.0
FLOW_MIN_QUALITY = 0.12                      # below: no lock
ULTRASONIC_MIN_M, ULTRASONIC_MAX_M = 0.2, 6.0
FLIGHT_MINUTES = 12.0                        # on a full battery (the AR.Drone 2's 1000 mAh pack)
BATTERY_IDLE_PCT_S = 100.0 / (3 * 3600)


@dataclass(frozen=True)
class SensorModel:
    """The sensor error parameters (`[sim] sensor_model` picks one of `SENSOR_MODELS`)."""
    attitude_noise_deg: float = 0.08        # white, per 200 Hz sample
    attitude_bias_deg: float = 0.4          # max |bias| per axis before FTRIM
    flow_tau_s: float = 0.04                # the optical flow lags the true velocity
    flow_noise_m_s: float = 0.025           # at full texture quality
    flow_noise_tau_s: float = 0.0           # correlation time of the flow noise (0: white per sample)
    flow_noise_per_yaw_rate: float = 0.0    # extra noise, m/s per rad/s of yaw rate (imperfect derotation)
    flow_bias_m_s: float = 0.02             # max |bias| per axis: the firmware hover drifts by it
    flow_scale_mean: float = 1.0            # the flow's mean scale (measured / true)
    flow_scale_error: float = 0.05          # max |scale - mean| per axis
    flow_lever_arm_m: float = 0.0           # the flow measures this far ahead of the yaw axis: yawing adds w * it to vy
    ultrasonic_noise_m: float = 0.004
    ultrasonic_bias_m: float = 0.0
    ultrasonic_period_s: float = 0.0        # a new reading this often, held between (0: every sample)


# "synthetic": the hand-set model every figure up to issue 22 was measured on;
# "ardrone2": fitted to a real AR.Drone 2 flight with motion capture (docs/real-drone.md)
SENSOR_MODELS: dict[str, SensorModel] = {
    "synthetic": SensorModel(),
    "ardrone2": SensorModel(attitude_noise_deg=0.045, flow_noise_m_s=0.015, flow_noise_tau_s=0.25,
                            flow_noise_per_yaw_rate=0.11, flow_bias_m_s=0.01, flow_scale_mean=0.82, flow_lever_arm_m=-0.09,
                            ultrasonic_noise_m=0.014, ultrasonic_bias_m=-0.023, ultrasonic_period_s=1.0 / 57.0),
}


@dataclass
class Reading:
    roll: float                 # rad
    pitch: float
    yaw: float
    vx_fwd_m_s: float           # body frame, optical flow
    vy_right_m_s: float
    vz_m_s: float               # up
    altitude_m: float           # ultrasonic, above the surface below
    flow_ok: bool
    battery_pct: float


class Sensors:
    def __init__(self, scene: Scene, rng: np.random.Generator, battery_pct: float = 90.0,
                 model: SensorModel = SensorModel(), flight_minutes: float = FLIGHT_MINUTES) -> None:
        self.scene = scene
        self.rng = rng
        self.model = m = model
        bias = math.radians(m.attitude_bias_deg)
        self.attitude_bias = rng.uniform(-bias, bias, size=2)
        self.flow_bias = rng.uniform(-m.flow_bias_m_s, m.flow_bias_m_s, size=2)
        self.flow_scale = m.flow_scale_mean + rng.uniform(-m.flow_scale_error, m.flow_scale_error, size=2)
        self.flow_noise = np.zeros(2)       # the correlated flow noise (unit variance), flow_noise_tau_s > 0
        self._altitude_held: float | None = None
        self._altitude_next_t = 0.0
        self.yaw_error = 0.0
        self.yaw_drift_sign = 1.0 if rng.random() < 0.5 else -1.0
        self.flow = np.zeros(2)
        self.vz_filtered = 0.0
        self.battery_pct = float(battery_pct)
        self._flying_pct_s = 100.0 / (60.0 * flight_minutes)
        self.last_t: float | None = None

    def ftrim(self) -> None:
        """Flat trim on the ground: the attitude bias goes (almost) away."""
        self.attitude_bias *= 0.1

    def calibrate_magnetometer(self) -> None:
        self.yaw_error = 0.0

    def flow_quality(self, body: Body) -> float:
        ground_z, texture_q = self.scene.floor_below(float(body.position_m[0]), float(body.position_m[1]))
        height = float(body.position_m[2]) - ground_z
        light_q = min(1.0, max(0.0, (self.scene.light - 0.05) / 0.2))   # the bottom camera needs some light
        height_q = 1.0 if 0.25 <= height <= 3.5 else 0.0
        return texture_q * light_q * height_q

    def sample(self, body: Body, t: float, flying: bool) -> Reading:
        dt = 0.0 if self.last_t is None else max(0.0, t - self.last_t)
        self.last_t = t
        rng, m = self.rng, self.model
        # battery
        self.battery_pct = max(0.0, self.battery_pct - dt * (self._flying_pct_s if flying else BATTERY_IDLE_PCT_S))
        # attitude
        att_noise = math.radians(m.attitude_noise_deg)
        roll = body.roll + self.attitude_bias[0] + rng.normal(0.0, att_noise)
        pitch = body.pitch + self.attitude_bias[1] + rng.normal(0.0, att_noise)
        # yaw: random walk plus a slow steady drift of the magnetometer fusion
        self.yaw_error += rng.normal(0.0, YAW_DRIFT_RAD_PER_SQRT_S * math.sqrt(dt)) + \
            self.yaw_drift_sign * YAW_DRIFT_RATE_RAD_S * dt
        yaw = math.remainder(body.yaw + self.yaw_error + rng.normal(0.0, YAW_NOISE_RAD), 2 * math.pi)
        # optical flow (body frame): forward = (sin psi, cos psi), right = (cos psi, -sin psi)
        s, c = math.sin(body.yaw), math.cos(body.yaw)
        vxw, vyw = body.velocity_m_s[0], body.velocity_m_s[1]
        v_true = np.array([vxw * s + vyw * c, vxw * c - vyw * s])
        quality = self.flow_quality(body)
        flow_ok = quality >= FLOW_MIN_QUALITY
        a = min(1.0, dt / m.flow_tau_s) if dt > 0 else 1.0
        if body.on_ground and not flying:
            target = np.zeros(2)
            noise = 0.002
        elif flow_ok:
            # the flow's measuring point is flow_lever_arm_m ahead of the yaw axis: it swings sideways in a turn
            target = v_true * self.flow_scale + self.flow_bias + np.array([0.0, m.flow_lever_arm_m * body.yaw_rate])
            noise = m.flow_noise_m_s / max(quality, 0.3) + m.flow_noise_per_yaw_rate * abs(body.yaw_rate)
        else:
            # no lock: the firmware falls back on integrating its accelerometers, which drifts
            target = self.flow * 0.999 + rng.normal(0.0, 0.02, size=2)
            noise = 0.15
        self.flow = self.flow + a * (target - self.flow)
        z = rng.normal(0.0, 1.0, size=2)
        if m.flow_noise_tau_s > 0.0:
            # first-order Gauss-Markov: the real flow's error is correlated over ~0.25 s
            phi = math.exp(-dt / m.flow_noise_tau_s)
            self.flow_noise = phi * self.flow_noise + math.sqrt(1.0 - phi * phi) * z
            z = self.flow_noise
        v_meas = self.flow + noise * z
        altitude = self._altitude(body, t, flying)
        self.vz_filtered += a * (float(body.velocity_m_s[2]) - self.vz_filtered)
        return Reading(roll, pitch, yaw, float(v_meas[0]), float(v_meas[1]),
                       self.vz_filtered + rng.normal(0.0, 0.01), altitude, flow_ok, self.battery_pct)

    def _altitude(self, body: Body, t: float, flying: bool) -> float:
        """Ultrasonic range to whatever is below; with ultrasonic_period_s the reading is
        renewed at that rate and held between (the real one updates at ~57 Hz)."""
        m = self.model
        if body.on_ground and not flying:
            self._altitude_held = None
            return 0.0
        if self._altitude_held is not None and m.ultrasonic_period_s > 0.0 and t < self._altitude_next_t:
            return self._altitude_held
        ground_z, _ = self.scene.floor_below(float(body.position_m[0]), float(body.position_m[1]))
        height = float(body.position_m[2]) - ground_z
        tilt = math.cos(body.roll) * math.cos(body.pitch)
        altitude = min(ULTRASONIC_MAX_M, max(ULTRASONIC_MIN_M, height / max(tilt, 0.5)))
        altitude += m.ultrasonic_bias_m + self.rng.normal(0.0, m.ultrasonic_noise_m)
        self._altitude_held = altitude
        # the next reading one period after this one's slot, so the mean rate is exactly 1/period
        self._altitude_next_t += m.ultrasonic_period_s
        if self._altitude_next_t <= t:
            self._altitude_next_t = t + m.ultrasonic_period_s
        return altitude

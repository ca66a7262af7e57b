"""What the simulated drone's own sensors report about the true `Body` state.

    attitude:  roll/pitch + a small bias (reset by FTRIM on the ground) + noise
    yaw:       magnetometer-fused heading = true yaw + slowly drifting error + noise
    velocity:  bottom-camera optical flow, body frame (vx forward, vy right), lagged,
               with a scale error, bias and noise; fails (inertial drift, big noise)
               over a low-texture floor, in low light, or too low/high
    altitude:  ultrasonic range to the surface below (a table gives a step), noise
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

ATTITUDE_NOISE_RAD = math.radians(0.08)
ATTITUDE_BIAS_RAD = math.radians(0.4)        # max |bias| per axis before FTRIM
YAW_NOISE_RAD = math.radians(0.15)
YAW_DRIFT_RAD_PER_SQRT_S = math.radians(0.08)
YAW_DRIFT_RATE_RAD_S = math.radians(0.4) / 60.0
FLOW_TAU_S = 0.04                            # the optical flow lags the true velocity
FLOW_NOISE_M_S = 0.025
FLOW_BIAS_M_S = 0.02                         # max |bias| per axis: the firmware hover drifts by it
FLOW_SCALE_ERROR = 0.05                      # max |scale error|
FLOW_MIN_QUALITY = 0.12                      # below: no lock
ULTRASONIC_NOISE_M = 0.004
ULTRASONIC_MIN_M, ULTRASONIC_MAX_M = 0.2, 6.0
BATTERY_FLYING_PCT_S = 100.0 / (12 * 60)     # ~12 minutes of flight
BATTERY_IDLE_PCT_S = 100.0 / (3 * 3600)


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
    def __init__(self, scene: Scene, rng: np.random.Generator, battery_pct: float = 90.0) -> None:
        self.scene = scene
        self.rng = rng
        self.attitude_bias = rng.uniform(-ATTITUDE_BIAS_RAD, ATTITUDE_BIAS_RAD, size=2)
        self.flow_bias = rng.uniform(-FLOW_BIAS_M_S, FLOW_BIAS_M_S, size=2)
        self.flow_scale = 1.0 + rng.uniform(-FLOW_SCALE_ERROR, FLOW_SCALE_ERROR, size=2)
        self.yaw_error = 0.0
        self.yaw_drift_sign = 1.0 if rng.random() < 0.5 else -1.0
        self.flow = np.zeros(2)
        self.vz_filtered = 0.0
        self.battery_pct = float(battery_pct)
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
        rng = self.rng
        # battery
        self.battery_pct = max(0.0, self.battery_pct - dt * (BATTERY_FLYING_PCT_S if flying else BATTERY_IDLE_PCT_S))
        # attitude
        roll = body.roll + self.attitude_bias[0] + rng.normal(0.0, ATTITUDE_NOISE_RAD)
        pitch = body.pitch + self.attitude_bias[1] + rng.normal(0.0, ATTITUDE_NOISE_RAD)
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
        a = min(1.0, dt / FLOW_TAU_S) if dt > 0 else 1.0
        if body.on_ground and not flying:
            target = np.zeros(2)
            noise = 0.002
        elif flow_ok:
            target = v_true * self.flow_scale + self.flow_bias
            noise = FLOW_NOISE_M_S / max(quality, 0.3)
        else:
            # no lock: the firmware falls back on integrating its accelerometers, which drifts
            target = self.flow * 0.999 + rng.normal(0.0, 0.02, size=2)
            noise = 0.15
        self.flow = self.flow + a * (target - self.flow)
        v_meas = self.flow + rng.normal(0.0, noise, size=2)
        # ultrasonic altitude above whatever is below
        ground_z, _ = self.scene.floor_below(float(body.position_m[0]), float(body.position_m[1]))
        height = float(body.position_m[2]) - ground_z
        if body.on_ground and not flying:
            altitude = 0.0
        else:
            tilt = math.cos(body.roll) * math.cos(body.pitch)
            altitude = min(ULTRASONIC_MAX_M, max(ULTRASONIC_MIN_M, height / max(tilt, 0.5)))
            altitude += rng.normal(0.0, ULTRASONIC_NOISE_M)
        self.vz_filtered += a * (float(body.velocity_m_s[2]) - self.vz_filtered)
        return Reading(roll, pitch, yaw, float(v_meas[0]), float(v_meas[1]),
                       self.vz_filtered + rng.normal(0.0, 0.01), altitude, flow_ok, self.battery_pct)

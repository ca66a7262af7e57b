"""Rigid-body dynamics of the simulated AR.Drone 2 with its inner attitude loops.

The firmware (`sim.firmware`) decides what the motors are asked to do — a tilt
(roll, pitch), a vertical speed and a yaw rate — and `Body.step` integrates the
airframe under those set points at >= 200 Hz (semi-implicit Euler, dt = 5 ms).
These are the simulator's own "true" dynamics; they deliberately differ from the
tum_ardrone constants the EKF uses (flight-model.md), so the filter faces model
error as on a real drone.

    tilt:      d(phi)/dt   = (phi_cmd   - phi)   / TAU_TILT_S   (rate-limited)
               d(theta)/dt = (theta_cmd - theta) / TAU_TILT_S
    yaw rate:  d(r)/dt     = (r_cmd - r) / TAU_YAW_S,   d(psi)/dt = r
    vertical:  a_z = (vz_cmd - vz) / TAU_VZ_S            (thrust regulated by the altitude loop)
    thrust:    a_xy = (g + a_z) * b_xy / b_z,            b = R_world_from_body @ e_z
    drag:      a_xy -= DRAG_LINEAR * v_air + DRAG_QUADRATIC * |v_air| v_air,  v_air = v - wind
    motors off: free fall (gravity and drag only); the ground (the floor or a box top
               below) stops the body.

With these constants, full tilt (12 degrees) gives about 2.1 m/s^2 and a top speed
of about 2.5 m/s. Called by `sim.core` only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from dronehold.geometry import R_world_from_body, wrap_rad

G_M_S2 = 9.81
TAU_TILT_S = 0.16          # attitude loop time constant (tum_ardrone's fit: 1/7 s)
TILT_RATE_MAX_RAD_S = 4.0  # the attitude loop saturates
TAU_YAW_S = 0.12
TAU_VZ_S = 0.35
DRAG_LINEAR_1_S = 0.42
DRAG_QUADRATIC_1_M = 0.12
DRAG_VERTICAL_1_S = 0.3
DT_S = 0.005               # 200 Hz


@dataclass
class Actuation:
    """What the firmware asks of the airframe for the next step."""
    motors_on: bool = False
    roll_cmd_rad: float = 0.0
    pitch_cmd_rad: float = 0.0
    vz_cmd_m_s: float = 0.0
    yaw_rate_cmd_rad_s: float = 0.0


@dataclass
class Body:
    position_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    velocity_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    roll_rate: float = 0.0
    pitch_rate: float = 0.0
    yaw_rate: float = 0.0
    on_ground: bool = True

    def accel_horizontal(self, a_z: float, wind_m_s: np.ndarray) -> np.ndarray:
        """Horizontal acceleration from the tilted thrust and air drag."""
        b = R_world_from_body(self.roll, self.pitch, self.yaw)[:, 2]
        thrust_xy = (G_M_S2 + a_z) * b[:2] / max(b[2], 0.2)
        v_air = self.velocity_m_s[:2] - wind_m_s[:2]
        drag = DRAG_LINEAR_1_S * v_air + DRAG_QUADRATIC_1_M * float(np.linalg.norm(v_air)) * v_air
        return thrust_xy - drag

    def step(self, act: Actuation, dt: float, wind_m_s: np.ndarray, ground_z_m: float,
             extra_accel_m_s2: np.ndarray | None = None) -> None:
        """Advance by dt under `act`, wind (world, m/s) and the ground height below."""
        if act.motors_on:
            self._attitude(act, dt)
            a_z = (act.vz_cmd_m_s - self.velocity_m_s[2]) / TAU_VZ_S
            a_xy = self.accel_horizontal(a_z, wind_m_s)
            if self.on_ground and a_z <= 0.0:
                # sitting on the ground with idling motors: no sliding, no tilt
                a_xy[:] = 0.0
        else:
            # motors stopped: the attitude stays where it was, gravity and drag act
            self.roll_rate = self.pitch_rate = 0.0
            self.yaw_rate *= max(0.0, 1.0 - dt / TAU_YAW_S)
            v_air = self.velocity_m_s[:2] - wind_m_s[:2]
            a_xy = -(DRAG_LINEAR_1_S * v_air + DRAG_QUADRATIC_1_M * float(np.linalg.norm(v_air)) * v_air)
            a_z = -G_M_S2 - DRAG_VERTICAL_1_S * self.velocity_m_s[2]
            if self.on_ground:
                a_xy[:] = 0.0   # resting on the ground: the wind does not slide it
        if extra_accel_m_s2 is not None:
            a_xy = a_xy + extra_accel_m_s2[:2]
        self.velocity_m_s[:2] += a_xy * dt
        self.velocity_m_s[2] += a_z * dt
        self.position_m += self.velocity_m_s * dt
        self.yaw = wrap_rad(self.yaw + self.yaw_rate * dt)
        # ground contact
        if self.position_m[2] <= ground_z_m:
            self.position_m[2] = ground_z_m
            if self.velocity_m_s[2] < 0.0:
                self.velocity_m_s[2] = 0.0
            self.velocity_m_s[:2] = 0.0
            self.on_ground = True
            if not act.motors_on:
                self.roll = self.pitch = 0.0
        else:
            self.on_ground = False

    def _attitude(self, act: Actuation, dt: float) -> None:
        for name, cmd in (("roll", act.roll_cmd_rad), ("pitch", act.pitch_cmd_rad)):
            angle = getattr(self, name)
            rate = max(-TILT_RATE_MAX_RAD_S, min(TILT_RATE_MAX_RAD_S, (cmd - angle) / TAU_TILT_S))
            setattr(self, name, angle + rate * dt)
            setattr(self, f"{name}_rate", rate)
        self.yaw_rate += (act.yaw_rate_cmd_rad_s - self.yaw_rate) * min(1.0, dt / TAU_YAW_S)


def push_speed_m_s(distance_m: float) -> float:
    """The horizontal speed that a level, uncontrolled body coasts `distance_m` from,
    under the linear + quadratic drag above (no wind):
    d = ln(1 + c_q v0 / c_l) / c_q  =>  v0 = c_l (exp(c_q d) - 1) / c_q."""
    return DRAG_LINEAR_1_S * (math.exp(DRAG_QUADRATIC_1_M * distance_m) - 1.0) / DRAG_QUADRATIC_1_M

"""The flight model of the 10-state EKF: state transition f, its Jacobian, and Q.

Called by `dronehold.ekf.filter.Ekf.predict` for every prediction step (<= 10 ms)
and by the delay compensator when it re-propagates or predicts ahead. Pure
numpy, no state of its own apart from the constants it is built with (from the
`[ekf]` settings: the tum_ardrone constants "used at run time", see
docs/flight-model.md).

State x (10,), world frame x right, y forward, z up; angles in degrees:

    x = (x, y, z, dx, dy, dz, phi, theta, psi, dpsi)
         m  m  m  m/s m/s m/s deg  deg    deg  deg/s

Control u = (u_roll, u_pitch, u_yaw, u_gaz) in [-1, 1] (the PCMD values), or
None when no command acts (landed, stale > 200 ms, hover-by-firmware is u = 0).

One step of length dt (tum_ardrone form):

    phi+   = phi   + dt*c3*(c4*clip(u_roll, .5)  - phi)        (u given)
    theta+ = theta + dt*c3*(c4*clip(u_pitch, .5) - theta)      (u given)
    dpsi+  = dpsi  + dt*c5*(c6*u_yaw - dpsi)                    (u given)
    psi+   = psi   + dt*dpsi
    Fx = cos(psi) sin(phi) cos(theta) - sin(psi) sin(theta)
    Fy = -sin(psi) sin(phi) cos(theta) - cos(psi) sin(theta)
    dx+ = dx + dt*c1*(c2*Fx - dx)                               (flying)
    dy+ = dy + dt*c1*(c2*Fy - dy)                               (flying)
    dz+ = dz + dt*c7*(c8*g - dz),  g = u_gaz (x2 when < 0)      (u given)
    p+  = p + dt*v + dt*(v+ - v)/2

Without a command the attitude and the yaw rate keep their values (random walk
through Q); while landed the velocities do not change by the model either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dronehold.config import EkfSettings
from dronehold.geometry import wrap_deg

DEG = math.pi / 180.0

# state indices, named so the sensor models and the stage read like the maths
X, Y, Z, DX, DY, DZ, ROLL, PITCH, YAW, DYAW = range(10)
N_STATE = 10


@dataclass(frozen=True)
class FlightModel:
    """Values from the [ekf] settings (`from_settings`), the one place they default."""
    c: tuple[float, ...]               # c1..c8
    accel_sigma_xy: float              # m/s^2, white acceleration noise
    accel_sigma_z: float               # m/s^2
    attitude_sigma_deg_s: float        # roll/pitch random-walk rate
    yaw_rate_sigma_deg_s2: float       # yaw acceleration noise

    @classmethod
    def from_settings(cls, e: EkfSettings) -> "FlightModel":
        return cls(tuple(e.model_c), e.accel_sigma_xy, e.accel_sigma_z, e.attitude_sigma_deg_s, e.yaw_rate_sigma_deg_s2)

    def step(self, x: np.ndarray, u: tuple[float, float, float, float] | None, dt: float,
             flying: bool) -> tuple[np.ndarray, np.ndarray]:
        """One prediction step: returns (x+, F = df/dx), x a flat (10,) array."""
        c1, c2, c3, c4, c5, c6, c7, c8 = self.c
        px, py, pz, vx, vy, vz, phi, theta, psi, dpsi = x.tolist()   # python floats: cheaper maths
        # F is built from python floats in one np.array call (element-wise numpy
        # assignment was half the cost of a step; the arithmetic is the same)
        f_att = f_dyaw = f_dz = 1.0
        nphi, ntheta, ndpsi, nvz = phi, theta, dpsi, vz
        if u is not None:
            ur = min(0.5, max(-0.5, u[0]))
            up = min(0.5, max(-0.5, u[1]))
            nphi = phi + dt * c3 * (c4 * ur - phi)
            ntheta = theta + dt * c3 * (c4 * up - theta)
            f_att = 1.0 - dt * c3
            ndpsi = dpsi + dt * c5 * (c6 * u[2] - dpsi)
            f_dyaw = 1.0 - dt * c5
            gaz = u[3] * 2.0 if u[3] < 0.0 else u[3]
            nvz = vz + dt * c7 * (c8 * gaz - vz)
            f_dz = 1.0 - dt * c7
        npsi = wrap_deg(psi + dt * dpsi)

        nvx, nvy = vx, vy
        f_v = 1.0
        xr = xp = xy = yr = yp = yy = 0.0          # d(dx+, dy+)/d(roll, pitch, yaw)
        if flying:
            sp, cp = math.sin(phi * DEG), math.cos(phi * DEG)
            st, ct = math.sin(theta * DEG), math.cos(theta * DEG)
            ss, cs = math.sin(psi * DEG), math.cos(psi * DEG)
            fx = cs * sp * ct - ss * st
            fy = -ss * sp * ct - cs * st
            nvx = vx + dt * c1 * (c2 * fx - vx)
            nvy = vy + dt * c1 * (c2 * fy - vy)
            k = dt * c1 * c2 * DEG     # d(dx+)/d(angle in deg) = k * dF/d(angle in rad)
            f_v = 1.0 - dt * c1
            xr, xp, xy = k * (cs * cp * ct), k * (-cs * sp * st - ss * ct), k * (-ss * sp * ct - cs * st)
            yr, yp, yy = k * (-ss * cp * ct), k * (ss * sp * st - cs * ct), k * (-cs * sp * ct + ss * st)

        # p+ = p + dt*(v + v+)/2, so dp+/dx = dt/2 * (dv/dx + dv+/dx)
        half = 0.5 * dt
        F = np.array([
            # x    y    z    dx                     dy                     dz                     roll       pitch      yaw        dyaw
            [1.0, 0.0, 0.0, half * f_v + half * 1.0, 0.0, 0.0, half * xr, half * xp, half * xy, 0.0],
            [0.0, 1.0, 0.0, 0.0, half * f_v + half * 1.0, 0.0, half * yr, half * yp, half * yy, 0.0],
            [0.0, 0.0, 1.0, 0.0, 0.0, half * f_dz + half * 1.0, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, f_v, 0.0, 0.0, xr, xp, xy, 0.0],
            [0.0, 0.0, 0.0, 0.0, f_v, 0.0, yr, yp, yy, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, f_dz, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, f_att, 0.0, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, f_att, 0.0, 0.0],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, dt],
            [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, f_dyaw],
        ])
        xn = np.array([px + half * (vx + nvx), py + half * (vy + nvy), pz + half * (vz + nvz),
                       nvx, nvy, nvz, nphi, ntheta, npsi, ndpsi])
        return xn, F

    def process_noise(self, dt: float) -> np.ndarray:
        """Q for one step of length dt: white acceleration on each position axis
        (discrete Wiener model: [dt^4/4, dt^3/2; dt^3/2, dt^2] * sigma^2), a random
        walk on roll/pitch, white acceleration on yaw."""
        Q = np.zeros((N_STATE, N_STATE))
        d2, d3, d4 = dt * dt, dt ** 3 / 2.0, dt ** 4 / 4.0
        for p, v, s in ((X, DX, self.accel_sigma_xy), (Y, DY, self.accel_sigma_xy), (Z, DZ, self.accel_sigma_z)):
            s2 = s * s
            Q[p, p] = d4 * s2
            Q[p, v] = Q[v, p] = d3 * s2
            Q[v, v] = d2 * s2
        Q[ROLL, ROLL] = Q[PITCH, PITCH] = (self.attitude_sigma_deg_s * dt) ** 2
        s2 = self.yaw_rate_sigma_deg_s2 ** 2
        Q[YAW, YAW] = d4 * s2
        Q[YAW, DYAW] = Q[DYAW, YAW] = d3 * s2
        Q[DYAW, DYAW] = d2 * s2
        return Q


def control_from_command(kind: str, roll: float, pitch: float, yaw: float, gaz: float,
                         ) -> tuple[float, float, float, float] | None:
    """The model's u for a Command: "move" -> its four values, "hover" -> zeros (the
    firmware levels the drone), anything else (takeoff, land, ...) -> None. A value
    outside +-1.01 means a corrupt command: no control term (flight-model.md)."""
    if kind == "hover":
        return (0.0, 0.0, 0.0, 0.0)
    if kind != "move":
        return None
    u = (float(roll), float(pitch), float(yaw), float(gaz))
    if any(not math.isfinite(v) or abs(v) > 1.01 for v in u):
        return None
    return u

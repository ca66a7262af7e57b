"""Measurement models h(x) with their Jacobians H for the EKF's two sensors.

Called by the delay compensator (`dronehold.ekf.delay`) when it applies a
navdata packet or a visual pose at its capture time. Each builder returns a
`Measurement` (z, h(x), H, R, which rows are angles) that
`dronehold.ekf.filter.Ekf.update` consumes; angles are unwrapped next to the
state before they get here, so every residual is small.

Navdata (body frame: vx forward, vy right; yaw psi clockwise, heading (sin psi, cos psi)):

    vx_body = dx sin(psi) + dy cos(psi)
    vy_body = dx cos(psi) - dy sin(psi) + r * dpsi       (dpsi in rad/s)
    roll = phi,  pitch = theta
    yaw:      z_yaw = yaw_nav + yaw_offset            h = psi
    altitude: z_z   = alt + altitude_offset           h = z

r (`[ekf] flow_lever_arm_m`) is where along the body axis the optical flow's velocity
is measured, ahead of the yaw axis (negative: behind): while the drone yaws, that point
moves sideways at r * dpsi, the centre does not (docs/real-drone.md, section 2).

Yaw and altitude are fused as increments: the offsets move with every visual correction
(so navdata yaw drift and the floor height under the drone never fight the
map), and an altitude jump the state does not explain is a floor step: it is
not fused, the altitude offset is re-based instead (dronehold.ekf.delay).
Visual pose: the camera pose in the world frame
(`WorldFromMap.world_from_map_pose` with the current metric scale), moved to the
body centre by `geometry.body_from_camera_pose`:

    z = (x, y, z, psi)   h = (x, y, z, psi)   H = selection rows
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from dronehold.ekf.model import DEG, DX, DY, DYAW, N_STATE, PITCH, ROLL, X, Y, YAW, Z
from dronehold.geometry import wrap_deg


@dataclass
class Measurement:
    z: np.ndarray          # (k,) observed values (angles unwrapped next to h)
    hx: np.ndarray         # (k,) predicted values h(x)
    H: np.ndarray          # (k, 10) Jacobian dh/dx
    R: np.ndarray          # (k, k) noise covariance
    yaw_row: int = -1      # index of the yaw row (its residual is wrapped), -1 if none


def unwrap_near(angle_deg: float, reference_deg: float) -> float:
    """The representation of `angle_deg` (mod 360) closest to `reference_deg`."""
    return reference_deg + wrap_deg(angle_deg - reference_deg)


def body_velocity(x: np.ndarray, flow_lever_m: float = 0.0) -> tuple[float, float]:
    """The navdata body velocity (forward, right) the state predicts: the centre's velocity
    plus the sideways motion of the flow's measuring point while the drone yaws."""
    psi = float(x[YAW]) * DEG
    s, c = math.sin(psi), math.cos(psi)
    dx, dy = float(x[DX]), float(x[DY])
    return dx * s + dy * c, dx * c - dy * s + flow_lever_m * float(x[DYAW]) * DEG


def navdata_measurement(x: np.ndarray, vx_body: float, vy_body: float, roll_deg: float, pitch_deg: float,
                        yaw_obs_deg: float | None, z_obs_m: float | None,
                        sigma_v: float, sigma_att: float, sigma_yaw: float, sigma_alt: float,
                        use_velocity: bool = True, flow_lever_m: float = 0.0) -> Measurement:
    """Rows: [vx_body, vy_body] (if use_velocity), roll, pitch, [yaw], [z]."""
    dx, dy, psi_deg = float(x[DX]), float(x[DY]), float(x[YAW])
    psi = psi_deg * DEG
    s, c = math.sin(psi), math.cos(psi)
    k = (2 if use_velocity else 0) + 2 + (yaw_obs_deg is not None) + (z_obs_m is not None)
    H = np.zeros((k, N_STATE))
    z = np.empty(k)
    hx = np.empty(k)
    var = np.empty(k)
    r = 0
    if use_velocity:
        H[0, DX], H[0, DY], H[0, YAW] = s, c, (dx * c - dy * s) * DEG
        H[1, DX], H[1, DY], H[1, YAW] = c, -s, (-dx * s - dy * c) * DEG
        # no H[1, DYAW]: the lever term is a correction by the yaw rate the navdata yaw gives, not a
        # measurement of it (a noisy flow would otherwise drive the yaw rate)
        z[0], z[1] = vx_body, vy_body
        hx[0], hx[1] = body_velocity(x, flow_lever_m)
        var[0] = var[1] = sigma_v * sigma_v
        r = 2
    yaw_row = -1
    for idx, value, sigma in ((ROLL, roll_deg, sigma_att), (PITCH, pitch_deg, sigma_att),
                              (YAW, yaw_obs_deg, sigma_yaw), (Z, z_obs_m, sigma_alt)):
        if value is None:
            continue
        if idx == YAW:
            value = unwrap_near(value, psi_deg)
            yaw_row = r
        H[r, idx] = 1.0
        z[r], hx[r], var[r] = value, x[idx], sigma * sigma
        r += 1
    return Measurement(z, hx, H, np.diag(var), yaw_row)


def visual_measurement(x: np.ndarray, position_m: np.ndarray, yaw_deg: float,
                       R_position: np.ndarray, sigma_yaw_deg: float) -> Measurement:
    """Body position and yaw from the visual pose (already in the world frame)."""
    H = np.zeros((4, N_STATE))
    H[0, X] = H[1, Y] = H[2, Z] = H[3, YAW] = 1.0
    z = np.array([position_m[0], position_m[1], position_m[2], unwrap_near(yaw_deg, x[YAW])])
    R = np.zeros((4, 4))
    R[:3, :3] = R_position
    R[3, 3] = sigma_yaw_deg ** 2
    return Measurement(z, H @ x, H, R, 3)

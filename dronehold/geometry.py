"""Frames and rotations shared by the simulator, the tracker, the mapper and the EKF.

World frame (tum_ardrone's): x right, y forward, z up at yaw 0; origin where the
map was initialised. Body frame: the same axes fixed to the drone. Angles:
roll phi (+ = right side down), pitch theta (- = nose down), yaw psi
(+ = clockwise seen from above, so heading (sin psi, cos psi) in world x, y).

    R_world_from_body = Rz(-psi) @ Rx(theta) @ Ry(phi)

Camera frame (OpenCV): x right, y down, z forward (the front camera looks along
the body's +y). Transforms are named by direction: `T_a_from_b` maps b-coordinates
to a-coordinates, so products read left to right.
"""

from __future__ import annotations

import math

import numpy as np

from dronehold.errors import MessageError

# camera axes expressed in the body frame: cam x = body +x (right), cam y = body -z
# (down), cam z = body +y (forward)
R_BODY_FROM_CAM = np.array([[1.0, 0.0, 0.0],
                            [0.0, 0.0, 1.0],
                            [0.0, -1.0, 0.0]])


def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def R_world_from_body(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Rotation of the body at (roll, pitch, yaw) in radians."""
    return rot_z(-yaw) @ rot_x(pitch) @ rot_y(roll)


def euler_from_R_world_from_body(R: np.ndarray) -> tuple[float, float, float]:
    """Inverse of `R_world_from_body`: (roll, pitch, yaw) in radians."""
    # R = Rz(-psi) Rx(theta) Ry(phi); R[2,1] = sin(theta)
    pitch = math.asin(max(-1.0, min(1.0, R[2, 1])))
    roll = math.atan2(-R[2, 0], R[2, 2])
    yaw = math.atan2(R[0, 1], R[1, 1])
    return roll, pitch, yaw


def wrap_deg(a: float) -> float:
    """Angle in degrees wrapped to [-180, 180)."""
    return (a + 180.0) % 360.0 - 180.0


def wrap_rad(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def T_world_from_cam(position_body: np.ndarray, roll: float, pitch: float, yaw: float,
                     camera_offset_m: float) -> np.ndarray:
    """4x4 camera pose for a body at `position_body` (world) and attitude (radians);
    the camera sits `camera_offset_m` ahead of the body centre."""
    R_wb = R_world_from_body(roll, pitch, yaw)
    T = np.eye(4)
    T[:3, :3] = R_wb @ R_BODY_FROM_CAM
    T[:3, 3] = np.asarray(position_body, float) + R_wb @ np.array([0.0, camera_offset_m, 0.0])
    return T


def body_from_camera_pose(T_world_from_cam_: np.ndarray, camera_offset_m: float) -> tuple[np.ndarray, float, float, float]:
    """Inverse of `T_world_from_cam`: body position (world) and (roll, pitch, yaw) radians."""
    R_wb = T_world_from_cam_[:3, :3] @ R_BODY_FROM_CAM.T
    p = T_world_from_cam_[:3, 3] - R_wb @ np.array([0.0, camera_offset_m, 0.0])
    return (p, *euler_from_R_world_from_body(R_wb))


def invert(T: np.ndarray) -> np.ndarray:
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def pose16(T: np.ndarray) -> list[float]:
    """A 4x4 pose as the 16 row-major floats a message carries."""
    return [float(v) for v in np.asarray(T, float).reshape(16)]


def pose_from16(v, what: str) -> np.ndarray:
    """16 row-major numbers from a message -> a 4x4 rigid transform; a MessageError
    naming `what` for anything else."""
    if not isinstance(v, (list, tuple)) or len(v) != 16:
        raise MessageError(f"{what} needs 16 numbers (row-major 4x4)")
    try:
        T = np.asarray(v, float).reshape(4, 4)
    except (TypeError, ValueError):
        raise MessageError(f"{what} holds non-numbers") from None
    if not np.all(np.isfinite(T)) or abs(np.linalg.det(T[:3, :3]) - 1.0) > 1e-2:
        raise MessageError(f"{what} is not a rigid transform")
    return T


def hat(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def so3_exp(w: np.ndarray) -> np.ndarray:
    th = float(np.linalg.norm(w))
    K = hat(w)
    if th < 1e-9:
        return np.eye(3) + K
    return np.eye(3) + math.sin(th) / th * K + (1.0 - math.cos(th)) / th**2 * (K @ K)


def so3_log(R: np.ndarray) -> np.ndarray:
    c = max(-1.0, min(1.0, (np.trace(R) - 1.0) / 2.0))
    th = math.acos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if th < 1e-7:
        return v / 2.0
    if math.pi - th < 1e-5:
        # near pi: axis from the largest diagonal element
        k = int(np.argmax(np.diag(R)))
        a = np.sqrt(max(0.0, (R[k, k] + 1.0) / 2.0))
        axis = (R[:, k] + np.eye(3)[k]) / (2.0 * a) if a > 1e-9 else np.eye(3)[k]
        axis /= np.linalg.norm(axis)
        return axis * th
    return v * th / (2.0 * math.sin(th))


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """xi = (translation part v, rotation part w) -> 4x4, with the left Jacobian."""
    v, w = np.asarray(xi[:3], float), np.asarray(xi[3:], float)
    th = float(np.linalg.norm(w))
    K = hat(w)
    R = so3_exp(w)
    if th < 1e-9:
        V = np.eye(3) + 0.5 * K
    else:
        V = np.eye(3) + (1 - math.cos(th)) / th**2 * K + (th - math.sin(th)) / th**3 * (K @ K)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = V @ v
    return T


def quat_from_R(R: np.ndarray) -> np.ndarray:
    """Rotation -> unit quaternion (qx, qy, qz, qw), qw >= 0."""
    m = R
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s]
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
        q = [0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] > m[2, 2]:
        s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
        q = [(m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s, (m[1, 0] - m[0, 1]) / s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def R_from_quat(q: np.ndarray) -> np.ndarray:
    x, y, z, w = (float(v) for v in q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])

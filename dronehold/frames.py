"""The map frame and the world frame, and the similarity that joins them.

The mapper builds its map in map units (scale from the assumed initial baseline).
At initialisation it anchors the map to the EKF's world frame: `WorldFromMap`
(s, R, t) with p_world = s * R @ p_map + t, R and t from the EKF's camera pose at
keyframe 1, s = 1 (the assumed baseline makes one map unit a nominal metre).
The EKF then refines the metric scale lambda (metres per nominal map unit) and
applies it about the anchor point t: p_world = lambda * s * R @ p_map + t.

The tracker converts the EKF's predicted body pose into a map-frame camera prior
with `map_from_world_pose`; the EKF converts the tracker's map-frame camera pose
into a world-frame body pose with `world_from_map_pose`. Both use this module so
the two conversions are exact inverses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dronehold.geometry import R_from_quat, T_world_from_cam, quat_from_R


@dataclass(frozen=True)
class WorldFromMap:
    s: float = 1.0
    R: np.ndarray = None  # type: ignore[assignment]
    t: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        object.__setattr__(self, "R", np.eye(3) if self.R is None else np.asarray(self.R, float))
        object.__setattr__(self, "t", np.zeros(3) if self.t is None else np.asarray(self.t, float))

    # wire form: [s, qx, qy, qz, qw, tx, ty, tz] (MapUpdate.world_from_map)
    def to_list(self) -> list[float]:
        return [float(self.s), *map(float, quat_from_R(self.R)), *map(float, self.t)]

    @classmethod
    def from_list(cls, v: list[float]) -> "WorldFromMap":
        if len(v) != 8:
            raise ValueError("world_from_map needs 8 numbers: s, qx, qy, qz, qw, tx, ty, tz")
        return cls(float(v[0]), R_from_quat(np.asarray(v[1:5], float)), np.asarray(v[5:8], float))

    def point_to_world(self, p_map: np.ndarray, scale: float = 1.0) -> np.ndarray:
        return scale * self.s * (np.asarray(p_map, float) @ self.R.T) + self.t

    def point_to_map(self, p_world: np.ndarray, scale: float = 1.0) -> np.ndarray:
        return ((np.asarray(p_world, float) - self.t) @ self.R) / (scale * self.s)

    def world_from_map_pose(self, T_map_from_cam: np.ndarray, scale: float = 1.0) -> np.ndarray:
        """Camera pose in the map frame -> camera pose in the world frame (metres)."""
        T = np.eye(4)
        T[:3, :3] = self.R @ T_map_from_cam[:3, :3]
        T[:3, 3] = self.point_to_world(T_map_from_cam[:3, 3], scale)
        return T

    def map_from_world_pose(self, T_world_from_cam: np.ndarray, scale: float = 1.0) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R.T @ T_world_from_cam[:3, :3]
        T[:3, 3] = self.point_to_map(T_world_from_cam[:3, 3], scale)
        return T


def camera_pose_of(state, camera_offset_m: float) -> np.ndarray:
    """T_world_from_cam of the front camera for an EKF `State` (x y z in metres, angles in degrees)."""
    return T_world_from_cam(np.array([state.x, state.y, state.z]), np.radians(state.roll_deg),
                            np.radians(state.pitch_deg), np.radians(state.yaw_deg), camera_offset_m)

"""The mapper's map: keyframes (image pyramid, corners, pose) and map points with observations.

Owned by the mapper (`MapMaker`); the tracker holds a replica built from
`MapUpdate` messages, never this object. A keyframe keeps its full pyramid and
FAST corners (from `dronehold.vision.pyramid`) because new points are found
in it by epipolar search and existing points are re-found in it by patch
search. A map point keeps its source keyframe, pyramid level and level-0 pixel
position there (the tracker's reference patch) and every observation
(keyframe id -> level-0 pixel, level), which bundle adjustment uses.

Ids are never reused within a map, so deltas to the replica stay unambiguous.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dronehold.camera import Camera
from dronehold.geometry import invert
from dronehold.vision.pyramid import Pyramid, build_pyramid


@dataclass
class Observation:
    uv: np.ndarray          # level-0 pixel position in the keyframe (distorted image)
    level: int              # pyramid level it was measured at
    xy: np.ndarray          # the same position undistorted, normalised (z = 1 plane)


@dataclass
class MapKeyframe:
    id: int
    T_map_from_cam: np.ndarray      # 4x4 camera pose in the map frame
    image: np.ndarray               # level-0 gray image (uint8)
    pyramid: Pyramid                # levels with FAST corners
    t: float = 0.0                  # capture time of the frame
    frame_number: int = 0
    points: set[int] = field(default_factory=set)    # ids of points observed in this keyframe

    @property
    def T_cam_from_map(self) -> np.ndarray:
        return invert(self.T_map_from_cam)

    @property
    def centre(self) -> np.ndarray:
        return self.T_map_from_cam[:3, 3]


@dataclass
class MapPoint:
    id: int
    xyz: np.ndarray                 # position in the map frame
    source_kf: int                  # keyframe whose patch the tracker uses
    level: int                      # pyramid level of that patch
    uv: np.ndarray                  # level-0 pixel position of the patch centre in the source keyframe
    obs: dict[int, Observation] = field(default_factory=dict)   # keyframe id -> observation
    n_missed: int = 0               # times the mapper predicted it in a new keyframe and did not find it
    n_found: int = 0                # times it did


class Map:
    """Keyframes and points of one map (map_id); all positions in map units."""

    def __init__(self, camera: Camera, map_id: int, levels: int, fast_thresholds: tuple[int, ...],
                 min_shi_tomasi: float = 0.0) -> None:
        self.camera = camera
        self.map_id = map_id
        self.levels = levels
        self.fast_thresholds = tuple(fast_thresholds)
        self.min_shi_tomasi = min_shi_tomasi
        self.keyframes: dict[int, MapKeyframe] = {}
        self.points: dict[int, MapPoint] = {}
        self._next_kf = 1
        self._next_point = 1

    # ------------------------------------------------------------------ building
    def add_keyframe(self, image: np.ndarray, T_map_from_cam: np.ndarray, t: float = 0.0, frame_number: int = 0,
                     kf_id: int | None = None) -> MapKeyframe:
        pyr = build_pyramid(image, self.levels, self.fast_thresholds, self.min_shi_tomasi)
        if kf_id is None:
            kf_id = self._next_kf
        self._next_kf = max(self._next_kf, kf_id + 1)
        kf = MapKeyframe(kf_id, np.array(T_map_from_cam, float), pyr.levels[0].image, pyr, t, frame_number)
        self.keyframes[kf_id] = kf
        return kf

    def add_point(self, xyz: np.ndarray, source_kf: int, level: int, uv: np.ndarray, point_id: int | None = None) -> MapPoint:
        if point_id is None:
            point_id = self._next_point
        self._next_point = max(self._next_point, point_id + 1)
        p = MapPoint(point_id, np.array(xyz, float), source_kf, int(level), np.array(uv, float))
        self.points[point_id] = p
        return p

    def add_observation(self, point_id: int, kf_id: int, uv: np.ndarray, level: int,
                        xy: np.ndarray | None = None) -> None:
        uv = np.asarray(uv, float)
        if xy is None:
            xy = self.camera.unproject(uv[None])[0, :2]
        self.points[point_id].obs[kf_id] = Observation(uv, int(level), np.asarray(xy, float))
        self.keyframes[kf_id].points.add(point_id)

    def remove_observation(self, point_id: int, kf_id: int) -> None:
        self.points[point_id].obs.pop(kf_id, None)
        self.keyframes[kf_id].points.discard(point_id)

    def remove_point(self, point_id: int) -> None:
        p = self.points.pop(point_id)
        for kf_id in p.obs:
            self.keyframes[kf_id].points.discard(point_id)

    # ------------------------------------------------------------------ queries
    def scene_depth(self, kf_id: int) -> tuple[float, float]:
        """Median and spread (MAD-based sigma) of the depths of the points `kf_id` sees."""
        kf = self.keyframes[kf_id]
        ids = list(kf.points)
        if not ids:
            return 1.0, 0.5
        X = np.array([self.points[i].xyz for i in ids])
        T = kf.T_cam_from_map
        z = X @ T[2, :3] + T[2, 3]
        z = z[z > 0]
        if len(z) == 0:
            return 1.0, 0.5
        med = float(np.median(z))
        return med, float(1.4826 * np.median(np.abs(z - med)))

    def nearest_keyframes(self, T_map_from_cam: np.ndarray, n: int, exclude: tuple[int, ...] = ()) -> list[int]:
        """Ids of the n keyframes whose camera centres are closest to this pose
        (view direction breaks ties: far-apart viewing directions share few points)."""
        c = np.asarray(T_map_from_cam)[:3, 3]
        z = np.asarray(T_map_from_cam)[:3, 2]
        scored = []
        for kf in self.keyframes.values():
            if kf.id in exclude:
                continue
            d = float(np.linalg.norm(kf.centre - c))
            angle = float(np.arccos(np.clip(kf.T_map_from_cam[:3, 2] @ z, -1.0, 1.0)))
            scored.append((d * (1.0 + angle), kf.id))
        scored.sort()
        return [i for _, i in scored[:n]]

    def point_arrays(self, ids: list[int] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(ids, xyz (N,3), source keyframe, level, uv (N,2)) of the given points (all by default)."""
        ids = sorted(self.points) if ids is None else list(ids)
        if not ids:
            return (np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((0, 2)))
        pts = [self.points[i] for i in ids]
        return (np.array(ids, np.int64), np.array([p.xyz for p in pts]), np.array([p.source_kf for p in pts], np.int64),
                np.array([p.level for p in pts], np.int64), np.array([p.uv for p in pts]))

    def n_observations(self) -> int:
        return sum(len(p.obs) for p in self.points.values())

"""The operator's picture of the map: what the daemon sends the TUI and what the
TUI (and the Foxglove export) rebuild from it.

`MapSummarizer` (used by the API stage) folds the mapper's `MapUpdate`s into a
light copy of the map — point positions and keyframe poses in the map frame,
the world-from-map anchor — and `summary(now)` turns it into `MapView`
messages bounded three ways, so that the map view cannot load the daemon or a
slow SSH link:
- at most `max_points` points: over the bound, a fixed pseudo-random subset
  (the points with the lowest hash of their id), spread over the whole map
  and stable as the map grows, so few points enter or leave the shown set;
- at most `hz` summaries a second, and none while nothing changed (a scale
  change under `SCALE_CHANGE` does not count: the EKF refines it all the time);
- deltas: only points added, moved (bundle adjustment) or dropped since the
  previous summary; every `full_period_s` a full summary lets a client that
  joined late (or lost a delta on the PUB socket) catch up.

`MapScene` is the receiving side: it applies full summaries and the deltas
that follow them in order (a gap waits for the next full one) and gives the
points and keyframe poses in the world frame, metres.
"""

from __future__ import annotations

import math

import numpy as np

from dronehold.errors import MessageError
from dronehold.frames import WorldFromMap
from dronehold.messages import MapUpdate, MapView

SCALE_CHANGE = 0.01          # relative scale change that is worth a new summary
MAX_KEYFRAMES = 256          # newest keyframes shown (each is a 3x4 pose, 48 bytes)
_HASH = np.uint64(2654435761)   # Knuth's multiplicative hash: a stable, well-spread subset


def _xyz_bytes(rows: list[tuple[float, float, float]]) -> bytes:
    return np.asarray(rows, dtype="<f4").reshape(-1, 3).tobytes()


def _pose_from_record(v) -> np.ndarray:
    if not isinstance(v, (list, tuple)) or len(v) != 16:
        raise MessageError("map_update: T_map_from_cam needs 16 numbers")
    T = np.asarray(v, float).reshape(4, 4)
    if not np.all(np.isfinite(T)):
        raise MessageError("map_update: T_map_from_cam is not finite")
    return T


class MapSummarizer:
    def __init__(self, max_points: int = 2000, hz: float = 2.0, full_period_s: float = 5.0) -> None:
        self.max_points = max_points
        self.min_interval_s = 1.0 / hz if hz > 0 else math.inf
        self.full_period_s = full_period_s
        self.map_id: int | None = None          # None until the first map arrives
        self.points: dict[int, tuple[float, float, float]] = {}
        self.keyframes: dict[int, np.ndarray] = {}     # id -> 4x4 T_map_from_cam
        self.world_from_map: list[float] = []
        self.scale = 1.0
        self._sent: dict[int, tuple[float, float, float]] = {}   # what the clients hold
        self._sent_scale = 1.0
        self._number = 0
        self._dirty = False
        self._new_map = False
        self._last_t = -math.inf
        self._last_full_t = -math.inf
        self.summaries = 0

    # ------------------------------------------------------------------ inputs
    def apply(self, mu: MapUpdate) -> None:
        n = len(mu.point_ids)
        if len(mu.point_xyz) != 3 * n:
            raise MessageError("map_update: point_xyz is not 3 numbers per point id")
        kfs = [(int(rec["id"]), _pose_from_record(rec.get("T_map_from_cam")))
               for rec in mu.keyframes if isinstance(rec, dict) and "id" in rec]
        poses = [(int(rec["id"]), _pose_from_record(rec.get("T_map_from_cam")))
                 for rec in mu.keyframe_poses if isinstance(rec, dict) and "id" in rec]
        if mu.reset or mu.map_id != self.map_id:
            self.points, self.keyframes = {}, {}
            self.map_id = mu.map_id
            self._new_map = True
        xyz = mu.point_xyz
        for i, pid in enumerate(mu.point_ids):
            self.points[int(pid)] = (float(xyz[3 * i]), float(xyz[3 * i + 1]), float(xyz[3 * i + 2]))
        for pid in mu.removed_point_ids:
            self.points.pop(int(pid), None)
        for kid, T in kfs + poses:
            self.keyframes[kid] = T
        if mu.world_from_map and list(mu.world_from_map) != self.world_from_map:
            self.world_from_map = [float(v) for v in mu.world_from_map]
        self._dirty = True

    def set_scale(self, scale: float) -> None:
        if math.isfinite(scale) and scale > 0:
            self.scale = scale
            if abs(scale / self._sent_scale - 1.0) > SCALE_CHANGE:
                self._dirty = True

    # ------------------------------------------------------------------ output
    def shown_ids(self) -> list[int]:
        """The points the clients get: all of them, or the bounded stable subset."""
        if len(self.points) <= self.max_points:
            return list(self.points)
        ids = np.fromiter(self.points, dtype=np.int64, count=len(self.points))
        rank = (ids.astype(np.uint64) * _HASH) & np.uint64(0xFFFFFFFF)
        keep = np.argpartition(rank, self.max_points - 1)[: self.max_points] if self.max_points else []
        return ids[keep].tolist()

    def summary(self, now: float) -> MapView | None:
        """The next MapView if one is due at `now`, else None."""
        if self.map_id is None or math.isinf(self.min_interval_s) or now - self._last_t < self.min_interval_s:
            return None
        full = self._new_map or now - self._last_full_t >= self.full_period_s
        if not (full or self._dirty):
            return None
        shown = {pid: self.points[pid] for pid in self.shown_ids()}
        if full:
            changed, removed = list(shown), []
        else:
            changed = [pid for pid, p in shown.items() if self._sent.get(pid) != p]
            removed = [pid for pid in self._sent if pid not in shown]
        kf_ids = sorted(self.keyframes)[-MAX_KEYFRAMES:]
        kf_poses = np.array([self.keyframes[k][:3, :4] for k in kf_ids], dtype="<f4").reshape(-1, 12)
        self._number = 1 if self._new_map else self._number + 1
        view = MapView(t=now, seq=self._number, map_id=self.map_id, number=self._number, full=full,
                       point_ids=changed, point_xyz=_xyz_bytes([shown[p] for p in changed]),
                       removed_point_ids=removed, keyframe_ids=kf_ids, keyframe_poses=kf_poses.tobytes(),
                       world_from_map=list(self.world_from_map), scale=float(self.scale),
                       points_total=len(self.points))
        self._sent, self._sent_scale = shown, self.scale
        self._dirty = self._new_map = False
        self._last_t = now
        if full:
            self._last_full_t = now
        self.summaries += 1
        return view


class MapScene:
    """What a client holds of the map, rebuilt from MapView messages."""

    def __init__(self) -> None:
        self.map_id: int | None = None
        self.number = 0
        self.in_sync = False             # False: a delta was missed; waiting for a full summary
        self.points_total = 0
        self._points: dict[int, tuple[float, float, float]] = {}
        self._kf_poses = np.zeros((0, 3, 4))
        self._anchor: WorldFromMap | None = None
        self.scale = 1.0
        self.version = 0                 # bumps on every applied summary (drawing caches key on it)
        self._cache_key = -1
        self._world = np.zeros((0, 3))

    def apply(self, view: MapView) -> bool:
        """Fold one summary in; False when it was skipped (a delta after a gap, or malformed)."""
        n = len(view.point_ids)
        if len(view.point_xyz) != 12 * n or len(view.keyframe_poses) != 48 * len(view.keyframe_ids):
            return False
        if not view.full and not (self.in_sync and view.map_id == self.map_id and view.number == self.number + 1):
            self.in_sync = False
            return False
        try:
            anchor = WorldFromMap.from_list(list(view.world_from_map)) if view.world_from_map else None
        except ValueError:
            return False
        xyz = np.frombuffer(view.point_xyz, dtype="<f4").reshape(-1, 3).astype(float)
        if view.full:
            self._points = {}
        for pid, p in zip(view.point_ids, xyz.tolist()):
            self._points[int(pid)] = tuple(p)
        for pid in view.removed_point_ids:
            self._points.pop(int(pid), None)
        self._kf_poses = np.frombuffer(view.keyframe_poses, dtype="<f4").reshape(-1, 3, 4).astype(float)
        self._anchor = anchor
        self.scale = view.scale if math.isfinite(view.scale) and view.scale > 0 else 1.0
        self.map_id, self.number, self.in_sync = view.map_id, view.number, True
        self.points_total = view.points_total
        self.version += 1
        return True

    @property
    def n_points(self) -> int:
        return len(self._points)

    def _to_world(self, p_map: np.ndarray) -> np.ndarray:
        return p_map if self._anchor is None else self._anchor.point_to_world(p_map, self.scale)

    def world_points(self) -> np.ndarray:
        """(N, 3) point positions in the world frame, metres (map units before an anchor)."""
        if self._cache_key != self.version:
            pts = np.array(list(self._points.values()), float).reshape(-1, 3)
            self._world = self._to_world(pts) if len(pts) else pts
            self._cache_key = self.version
        return self._world

    def keyframe_poses_world(self) -> list[np.ndarray]:
        """4x4 T_world_from_cam of every keyframe shown."""
        out = []
        for P in self._kf_poses:
            T = np.eye(4)
            T[:3, :4] = P
            out.append(T if self._anchor is None else self._anchor.world_from_map_pose(T, self.scale))
        return out

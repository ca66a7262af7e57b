"""The tracker's copy of the map, kept in step with the mapper by MapUpdate deltas.

The mapper owns the map; it sends the tracker `MapUpdate` messages (a full map
with reset=True, or deltas: new keyframes with their image once, new points as
parallel arrays, removed point ids, refined keyframe poses after bundle
adjustment, the world-from-map anchor). `MapReplica.apply` folds them in.

What the tracker needs per point is precomputed here, once: its source
keyframe's pyramid level image, its level-0 position there, and the map-frame
steps of one source pixel on its patch plane (`vision.patch.patch_plane_steps`),
which give the affine patch warp in any view.

Visible-set index (keeps the per-frame cost flat as the map grows): every
keyframe lists the points that project into its image. `candidates(T)` takes
the few keyframes nearest the camera (by centre distance and viewing direction)
and returns the union of their lists, so the tracker projects only those.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from dronehold.errors import MessageError
from dronehold.frames import WorldFromMap
from dronehold.geometry import invert, pose_from16
from dronehold.messages import MapUpdate
from dronehold.vision.patch import patch_plane_steps
from dronehold.vision.pyramid import Pyramid, build_pyramid

_GROW = 1024
MIN_VIEW_COS = 0.34         # cos 70 deg: keyframes looking further away are not candidates


@dataclass
class KeyframeRecord:
    id: int
    T_map_from_cam: np.ndarray        # 4x4 pose of the keyframe's camera
    pyramid: Pyramid                  # built once on arrival
    thumbnail: np.ndarray = field(default=None)  # type: ignore[assignment]  # small blurred zero-mean image (relocaliser)
    visible: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # point slots that project into this keyframe

    @property
    def centre(self) -> np.ndarray:
        return self.T_map_from_cam[:3, 3]

    @property
    def axis(self) -> np.ndarray:
        return self.T_map_from_cam[:3, 2]


class MapReplica:
    """Keyframes and points of one map (map_id), as the tracker sees them."""

    def __init__(self, camera, levels: int, fast_thresholds: tuple[int, ...], thumbnail_fn=None,
                 near_keyframes: int = 4) -> None:
        self.camera = camera
        self.levels = levels
        self.fast_thresholds = tuple(fast_thresholds)
        self.thumbnail_fn = thumbnail_fn      # image -> thumbnail (the relocaliser's), or None
        self.near_keyframes = near_keyframes  # keyframes whose visible sets make up the candidates
        self.use_index = True                 # False: every point is a candidate (for the benchmark's contrast)
        self.map_id = 0
        self.version = 0
        self.world_from_map: WorldFromMap | None = None
        self.keyframes: dict[int, KeyframeRecord] = {}
        self._clear_points()

    # -------------------------------------------------------------- point storage (slots)
    def _clear_points(self) -> None:
        self.n_slots = 0
        cap = _GROW
        self.point_id = np.zeros(cap, np.int64)
        self.xyz = np.zeros((cap, 3))
        self.source_kf = np.zeros(cap, np.int64)
        self.level = np.zeros(cap, np.int64)
        self.uv = np.zeros((cap, 2))
        self.dX_du = np.zeros((cap, 3))
        self.dX_dv = np.zeros((cap, 3))
        self.alive = np.zeros(cap, bool)
        self.slot_of: dict[int, int] = {}
        # bumps whenever point slots change meaning (tracker caches key on it): a whole map
        # sent again for the same map id is such a change too
        self.generation = getattr(self, "generation", -1) + 1
        self._cand_key: tuple | None = None
        self._cand: np.ndarray = np.zeros(0, np.int64)

    def _reserve(self, extra: int) -> None:
        need = self.n_slots + extra
        cap = len(self.point_id)
        if need <= cap:
            return
        new = max(need, cap * 2)
        for name in ("point_id", "xyz", "source_kf", "level", "uv", "dX_du", "dX_dv", "alive"):
            old = getattr(self, name)
            arr = np.zeros((new,) + old.shape[1:], old.dtype)
            arr[:cap] = old
            setattr(self, name, arr)

    @property
    def n_points(self) -> int:
        return len(self.slot_of)

    # ---------------------------------------------------------------------- apply
    def apply(self, update: MapUpdate) -> None:
        """Fold one MapUpdate in; MessageError (and no change) when it is malformed."""
        if not isinstance(update, MapUpdate):
            raise MessageError(f"expected a map_update, got {type(update).__name__}")
        n = len(update.point_ids)
        if not (len(update.point_keyframe) == n and len(update.point_level) == n
                and len(update.point_xyz) == 3 * n and len(update.point_uv) == 2 * n):
            raise MessageError("map_update: point arrays are not parallel (ids, 3*xyz, keyframe, level, 2*uv)")
        if update.world_from_map and len(update.world_from_map) != 8:
            raise MessageError("map_update: world_from_map needs 8 numbers [s, qx, qy, qz, qw, tx, ty, tz]")
        if not update.reset and update.map_id != self.map_id and self.keyframes:
            raise MessageError(f"map_update: delta for map {update.map_id} but the replica holds map {self.map_id}")
        # validate everything before changing anything
        new_kfs = []
        for rec in update.keyframes:
            try:
                kid, w, h, img = int(rec["id"]), int(rec["width"]), int(rec["height"]), rec["image"]
            except (KeyError, TypeError, ValueError):
                raise MessageError("map_update: a keyframe record needs id, T_map_from_cam, width, height, image") from None
            T = pose_from16(rec.get("T_map_from_cam"), f"map_update: keyframe {kid} T_map_from_cam")
            if not isinstance(img, (bytes, bytearray)) or w <= 0 or h <= 0 or len(img) != w * h:
                raise MessageError(f"map_update: keyframe {kid} image is not {w}x{h} gray bytes")
            new_kfs.append((kid, T, np.frombuffer(bytes(img), np.uint8).reshape(h, w)))
        poses = []
        for rec in update.keyframe_poses:
            if not isinstance(rec, dict) or "id" not in rec:
                raise MessageError("map_update: keyframe_poses entries need id and T_map_from_cam")
            poses.append((int(rec["id"]), pose_from16(rec.get("T_map_from_cam"), f"map_update: keyframe {rec['id']} pose")))
        xyz = np.asarray(update.point_xyz, float).reshape(-1, 3)
        uv = np.asarray(update.point_uv, float).reshape(-1, 2)
        lv = np.asarray(update.point_level, np.int64)
        if n and (not np.all(np.isfinite(xyz)) or not np.all(np.isfinite(uv))):
            raise MessageError("map_update: point coordinates must be finite")
        if n and (lv.min() < 0 or lv.max() >= self.levels):
            raise MessageError(f"map_update: point levels must be within 0..{self.levels - 1}")
        known = set(self.keyframes) if not update.reset else set()
        known |= {k for k, _, _ in new_kfs}
        missing = set(int(k) for k in update.point_keyframe) - known
        if missing:
            raise MessageError(f"map_update: points refer to unknown keyframes {sorted(missing)[:5]}")
        missing = set(k for k, _ in poses) - known
        if missing:
            raise MessageError(f"map_update: keyframe_poses for unknown keyframes {sorted(missing)[:5]}")

        if update.reset:
            self.keyframes = {}
            self._clear_points()
        self.map_id = update.map_id
        self.version = update.version
        if update.world_from_map:
            self.world_from_map = WorldFromMap.from_list(list(update.world_from_map))
        elif update.reset:
            self.world_from_map = None
        for kid, T, img in new_kfs:
            pyr = build_pyramid(img, self.levels, self.fast_thresholds)
            thumb = self.thumbnail_fn(img) if self.thumbnail_fn else None
            self.keyframes[kid] = KeyframeRecord(kid, T, pyr, thumb)
        moved = set()
        for kid, T in poses:
            self.keyframes[kid].T_map_from_cam = T
            moved.add(kid)
        for pid in update.removed_point_ids:
            slot = self.slot_of.pop(int(pid), None)
            if slot is not None:
                self.alive[slot] = False
        if n:
            self._add_points(np.asarray(update.point_ids, np.int64), xyz, np.asarray(update.point_keyframe, np.int64), lv, uv)
        if moved:
            # patch planes of points sourced in moved keyframes change with the pose
            slots = np.flatnonzero(self.alive[:self.n_slots] & np.isin(self.source_kf[:self.n_slots], list(moved)))
            self._plane_steps(slots)
        if new_kfs or moved or n or update.removed_point_ids or update.reset:
            self._rebuild_visible([k for k, _, _ in new_kfs] + list(moved), new_points=n > 0)
        self._compact_if_sparse()
        self._cand_key = None

    def _add_points(self, ids, xyz, kf, lv, uv) -> None:
        # a point id sent again replaces the old one
        for pid in ids:
            old = self.slot_of.pop(int(pid), None)
            if old is not None:
                self.alive[old] = False
        self._reserve(len(ids))
        s0, s1 = self.n_slots, self.n_slots + len(ids)
        self.point_id[s0:s1] = ids
        self.xyz[s0:s1] = xyz
        self.source_kf[s0:s1] = kf
        self.level[s0:s1] = lv
        self.uv[s0:s1] = uv
        self.alive[s0:s1] = True
        for i, pid in enumerate(ids):
            self.slot_of[int(pid)] = s0 + i
        self.n_slots = s1
        self._plane_steps(np.arange(s0, s1))
        self._new_slots = np.arange(s0, s1)

    def _plane_steps(self, slots: np.ndarray) -> None:
        for kid in np.unique(self.source_kf[slots]):
            sel = slots[self.source_kf[slots] == kid]
            du, dv = patch_plane_steps(self.camera, self.uv[sel], self.keyframes[int(kid)].T_map_from_cam, self.xyz[sel])
            self.dX_du[sel], self.dX_dv[sel] = du, dv

    def _visible_in(self, kf: KeyframeRecord, slots: np.ndarray) -> np.ndarray:
        if len(slots) == 0:
            return slots
        T = invert(kf.T_map_from_cam)
        Xc = self.xyz[slots] @ T[:3, :3].T + T[:3, 3]
        ok = Xc[:, 2] > 1e-6
        uv = self.camera.project(Xc)
        ok &= self.camera.in_image(np.nan_to_num(uv, nan=-1.0), 0.0)
        return slots[ok | (self.source_kf[slots] == kf.id)]

    def _rebuild_visible(self, changed_kfs: list[int], new_points: bool) -> None:
        live = np.flatnonzero(self.alive[:self.n_slots])
        new = getattr(self, "_new_slots", np.zeros(0, np.int64)) if new_points else np.zeros(0, np.int64)
        changed = set(changed_kfs)
        for kf in self.keyframes.values():
            if kf.id in changed:
                kf.visible = self._visible_in(kf, live)
            else:
                vis = kf.visible[self.alive[kf.visible]] if len(kf.visible) else kf.visible
                add = self._visible_in(kf, new[self.alive[new]]) if len(new) else new
                kf.visible = np.concatenate([vis, add]) if len(add) else vis
        self._new_slots = np.zeros(0, np.int64)

    def _compact_if_sparse(self) -> None:
        dead = self.n_slots - len(self.slot_of)
        if dead < 4096 or dead < self.n_slots // 2:
            return
        keep = np.flatnonzero(self.alive[:self.n_slots])
        remap = -np.ones(self.n_slots, np.int64)
        remap[keep] = np.arange(len(keep))
        for name in ("point_id", "xyz", "source_kf", "level", "uv", "dX_du", "dX_dv", "alive"):
            arr = getattr(self, name)
            arr[:len(keep)] = arr[keep]
        self.alive[len(keep):] = False
        self.n_slots = len(keep)
        self.slot_of = {int(p): i for i, p in enumerate(self.point_id[:self.n_slots])}
        for kf in self.keyframes.values():
            v = remap[kf.visible]
            kf.visible = v[v >= 0]
        self.generation += 1

    # ------------------------------------------------------------------ queries
    def nearest_keyframes(self, T_map_from_cam: np.ndarray, k: int | None = None) -> list[KeyframeRecord]:
        """The k keyframes nearest the camera: centre distance, plus a penalty for
        looking another way (scaled by the map's typical keyframe spacing)."""
        if not self.keyframes:
            return []
        k = self.near_keyframes if k is None else k
        kfs = list(self.keyframes.values())
        C = np.array([kf.centre for kf in kfs])
        Z = np.array([kf.axis for kf in kfs])
        d = np.linalg.norm(C - T_map_from_cam[:3, 3], axis=1)
        depth = self.scene_depth()
        cos = Z @ T_map_from_cam[:3, 2]
        score = d + depth * (1.0 - cos)                           # angle term: 0 same direction .. 2 opposite
        # keyframes looking more than ~70 degrees away share (almost) no points with this view
        score = np.where(cos >= MIN_VIEW_COS, score, score + 1e6)
        order = np.argsort(score, kind="stable")[:k]
        return [kfs[i] for i in order if score[i] < 1e6] or [kfs[order[0]]]

    def candidates(self, T_map_from_cam: np.ndarray) -> np.ndarray:
        """Point slots worth projecting for a camera at T_map_from_cam (visible-set union)."""
        if not self.use_index:
            return np.flatnonzero(self.alive[:self.n_slots])
        near = self.nearest_keyframes(T_map_from_cam)
        key = (self.generation, self.version, tuple(kf.id for kf in near))
        if key != self._cand_key:
            parts = [kf.visible for kf in near if len(kf.visible)]
            c = np.unique(np.concatenate(parts)) if parts else np.zeros(0, np.int64)
            self._cand = c[self.alive[c]]
            self._cand_key = key
        return self._cand

    def scene_depth(self) -> float:
        """Median depth of the points in the first keyframe's view (map units; 1 when unknown)."""
        if not self.keyframes or not self.slot_of:
            return 1.0
        if getattr(self, "_depth_key", None) == (self.version, self.generation, self.n_slots):
            return self._depth
        kf = next(iter(self.keyframes.values()))
        vis = kf.visible[:2000] if len(kf.visible) else np.flatnonzero(self.alive[:self.n_slots])[:2000]
        T = invert(kf.T_map_from_cam)
        z = (self.xyz[vis] @ T[2, :3] + T[2, 3]) if len(vis) else np.ones(1)
        z = z[z > 0]
        self._depth = float(np.median(z)) if len(z) else 1.0
        self._depth_key = (self.version, self.generation, self.n_slots)
        return self._depth

    def info(self) -> dict:
        return {"map_id": self.map_id, "keyframes": len(self.keyframes), "points": self.n_points, "version": self.version}

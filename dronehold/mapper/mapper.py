"""MapMaker: the mapping logic — initialise a map, add keyframes, keep it consistent.

PTAM's MapMaker, without threads or messages: `MapperStage` (stage.py) feeds it
keyframes and turns what changed into `MapUpdate` deltas; `dronehold vo` and the
tests drive it through that stage. It owns the `Map`, uses `twoview` to
initialise, `associate` to re-find existing points in a new keyframe,
`epipolar` to add new points, and `ba` for local bundle adjustment after each
keyframe, sliced global bundle adjustment and data-association refinement
(`refine_step`) when idle. Everything it changes is
recorded in `self.delta` until the stage takes it (`take_delta`).

Keyframe rules (`[mapper]`): "user" keyframes are always accepted while the map
holds fewer than `max_keyframes`; "auto" ones also need `keyframe_min_interval_s`
since the last keyframe and a distance to the nearest keyframe of at least
`keyframe_distance_ratio` x that keyframe's median scene depth
(`keyframe_wanted`; the tracker applies the same rule before sending, so the
mapper's check has a margin and only drops clear duplicates).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from dronehold.camera import Camera
from dronehold.config import Settings
from dronehold.errors import DroneholdError
from dronehold.geometry import invert
from dronehold.mapper.associate import AssociationParams, Found, find_points
from dronehold.vision.ba import BAProblem, BAResult, BundleAdjuster
from dronehold.mapper.epipolar import EpipolarParams, depth_range, search_new_points
from dronehold.mapper.map import Map, MapKeyframe
from dronehold.vision.twoview import TwoViewParams, initialise_two_view
from dronehold.vision.pyramid import shi_tomasi_scores

# a point needs this many observations to stay in the map
MIN_OBSERVATIONS = 2
# a point missed this often (and found less than half as often) is dropped
MAX_MISSES = 3
# an "auto" keyframe is refused when closer than this fraction of the distance rule
AUTO_DISTANCE_MARGIN = 0.8
# idle refinement: keyframes whose points are searched in a keyframe, and the number
# of new observations that is worth another global BA
REFINE_NEIGHBOURS = 3
REFINE_MIN_NEW = 20
# idle refinement searches at most this many points per call (one stage tick):
# ~0.1 ms each, so a tick stays ~30 ms
REFINE_MAX_POINTS = 300
# the global BA's problem is gathered over ticks, this many points per tick
# (~12 observations each at 40-60 keyframes: ~8 ms)
GLOBAL_SETUP_POINTS = 1000
# bundle adjustment stops when an accepted step lowers the robust cost by less than
# this fraction: on the room maps the cost is flat to 1e-3 after ~7 iterations and
# further iterations only slide weakly constrained points along their rays
BA_REL_TOL = 1e-3


@dataclass
class Delta:
    """What changed in the map since the last `take_delta`."""
    reset: bool = False
    new_keyframes: list[int] = field(default_factory=list)
    moved_keyframes: set[int] = field(default_factory=set)
    changed_points: set[int] = field(default_factory=set)
    removed_points: set[int] = field(default_factory=set)

    def empty(self) -> bool:
        return not (self.reset or self.new_keyframes or self.moved_keyframes or self.changed_points or self.removed_points)


@dataclass
class InitReport:
    n_points: int
    n_klt_points: int
    n_epipolar_points: int
    n_matches: int
    n_inliers: int
    median_parallax_deg: float
    ba: BAResult


@dataclass
class KeyframeReport:
    kf_id: int
    n_found: int            # existing points re-found in it
    n_new: int              # new points by epipolar search
    n_culled: int
    ba: BAResult | None
    timings_ms: dict = field(default_factory=dict)    # pyramid, refind, epipolar, local_ba, cull


class _Stopwatch:
    """Per-step CPU-time figures for reports (not stage time: the stage's clock is `now`).
    Process CPU time, not wall time: other flights share this machine's cores."""

    def __init__(self) -> None:
        self.t = time.process_time()
        self.laps: dict[str, float] = {}

    def lap(self, name: str) -> None:
        now = time.process_time()
        self.laps[name] = round((now - self.t) * 1e3, 1)
        self.t = now


def spread_corners(kf: MapKeyframe, max_corners: int, cell_px: int = 8) -> np.ndarray:
    """Level-0 FAST corners of a keyframe, the strongest (Shi-Tomasi) per grid cell,
    so the initial points cover the image instead of clustering on one poster."""
    lv = kf.pyramid.levels[0]
    c = lv.corners
    if len(c) == 0:
        return np.zeros((0, 2))
    scores = shi_tomasi_scores(lv.image, c)
    cell = (c[:, 1] // cell_px) * (lv.image.shape[1] // cell_px + 1) + c[:, 0] // cell_px
    order = np.lexsort((-scores, cell))
    first = np.r_[True, cell[order][1:] != cell[order][:-1]]
    best = order[first]
    best = best[np.argsort(-scores[best])][:max_corners]
    return c[best].astype(float)


class MapMaker:
    def __init__(self, camera: Camera, settings: Settings) -> None:
        self.camera = camera
        self.settings = settings
        self.ms = settings.mapper
        self.map: Map | None = None
        self.map_id = 0
        self.delta = Delta()
        self.twoview_params = TwoViewParams()
        self.epipolar_params = EpipolarParams(max_ssd_per_pixel=settings.tracker.max_ssd_per_pixel)
        self.assoc_params = AssociationParams(max_ssd_per_pixel=settings.tracker.max_ssd_per_pixel)
        # idle refinement searches views further from the patch source: stricter, tighter
        self.refine_params = AssociationParams(radius_px=2.0, max_ssd_per_pixel=0.5 * settings.tracker.max_ssd_per_pixel)
        self._global: tuple[BundleAdjuster, list[int], list[int]] | None = None
        self._global_setup = None   # generator building the next global BA, one step per call
        self.global_dirty = False   # keyframes were added since the last completed global BA
        self.last_global_slice_units = 0   # work units of the last global-BA slice (figures, tests)
        self.last_keyframe_t: float | None = None   # capture time of the last keyframe added here
        self._refine_tried: dict[int, set[int]] = {}  # keyframe id -> points already searched in it when idle
        self._refine_cursor = -1                        # index (in id order) of the keyframe refined last
        self._refine_more = False                       # that keyframe has candidates left for the next call
        self._refine_found = 0                          # observations added since the last global BA was asked for

    # ------------------------------------------------------------------ helpers
    def _new_map(self) -> Map:
        self.map_id += 1
        ts = self.settings.tracker
        return Map(self.camera, self.map_id, ts.levels, tuple(ts.fast_thresholds))

    @property
    def initialised(self) -> bool:
        return self.map is not None

    def reset(self) -> None:
        self._refine_tried = {}
        self._refine_more = False
        self._refine_found = 0
        self.map = None
        self._global = None
        self._global_setup = None
        self.last_keyframe_t = None
        self.delta = Delta()

    def take_delta(self) -> Delta:
        d, self.delta = self.delta, Delta()
        return d

    # ------------------------------------------------------------------ initialisation
    def initialise(self, img1: np.ndarray, img2: np.ndarray, t1: float = 0.0, t2: float = 0.0,
                   frame1: int = 0, frame2: int = 0, baseline_m: float | None = None,
                   R21_prior: np.ndarray | None = None) -> InitReport:
        """A new map from two views (raises twoview.InitError with the reason). The distance
        between the two cameras is `baseline_m` when known (the stage measures it with the
        EKF), else the assumed `[mapper] init_baseline_m`: it fixes the map's scale.
        `R21_prior`: the cameras' relative rotation by the EKF's attitude (see twoview)."""
        if baseline_m is None or not np.isfinite(baseline_m) or baseline_m <= 0:
            baseline_m = self.ms.init_baseline_m
        m = self._new_map()
        kf1 = m.add_keyframe(img1, np.eye(4), t1, frame1)
        corners = spread_corners(kf1, self.twoview_params.max_corners)
        res = initialise_two_view(self.camera, img1, img2, baseline_m, self.twoview_params, corners1=corners,
                                  R21_prior=R21_prior)
        kf2 = m.add_keyframe(img2, invert(res.T_cam2_from_cam1), t2, frame2)
        xy1 = self.camera.unproject(res.uv1)[:, :2]
        xy2 = self.camera.unproject(res.uv2)[:, :2]
        for k in range(len(res.points_xyz)):
            pt = m.add_point(res.points_xyz[k], kf1.id, 0, res.uv1[k])
            m.add_observation(pt.id, kf1.id, res.uv1[k], 0, xy1[k])
            m.add_observation(pt.id, kf2.id, res.uv2[k], 0, xy2[k])
        # points on every pyramid level (the tracker's coarse stage needs them)
        d_med, spread = m.scene_depth(kf2.id)
        existing = np.array([m.points[i].obs[kf2.id].uv for i in kf2.points])
        new = search_new_points(self.camera, kf2, kf1, *depth_range(d_med, spread), existing, self.epipolar_params,
                                np.zeros(len(existing), np.int64))
        self._add_new_points(m, kf2, kf1, new)
        self.map = m
        ba = self._run_ba(free_kfs=[kf2.id], fixed_extra=[kf1.id])
        # the assumed baseline fixes the scale: BA may have let it drift
        c2 = m.keyframes[kf2.id].centre
        s = baseline_m / max(float(np.linalg.norm(c2)), 1e-12)
        m.keyframes[kf2.id].T_map_from_cam[:3, 3] *= s
        for pt in m.points.values():
            pt.xyz *= s
        self._cull(list(m.points))
        self._global = None
        self._global_setup = None
        self.global_dirty = True
        self.last_keyframe_t = t2
        self.delta = Delta(reset=True)
        return InitReport(len(m.points), len(res.points_xyz), len(new), res.n_matches, res.n_inliers,
                          res.median_parallax_deg, ba)

    # ------------------------------------------------------------------ keyframes
    def keyframe_wanted(self, T_map_from_cam: np.ndarray, t: float, reason: str = "auto") -> tuple[bool, str]:
        """Whether a keyframe at this pose and time should be added, and why not."""
        m = self.map
        if m is None:
            return False, "no map yet"
        if len(m.keyframes) >= self.ms.max_keyframes:
            return False, f"the map already has max_keyframes = {self.ms.max_keyframes} keyframes"
        if reason != "auto":
            return True, ""
        # the time of this session's last keyframe (a loaded map's times are another clock's)
        last_t = self.last_keyframe_t
        if last_t is not None and 0.0 <= t - last_t < self.ms.keyframe_min_interval_s:
            return False, "too soon after the last keyframe"
        nearest = m.nearest_keyframes(T_map_from_cam, 1)
        kf = m.keyframes[nearest[0]]
        depth, _ = m.scene_depth(kf.id)
        dist = float(np.linalg.norm(kf.centre - np.asarray(T_map_from_cam)[:3, 3]))
        # the tracker applies the same rule with its replica's depth estimate; the mapper
        # only refuses clear duplicates, so a margin keeps the two from disagreeing
        if dist < AUTO_DISTANCE_MARGIN * self.ms.keyframe_distance_ratio * depth:
            return False, "too close to an existing keyframe"
        return True, ""

    def add_keyframe(self, image: np.ndarray, T_map_from_cam: np.ndarray, t: float = 0.0,
                     frame_number: int = 0, run_local_ba: bool = True) -> KeyframeReport:
        m = self.map
        if m is None:
            raise DroneholdError("cannot add a keyframe before the map is initialised")
        T = np.asarray(T_map_from_cam, float)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise DroneholdError("a keyframe pose must be a finite 4x4 matrix")
        self.abort_global_ba()
        self.last_keyframe_t = t
        clock = _Stopwatch()
        neighbours = m.nearest_keyframes(T, max(self.ms.local_ba_keyframes, 5))
        kf = m.add_keyframe(image, T, t, frame_number)
        clock.lap("pyramid")
        # re-find the points the neighbouring keyframes see
        candidates = sorted(set().union(*(m.keyframes[i].points for i in neighbours)))
        found = find_points(self.camera, m, kf, candidates, self.assoc_params)
        self._add_found(kf, found)
        for pid in found.point_ids:
            m.points[int(pid)].n_found += 1
        for pid in found.missed_ids:
            m.points[int(pid)].n_missed += 1
        clock.lap("refind")
        # new points along epipolar segments in the nearest keyframe
        n_new = 0
        if neighbours:
            ref = m.keyframes[neighbours[0]]
            d_med, spread = m.scene_depth(kf.id) if kf.points else m.scene_depth(ref.id)
            seen = sorted(kf.points)
            existing = np.array([m.points[i].obs[kf.id].uv for i in seen]).reshape(-1, 2)
            levels = np.array([m.points[i].level for i in seen], np.int64)
            new = search_new_points(self.camera, kf, ref, *depth_range(d_med, spread), existing, self.epipolar_params, levels)
            n_new = self._add_new_points(m, kf, ref, new)
        clock.lap("epipolar")
        self.delta.new_keyframes.append(kf.id)
        ba = None
        n_before = len(m.points)
        if run_local_ba:
            free = [kf.id] + neighbours[: self.ms.local_ba_keyframes - 1]
            ba = self._run_ba(free_kfs=free)
        clock.lap("local_ba")
        touched = set(kf.points).union(*(m.keyframes[i].points for i in neighbours))
        self._cull(sorted(touched))
        clock.lap("cull")
        self.global_dirty = True
        return KeyframeReport(kf.id, len(found.point_ids), n_new, n_before - len(m.points), ba, clock.laps)

    def _add_found(self, kf: MapKeyframe, found: Found) -> None:
        """The re-found points as observations in kf."""
        xy = self.camera.unproject(found.uv)[:, :2] if len(found.uv) else np.zeros((0, 2))
        for pid, uv, lv, xy_k in zip(found.point_ids, found.uv, found.level, xy):
            self.map.add_observation(int(pid), kf.id, uv, int(lv), xy_k)

    def _add_new_points(self, m: Map, kf_src: MapKeyframe, kf_other: MapKeyframe, new) -> int:
        if len(new) == 0:
            return 0
        xy_src = self.camera.unproject(new.uv_new)[:, :2]
        xy_other = self.camera.unproject(new.uv_ref)[:, :2]
        for k in range(len(new)):
            pt = m.add_point(new.xyz[k], kf_src.id, int(new.level[k]), new.uv_new[k])
            m.add_observation(pt.id, kf_src.id, new.uv_new[k], int(new.level[k]), xy_src[k])
            m.add_observation(pt.id, kf_other.id, new.uv_ref[k], int(new.level[k]), xy_other[k])
            self.delta.changed_points.add(pt.id)
        return len(new)

    # ------------------------------------------------------------------ bundle adjustment
    def _problem(self, free_kfs: list[int], point_ids: list[int] | None = None,
                 fixed_extra: list[int] = ()) -> tuple[BAProblem, list[int], list[int]]:
        gen = self._problem_steps(free_kfs, point_ids, fixed_extra)
        while True:
            try:
                next(gen)
            except StopIteration as done:
                return done.value

    def _problem_steps(self, free_kfs: list[int], point_ids: list[int] | None = None,
                       fixed_extra: list[int] = (), chunk_points: int | None = None):
        """Generator building the BA problem of `free_kfs` (the points they see, or
        `point_ids`); yields after each `chunk_points` points (the global BA's
        set-up is sliced over ticks too) and returns (problem, kf_ids, point_ids)."""
        m = self.map
        assert m is not None
        free = set(free_kfs)
        if point_ids is None:
            point_ids = sorted(set().union(*(m.keyframes[i].points for i in free)))
        point_ids = list(point_ids)
        step = chunk_points or max(1, len(point_ids))
        counts, obs_kf, xy, level, xyz = [], [], [], [], []
        for k0 in range(0, len(point_ids), step):
            # observations flattened point by point (one pass over the dicts, no per-observation appends)
            pts = [m.points[p] for p in point_ids[k0:k0 + step]]
            c = np.fromiter((len(q.obs) for q in pts), np.int64, count=len(pts))
            total = int(c.sum())
            obs = [ob for q in pts for ob in q.obs.values()]
            counts.append(c)
            obs_kf.append(np.fromiter((k for q in pts for k in q.obs), np.int64, count=total))
            xy.append(np.concatenate([ob.xy for ob in obs]).reshape(-1, 2) if obs else np.zeros((0, 2)))
            level.append(np.fromiter((ob.level for ob in obs), np.int64, count=total))
            xyz.append(np.array([q.xyz for q in pts]).reshape(-1, 3))
            if k0 + step < len(point_ids):
                yield
        cat = (lambda parts, empty: np.concatenate(parts) if parts else empty)
        counts_a, obs_kf_a = cat(counts, np.zeros(0, np.int64)), cat(obs_kf, np.zeros(0, np.int64))
        kf_ids = sorted(free.union(np.unique(obs_kf_a).tolist()).union(fixed_extra))
        # the first keyframe never moves: it is the gauge, and the world anchor is defined by it
        first = min(m.keyframes)
        fixed = np.array([k not in free or k in fixed_extra or k == first for k in kf_ids], bool)
        if not fixed.any():
            fixed[0] = True
        kf_index = np.full(max(kf_ids) + 1, -1, np.int64)
        kf_index[kf_ids] = np.arange(len(kf_ids))
        prob = BAProblem(np.array([m.keyframes[k].T_cam_from_map for k in kf_ids]), cat(xyz, np.zeros((0, 3))),
                         kf_index[obs_kf_a], np.repeat(np.arange(len(point_ids), dtype=np.int64), counts_a),
                         cat(xy, np.zeros((0, 2))), fixed, focal_px=self.camera.fx,
                         obs_scale=2.0 ** cat(level, np.zeros(0, np.int64)))
        return prob, kf_ids, point_ids

    def _apply(self, ba: BundleAdjuster, kf_ids: list[int], point_ids: list[int]) -> None:
        m = self.map
        assert m is not None
        for i, k in enumerate(kf_ids):
            if not ba.fixed[i] and k in m.keyframes:
                m.keyframes[k].T_map_from_cam = invert(ba.T[i])
                self.delta.moved_keyframes.add(k)
        for j, pid in enumerate(point_ids):
            if pid in m.points:
                m.points[pid].xyz = ba.X[j].copy()
                self.delta.changed_points.add(pid)
        # drop the observations the robust cost rejected
        for k in np.flatnonzero(ba.result.outliers):
            pid, kid = point_ids[ba.pt[k]], kf_ids[ba.cam[k]]
            if pid in m.points:
                if m.points[pid].source_kf == kid:
                    self._remove_point(pid)
                else:
                    m.remove_observation(pid, kid)

    def _run_ba(self, free_kfs: list[int], fixed_extra: list[int] = ()) -> BAResult:
        prob, kf_ids, point_ids = self._problem(free_kfs, fixed_extra=list(fixed_extra))
        ba = BundleAdjuster(prob, self.ms.ba_iterations, rel_tol=BA_REL_TOL)
        res = ba.run()
        self._apply(ba, kf_ids, point_ids)
        return res

    def start_global_ba(self) -> None:
        """Starts a global BA (every keyframe but the first free, every point); its
        set-up runs in the following `global_ba_step` calls: `GLOBAL_SETUP_POINTS`
        points of the problem per call, then the adjuster's set-up."""
        m = self.map
        if m is None or len(m.keyframes) < 3:
            return
        self._global = None
        self._global_setup = self._global_setup_steps()

    def _global_setup_steps(self):
        m = self.map
        assert m is not None
        ids = sorted(m.keyframes)
        prob, kf_ids, point_ids = yield from self._problem_steps(ids[1:], sorted(m.points), [ids[0]], GLOBAL_SETUP_POINTS)
        yield
        return (BundleAdjuster(prob, self.ms.ba_iterations, rel_tol=BA_REL_TOL, slice_units=self.ms.ba_slice_units),
                kf_ids, point_ids)

    def global_ba_step(self) -> bool:
        """One bounded step of the running global BA: a part of its set-up, or one
        slice (`BundleAdjuster.work_slice`: at most `[mapper] ba_slice_units` work
        units); the call after the last slice applies the result and culls (a step
        of its own, so that it does not add to a slice). Returns True while it is
        still running."""
        if self._global_setup is not None:
            try:
                next(self._global_setup)
            except StopIteration as done:
                self._global, self._global_setup = done.value, None
            self.last_global_slice_units = 0
            return True
        if self._global is None:
            return False
        ba, kf_ids, point_ids = self._global
        if not ba.done:
            ba.work_slice()
            self.last_global_slice_units = ba.last_slice_units
            return True
        self.last_global_slice_units = 0
        self._apply(ba, kf_ids, point_ids)
        self._cull(point_ids)
        self._global = None
        self.global_dirty = False
        return False

    def refine_step(self) -> int:
        """Idle data association (PTAM's "refine"): re-find, in one keyframe (round
        robin), the points its nearest keyframes see and it does not, each
        (keyframe, point) pair tried once, at most `REFINE_MAX_POINTS` per call (a
        keyframe with more stays the current one for the next calls: one call is
        one stage tick). More observations per point make the next global BA
        stiffer. Returns the observations added."""
        m = self.map
        if m is None or len(m.keyframes) < 3:
            return 0
        ids = sorted(m.keyframes)
        if not self._refine_more:
            self._refine_cursor = (self._refine_cursor + 1) % len(ids)
        kf = m.keyframes[ids[self._refine_cursor % len(ids)]]
        tried = self._refine_tried.setdefault(kf.id, set())
        neighbours = m.nearest_keyframes(kf.T_map_from_cam, REFINE_NEIGHBOURS, exclude=(kf.id,))
        candidates = sorted(set().union(*(m.keyframes[i].points for i in neighbours)) - kf.points - tried)
        self._refine_more = len(candidates) > REFINE_MAX_POINTS
        candidates = candidates[:REFINE_MAX_POINTS]
        if not candidates:
            return 0
        tried.update(candidates)
        found = find_points(self.camera, m, kf, candidates, self.refine_params)
        self._add_found(kf, found)
        self._refine_found += len(found.point_ids)
        if self._refine_found >= REFINE_MIN_NEW:
            self.global_dirty = True
            self._refine_found = 0
        return len(found.point_ids)

    @property
    def global_ba_running(self) -> bool:
        return self._global is not None or self._global_setup is not None

    def abort_global_ba(self) -> None:
        """A new keyframe changes the problem: drop the running global BA unapplied
        (one past its last slice is applied first: the map has not changed since it
        started, so its result still holds)."""
        if self._global is not None and self._global[0].done:
            self.global_ba_step()
        self._global = None
        self._global_setup = None

    # ------------------------------------------------------------------ culling
    def _remove_point(self, pid: int) -> None:
        assert self.map is not None
        self.map.remove_point(pid)
        self.delta.changed_points.discard(pid)
        self.delta.removed_points.add(pid)

    def _cull(self, point_ids: list[int]) -> None:
        """Drops points with too few observations, without their source keyframe's,
        missed too often, or behind a keyframe that observes them (vectorised over
        all their observations: the global BA culls every point of the map)."""
        m = self.map
        assert m is not None
        pts = [pt for pt in (m.points.get(pid) for pid in point_ids) if pt is not None]
        if not pts:
            return
        n_obs = np.array([len(pt.obs) for pt in pts])
        bad = n_obs < MIN_OBSERVATIONS
        bad |= np.array([pt.source_kf not in pt.obs for pt in pts])
        n_missed = np.array([pt.n_missed for pt in pts])
        bad |= (n_missed >= MAX_MISSES) & (np.array([pt.n_found for pt in pts]) < 0.5 * n_missed)
        # depth of every point in every keyframe that observes it
        kf_ids = np.fromiter((k for pt in pts for k in pt.obs), np.int64, count=int(n_obs.sum()))
        row_of = {k: i for i, k in enumerate(m.keyframes)}
        depth_rows = np.array([kf.T_cam_from_map[2] for kf in m.keyframes.values()])   # z of a map point in each camera
        rows = depth_rows[np.array([row_of[k] for k in kf_ids.tolist()], np.int64)]
        X = np.array([pt.xyz for pt in pts])
        owner = np.repeat(np.arange(len(pts)), n_obs)
        z = np.sum(rows[:, :3] * X[owner], axis=1) + rows[:, 3]
        bad |= np.bincount(owner, z <= 0, minlength=len(pts)) > 0
        for k in np.flatnonzero(bad):
            self._remove_point(pts[k].id)

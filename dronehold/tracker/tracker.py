"""Per-frame PTAM-style tracking: the camera pose of one image against the map replica.

For every frame (`Tracker.track`):

1. Build the 4-level pyramid with FAST corners (`vision.pyramid`).
2. Take the prior pose (the EKF's, passed in by the stage) or, without one, a
   constant-velocity extrapolation of the tracker's own last two poses.
3. Coarse stage: project the candidate points (the replica's visible set),
   search up to `coarse_points` of them found at the coarsest levels within
   `coarse_radius_px`, and update the pose from those matches. As in PTAM it
   is skipped when the prior is our own recent pose and the predicted image
   motion is under COARSE_MOTION_PX (a holding drone, most frames).
4. Fine stage: re-project with the updated pose, search up to `fine_points`
   over all levels within `fine_radius_px` (half of it after a coarse stage),
   and compute the final pose and its covariance (`tracker.pose`).
5. Quality from found/searched: good >= quality_good, lost < quality_lost.
   After `lost_frames_before_reloc` lost frames the `Relocaliser`'s keyframe
   poses are tried as priors too; with several priors each is screened by
   the coarse stage alone and only the best goes through the fine stage.

Patch search (`_search`) is vectorised per pyramid level: each point's 8x8
template is warped from its source keyframe by the local affine change
(cached while the warp barely changes), FAST corners are bucketed in a grid,
all (point, corner) pairs within the search radius are scored by zero-mean
SSD at once, the best per point is kept under `max_ssd_per_pixel`, then
refined to sub-pixel accuracy. Called by `tracker.stage.TrackerStage` and by
`tracker.bench`; talks to nothing else.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from dronehold.config import TrackerSettings
from dronehold.geometry import invert
from dronehold.tracker.pose import MIN_POINTS, optimise_pose, orthonormalised, projection_jacobian
from dronehold.tracker.relocaliser import Relocaliser
from dronehold.tracker.replica import MapReplica
from dronehold.vision.patch import PATCH_SIZE, extract_patches, refine_subpixel, warp_patches, zero_mean
from dronehold.vision.pyramid import Pyramid, build_pyramid, from_level, to_level

MIN_CORNERS = 20            # fewer FAST corners than this in the whole pyramid: nothing to track (covered lens)
WARP_REUSE_TOL = 0.05       # re-warp a cached template when its sampling matrix changed by more than this
SUBPIXEL_ITERATIONS = 5
# skip the coarse stage when the prior is our own pose moved less than this (PTAM's
# small-motion test): level-0 pixels of predicted image motion at the scene depth
COARSE_MOTION_PX = 4.0
MIN_TEMPLATE_ENERGY = 64 * 9.0   # zero-mean sum of squares: flatter templates (std < 3 grey levels) are unmatchable
TEMPLATE_BORDER = 1


@dataclass
class TrackResult:
    quality: str                          # "good" | "bad" | "lost"
    T_cam_from_map: np.ndarray | None     # None when no pose could be computed
    covariance: np.ndarray                # 6x6 of T_map_from_cam (tx ty tz rx ry rz), map frame
    n_found: int
    n_searched: int
    points_2d: np.ndarray                 # (N, 2) level-0 pixels of the inlier matches
    corners_per_level: list[int]
    timings_ms: dict = field(default_factory=dict)   # pyramid, projection, search, pose
    relocalised: bool = False

    @property
    def T_map_from_cam(self) -> np.ndarray | None:
        return None if self.T_cam_from_map is None else invert(self.T_cam_from_map)


@dataclass
class _Projection:
    slots: np.ndarray          # replica point slots
    uv0: np.ndarray            # (N, 2) predicted level-0 pixels
    level: np.ndarray          # (N,) search level
    M: np.ndarray              # (N, 2, 2) template offset -> source-level pixel sampling matrix


class Tracker:
    def __init__(self, camera, replica: MapReplica, settings: TrackerSettings | None = None, seed: int = 0) -> None:
        self.camera = camera
        self.replica = replica
        self.s = settings or TrackerSettings()
        self.levels = int(self.s.levels)
        self.cams = [camera.scaled(0.5 ** L) for L in range(self.levels)]
        self.relocaliser = Relocaliser(camera)
        if replica.thumbnail_fn is None:
            replica.thumbnail_fn = self.relocaliser.thumbnail
        self.rng = np.random.default_rng(seed)
        self.T_last: np.ndarray | None = None      # last tracked T_cam_from_map
        self.T_prev: np.ndarray | None = None      # the one before (motion model)
        self.lost_frames = 0
        self.frames = 0
        self._cache_key: tuple | None = None
        self._tpl: np.ndarray = np.zeros((0, PATCH_SIZE + 2, PATCH_SIZE + 2), np.float32)
        self._tpl_M = np.zeros((0, 2, 2), np.float32)
        self._tpl_level = np.zeros(0, np.int64)
        self._tpl_ok = np.zeros(0, bool)

    # ------------------------------------------------------------------ public
    def reset(self) -> None:
        """Forget the motion model (a new map, or the map frame changed)."""
        self.T_last = self.T_prev = None
        self.lost_frames = 0
        self._cache_key = None

    def motion_prior(self) -> np.ndarray | None:
        """Constant-velocity extrapolation of the last two tracked poses (T_cam_from_map)."""
        if self.T_last is None:
            return None
        if self.T_prev is None or self.lost_frames > 0:
            return self.T_last.copy()
        return orthonormalised((self.T_last @ invert(self.T_prev)) @ self.T_last)

    def track(self, image: np.ndarray, prior_T_cam_from_map: np.ndarray | None = None,
              pyramid: Pyramid | None = None) -> TrackResult:
        t0 = time.thread_time()
        pyr = pyramid if pyramid is not None else build_pyramid(image, self.levels, self.s.fast_thresholds)
        t_pyr = (time.thread_time() - t0) * 1e3
        self.frames += 1
        corners = pyr.corners_per_level
        empty = TrackResult("lost", None, np.eye(6) * 1e6, 0, 0, np.zeros((0, 2)), corners, {"pyramid": t_pyr})
        if self.replica.n_points == 0:
            return empty
        priors: list[np.ndarray] = []
        if prior_T_cam_from_map is not None:
            priors.append(orthonormalised(np.asarray(prior_T_cam_from_map, float)))
        mp = self.motion_prior()
        if mp is not None:
            priors.append(mp)
        reloc = self.lost_frames >= self.s.lost_frames_before_reloc
        if sum(corners) < MIN_CORNERS:
            self._lost()
            return empty
        n_own = len(priors)                   # priors before the relocaliser's
        if reloc:
            for _, T_map_from_cam, _ in self.relocaliser.candidates(pyr.levels[0].image, self.replica.keyframes):
                priors.append(invert(T_map_from_cam))
        if not priors:
            # no pose yet: start from the first keyframe's view
            kf = next(iter(self.replica.keyframes.values()))
            priors.append(invert(kf.T_map_from_cam))
        timings = {"pyramid": t_pyr, "projection": 0.0, "search": 0.0, "pose": 0.0}
        best: TrackResult | None = None
        if len(priors) > 2 or reloc:
            # several candidate poses (lost, relocalising): screen them with the cheap
            # coarse stage and run the fine stage only from the best one
            screened = [(self._coarse(pyr, T0, timings), i) for i, T0 in enumerate(priors)]
            (n_in, T_best, proj), i_best = max(screened, key=lambda s: s[0][0])
            if n_in >= MIN_POINTS * 2:
                best = self._fine(pyr, T_best, proj, True, timings)
                best.relocalised = i_best >= n_own
            else:
                best = TrackResult("lost", None, np.eye(6) * 1e6, 0, 0, np.zeros((0, 2)), corners)
        else:
            for T0 in priors:
                res = self._track_from(pyr, T0, timings, coarse=self._needs_coarse(T0))
                if best is None or res.n_found > best.n_found or (best.quality == "lost" and res.quality != "lost"):
                    best = res
                if res.quality != "lost":
                    break
        assert best is not None
        best.timings_ms = timings
        if best.quality == "lost":
            self._lost()
        else:
            self.T_prev, self.T_last = self.T_last, best.T_cam_from_map
            if self.lost_frames:
                self.T_prev = None
            self.lost_frames = 0
        return best

    def _lost(self) -> None:
        self.lost_frames += 1

    def _needs_coarse(self, T_prior: np.ndarray) -> bool:
        """The coarse stage pays off only when the prior may be far off: a prior that is
        not our own recent pose, or predicted image motion above COARSE_MOTION_PX."""
        if self.T_last is None or self.lost_frames > 0:
            return True
        D = T_prior @ invert(self.T_last)
        angle = np.arccos(np.clip((np.trace(D[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))
        shift = np.linalg.norm(D[:3, 3]) / max(self.replica.scene_depth(), 1e-6)
        return float(self.camera.fx * (angle + shift)) > COARSE_MOTION_PX

    # ------------------------------------------------------------------ stages
    def _track_from(self, pyr: Pyramid, T: np.ndarray, timings: dict, coarse: bool = True) -> TrackResult:
        coarse_done = False
        proj = None
        if coarse:
            n_in, T_c, proj_c = self._coarse(pyr, T, timings)
            if n_in >= MIN_POINTS * 2:
                T, proj, coarse_done = T_c, proj_c, True
        if proj is None or not coarse_done:
            t0 = time.thread_time()
            proj = self._project(self.replica.candidates(invert(T)), T)
            timings["projection"] += (time.thread_time() - t0) * 1e3
        return self._fine(pyr, T, proj, coarse_done, timings)

    def _coarse(self, pyr: Pyramid, T: np.ndarray, timings: dict):
        """Coarse stage from prior T: (inliers, refined T, projection with the refined T).
        Inliers 0 (and T unchanged) when there are too few coarse-level points or matches."""
        s = self.s
        t0 = time.thread_time()
        cand = self.replica.candidates(invert(T))
        proj = self._project(cand, T)
        timings["projection"] += (time.thread_time() - t0) * 1e3
        if s.coarse_points <= 0 or self.levels < 2 or len(proj.slots) == 0:
            return 0, T, proj
        coarse_level = max(1, self.levels - 2)
        idx = np.flatnonzero(proj.level >= coarse_level)
        if len(idx) < MIN_POINTS * 2:
            return 0, T, proj
        if len(idx) > s.coarse_points:
            idx = np.sort(self.rng.choice(idx, s.coarse_points, replace=False))
        t0 = time.thread_time()
        m_slots, m_uv, m_lv, _ = self._search(pyr, proj, idx, s.coarse_radius_px)
        timings["search"] += (time.thread_time() - t0) * 1e3
        if len(m_slots) < MIN_POINTS * 2:
            return 0, T, proj
        t0 = time.thread_time()
        res = optimise_pose(self.camera, T, self.replica.xyz[m_slots], m_uv, m_lv, iterations=8)
        timings["pose"] += (time.thread_time() - t0) * 1e3
        n_in = int((res.weights > 0).sum())
        if n_in < MIN_POINTS * 2:
            return 0, T, proj
        t0 = time.thread_time()
        proj = self._project(cand, res.T_cam_from_map)
        timings["projection"] += (time.thread_time() - t0) * 1e3
        return n_in, res.T_cam_from_map, proj

    def _fine(self, pyr: Pyramid, T: np.ndarray, proj: "_Projection", coarse_done: bool, timings: dict) -> TrackResult:
        """Fine stage: up to fine_points over all levels, final pose, quality."""
        s = self.s
        corners = pyr.corners_per_level
        n = len(proj.slots)
        if n < MIN_POINTS:
            return TrackResult("lost", T, np.eye(6) * 1e6, 0, n, np.zeros((0, 2)), corners)
        idx = np.arange(n)
        if n > s.fine_points:
            idx = np.sort(self.rng.choice(idx, s.fine_points, replace=False))
        radius = s.fine_radius_px * (0.5 if coarse_done else 1.0)
        t0 = time.thread_time()
        m_slots, m_uv, m_lv, _ = self._search(pyr, proj, idx, radius)
        timings["search"] += (time.thread_time() - t0) * 1e3
        searched = len(idx)
        if len(m_slots) < MIN_POINTS:
            return TrackResult("lost", T, np.eye(6) * 1e6, len(m_slots), searched, m_uv, corners)
        t0 = time.thread_time()
        res = optimise_pose(self.camera, T, self.replica.xyz[m_slots], m_uv, m_lv, iterations=10)
        timings["pose"] += (time.thread_time() - t0) * 1e3
        inl = res.weights > 0
        found = int(inl.sum())
        ratio = found / max(searched, 1)
        if found < MIN_POINTS or ratio < s.quality_lost:
            quality = "lost"
        elif ratio >= s.quality_good:
            quality = "good"
        else:
            quality = "bad"
        return TrackResult(quality, res.T_cam_from_map, res.covariance_map, found, searched, m_uv[inl], corners)

    # -------------------------------------------------------------- projection
    def _project(self, slots: np.ndarray, T_cam_from_map: np.ndarray) -> _Projection:
        """Predicted positions, search levels and template warps of the candidate points."""
        rp = self.replica
        if len(slots) == 0:
            z = np.zeros(0, np.int64)
            return _Projection(z, np.zeros((0, 2)), z, np.zeros((0, 2, 2)))
        R = T_cam_from_map[:3, :3]
        Xc = rp.xyz[slots] @ R.T + T_cam_from_map[:3, 3]
        front = Xc[:, 2] > 1e-3
        slots, Xc = slots[front], Xc[front]
        # pixels and d(pixel)/d(X_cam) in one pass; the affine patch warp is that
        # Jacobian applied to the patch plane's per-source-pixel steps (first order
        # of `vision.patch.affine_warps`)
        uv, Jp = projection_jacobian(self.camera, Xc)
        ok = self.camera.in_image(np.nan_to_num(uv, nan=-1e9), 4.0)
        slots, uv, Jp = slots[ok], uv[ok], Jp[ok]
        steps = np.stack([rp.dX_du[slots], rp.dX_dv[slots]], axis=-1)      # (N, 3, 2) map frame
        A = Jp @ (R @ steps)                                                # (N, 2, 2)
        det = A[:, 0, 0] * A[:, 1, 1] - A[:, 0, 1] * A[:, 1, 0]
        good = np.isfinite(det) & (det > 1e-3) & (det < 1e3)
        slots, uv, A, det = slots[good], uv[good], A[good], det[good]
        src_level = rp.level[slots]
        level = np.clip(src_level + np.round(0.5 * np.log2(det)).astype(np.int64), 0, self.levels - 1)
        # the template must still hold a full patch (+border) inside the search level's image
        uvL = to_level(uv, level)
        wL = np.array([c.width for c in self.cams])[level]
        hL = np.array([c.height for c in self.cams])[level]
        m = PATCH_SIZE // 2 + TEMPLATE_BORDER + 1
        inside = (uvL[:, 0] >= m) & (uvL[:, 1] >= m) & (uvL[:, 0] <= wL - 1 - m) & (uvL[:, 1] <= hL - 1 - m)
        slots, uv, A, level, src_level = slots[inside], uv[inside], A[inside], level[inside], src_level[inside]
        M = np.linalg.inv(A) * np.power(2.0, (level - src_level).astype(float))[:, None, None]
        return _Projection(slots, uv, level, M)

    # ------------------------------------------------------------------ search
    def _templates(self, slots: np.ndarray, M: np.ndarray, level: np.ndarray) -> np.ndarray:
        """(N, S+2, S+2) warped templates for these point slots, re-warping only those
        whose sampling matrix or search level changed since they were cached."""
        rp = self.replica
        key = (rp.map_id, rp.generation, id(rp))
        cap = len(rp.point_id)
        if key != self._cache_key or len(self._tpl_ok) < cap:
            if key != self._cache_key:
                self._tpl_ok = np.zeros(cap, bool)
            else:
                self._tpl_ok = np.concatenate([self._tpl_ok, np.zeros(cap - len(self._tpl_ok), bool)])
            k = PATCH_SIZE + 2 * TEMPLATE_BORDER
            tpl = np.zeros((cap, k, k), np.float32)
            tM = np.zeros((cap, 2, 2), np.float32)
            tl = np.zeros(cap, np.int64)
            n_old = min(len(self._tpl), cap) if key == self._cache_key else 0
            tpl[:n_old], tM[:n_old], tl[:n_old] = self._tpl[:n_old], self._tpl_M[:n_old], self._tpl_level[:n_old]
            self._tpl, self._tpl_M, self._tpl_level = tpl, tM, tl
            self._cache_key = key
        stale = ~self._tpl_ok[slots] | (self._tpl_level[slots] != level) | \
            (np.abs(self._tpl_M[slots] - M).reshape(len(slots), -1).max(axis=1) > WARP_REUSE_TOL)
        todo = np.flatnonzero(stale)
        if len(todo):
            s_todo = slots[todo]
            groups = rp.source_kf[s_todo] * 16 + rp.level[s_todo]
            for g in np.unique(groups):
                sel = todo[groups == g]
                ss = slots[sel]
                kf = rp.keyframes.get(int(rp.source_kf[ss[0]]))
                if kf is None:
                    continue
                Ls = int(rp.level[ss[0]])
                img = kf.pyramid.levels[Ls].image
                self._tpl[ss] = warp_patches(img, to_level(rp.uv[ss], Ls), M[sel], PATCH_SIZE, TEMPLATE_BORDER)
            self._tpl_M[s_todo] = M[todo]
            self._tpl_level[s_todo] = level[todo]
            self._tpl_ok[s_todo] = True
        return self._tpl[slots]

    def _search(self, pyr: Pyramid, proj: _Projection, idx: np.ndarray, radius0_px: float):
        """Patch search for proj[idx]: returns (slots, level-0 uv, level, zmssd) of the found ones."""
        slots, uv0, level, M = proj.slots[idx], proj.uv0[idx], proj.level[idx], proj.M[idx]
        tpl = self._templates(slots, M, level)
        b = TEMPLATE_BORDER
        inner = tpl[:, b:-b, b:-b].reshape(len(idx), -1)
        tz = zero_mean(inner)
        energy = (tz * tz).sum(axis=1)
        max_ssd = self.s.max_ssd_per_pixel * PATCH_SIZE * PATCH_SIZE
        out_slots, out_uv, out_lv, out_ssd = [], [], [], []
        for L in np.unique(level):
            pts = np.flatnonzero((level == L) & (energy >= MIN_TEMPLATE_ENERGY))
            lvl = pyr.levels[int(L)]
            if len(pts) == 0 or len(lvl.corners) == 0:
                continue
            rL = max(radius0_px / 2.0 ** L, 2.0)
            pred = to_level(uv0[pts], int(L))
            pi, ci = _pairs_within(pred, lvl.corners, rL, lvl.image.shape)
            if len(pi) == 0:
                continue
            cz = self._corner_patches(pyr, int(L))
            d = tz[pts[pi]] - cz[ci]
            ssd = np.einsum("ij,ij->i", d, d)
            order = np.lexsort((ssd, pi))
            pi_s, ci_s, ssd_s = pi[order], ci[order], ssd[order]
            first = np.flatnonzero(np.r_[True, pi_s[1:] != pi_s[:-1]])
            bp, bc, bs = pi_s[first], ci_s[first], ssd_s[first]
            keep = bs < max_ssd
            bp, bc = bp[keep], bc[keep]
            if len(bp) == 0:
                continue
            sel = pts[bp]
            raw = self._corner_patches(pyr, int(L), raw=True)[bc]
            pos, ok, fin = refine_subpixel(lvl.image_f32, tpl[sel], lvl.corners[bc].astype(np.float32),
                                           SUBPIXEL_ITERATIONS, max_shift_px=2.0, start_patches=raw)
            ok &= fin < max_ssd
            out_slots.append(slots[sel[ok]])
            out_uv.append(from_level(pos[ok].astype(float), int(L)))
            out_lv.append(np.full(int(ok.sum()), int(L)))
            out_ssd.append(fin[ok])
        if not out_slots:
            return np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0)
        return np.concatenate(out_slots), np.concatenate(out_uv), np.concatenate(out_lv), np.concatenate(out_ssd)

    def _corner_patches(self, pyr: Pyramid, L: int, raw: bool = False) -> np.ndarray:
        """8x8 patches at every FAST corner of level L (zero-mean, or raw), computed
        once per pyramid."""
        cache = getattr(pyr, "_patches", None)
        if cache is None:
            cache = {}
            pyr._patches = cache  # type: ignore[attr-defined]
        if L not in cache:
            p = extract_patches(pyr.levels[L].image, pyr.levels[L].corners)
            cache[L] = (p, zero_mean(p))
        return cache[L][0 if raw else 1]


def _pairs_within(pred: np.ndarray, corners: np.ndarray, radius: float, shape: tuple[int, int]):
    """All (prediction index, corner index) pairs closer than `radius`, vectorised
    with a uniform grid of cell size >= radius (3x3 neighbour cells per prediction)."""
    cell = max(float(radius), 1.0)
    h, w = shape
    ncx = int(w // cell) + 1
    ncy = int(h // cell) + 1
    cx = (corners[:, 0] // cell).astype(np.int64)
    cy = (corners[:, 1] // cell).astype(np.int64)
    cid = cy * ncx + cx
    order = np.argsort(cid, kind="stable")
    per_cell = np.bincount(cid, minlength=ncx * ncy)
    cell_start = np.concatenate([[0], np.cumsum(per_cell)[:-1]])
    px = np.floor(pred[:, 0] / cell).astype(np.int64)
    py = np.floor(pred[:, 1] / cell).astype(np.int64)
    d = np.array([-1, 0, 1])
    qx = np.broadcast_to(px[:, None, None] + d[None, None, :], (len(pred), 3, 3)).reshape(len(pred), 9)
    qy = np.broadcast_to(py[:, None, None] + d[None, :, None], (len(pred), 3, 3)).reshape(len(pred), 9)
    valid = (qx >= 0) & (qy >= 0) & (qx < ncx) & (qy < ncy)
    q = np.where(valid, qy * ncx + qx, 0).ravel()
    counts = np.where(valid.ravel(), per_cell[q], 0)
    starts = cell_start[q]
    owners = np.repeat(np.arange(len(pred)), 9)
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    rep_owner = np.repeat(owners, counts)
    base = np.repeat(starts - (np.cumsum(counts) - counts), counts)
    ci = order[base + np.arange(total)]
    d = corners[ci].astype(float) - pred[rep_owner]
    near = (d * d).sum(axis=1) <= radius * radius
    return rep_owner[near], ci[near]

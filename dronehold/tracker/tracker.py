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

Patch search (`_search`) is vectorised over all pyramid levels at once: each
point's 8x8 template is warped from its source keyframe by the local affine
change (only its sub-pixel refinement rows are cached, while the warp barely
changes), every level's FAST corners are sorted by one (level, row, x) key, all
(point, corner) pairs within the level's search radius (`_pairs_within`) are scored by zero-mean
SSD in one pass, the best per point is kept under `max_ssd_per_pixel`, and all
of those are refined to sub-pixel accuracy in one call on the pyramid's atlas
image (per-level numpy calls used to be most of the cost). Called by
`tracker.stage.TrackerStage` and by `bench.tracker`; talks to nothing else.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from dronehold.config import TrackerSettings
from dronehold.geometry import invert
from dronehold.tracker.pose import MIN_POINTS, optimise_pose, orthonormalised, projection_jacobian
from dronehold.tracker.relocaliser import Relocaliser
from dronehold.tracker.replica import MapReplica
from dronehold.vision.patch import PATCH_SIZE, extract_patches, refine_subpixel, refinement_rows, warp_patches
from dronehold.vision.pyramid import Pyramid, build_pyramid, from_level, to_level
from dronehold.vision.sbi import SmallBlurryImage, rotation_between, small_blurry_image

MIN_CORNERS = 20            # fewer FAST corners than this in the whole pyramid: nothing to track (covered lens)
WARP_REUSE_TOL = 0.05       # re-warp a cached template when its sampling matrix changed by more than this
SUBPIXEL_ITERATIONS = 5
# skip the coarse stage when the prior is our own pose moved less than this (PTAM's
# small-motion test): level-0 pixels of predicted image motion at the scene depth
COARSE_MOTION_PX = 4.0
MIN_TEMPLATE_ENERGY = 64 * 9.0   # zero-mean sum of squares: flatter templates (std < 3 grey levels) are unmatchable
TEMPLATE_BORDER = 1
# adaptive fine radius (fine stage without a coarse stage, [tracker] adaptive_fine_radius):
# radius = clip(GAIN * (largest level-0 inlier distance from its prediction over the last
# FRAMES good frames) + MARGIN, MIN, fine_radius_px). In a hover the prior is off by
# ~0.5-2 px (own motion model, rendered bench) to 2-5 px (the EKF's prior in a
# lockstep flight) while the full radius is 10 px: the small radius scores 2-4x
# fewer (point, corner) pairs and meets fewer repeated-texture outliers (more
# inliers found). A search whose inliers reach EDGE_FRACTION of the radius, or that
# is not "good", is redone with the full radius.
ADAPTIVE_FRAMES = 5
ADAPTIVE_GAIN = 1.25
ADAPTIVE_MARGIN_PX = 2.5
ADAPTIVE_MIN_PX = 3.0
ADAPTIVE_EDGE_FRACTION = 0.75
ADAPTIVE_MIN_MATCHES = 20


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
    n_in_view: int = 0                    # map points projecting into the image (searched: at most fine_points of them)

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
        self._image_last: np.ndarray | None = None        # level-0 image of the last tracked frame
        self._sbi_last: SmallBlurryImage | None = None   # its small blurry image, made when first needed
        self.sbi_priors = 0                        # frames whose prior rotation came from the thumbnails
        self._cache_key: tuple | None = None
        # adaptive fine radius: largest level-0 inlier distance from the prediction
        # in the last ADAPTIVE_FRAMES good frames
        self._disp_hist: deque[float] = deque(maxlen=ADAPTIVE_FRAMES)
        self.adaptive_retries = 0                  # fine searches redone with the full radius
        self.last_fine_radius_px = float(self.s.fine_radius_px)
        self._tpl_M = np.zeros((0, 2, 2), np.float32)
        self._tpl_level = np.zeros(0, np.int64)
        self._tpl_ok = np.zeros(0, bool)
        # per template: `vision.patch.refinement_rows` (W rows, K t, |t|^2); W[:, 2] is
        # the zero-mean template the search scores with, |t|^2 its energy
        self._rows_W = np.zeros((0, 4, PATCH_SIZE * PATCH_SIZE), np.float32)
        self._rows_kt = np.zeros((0, 2), np.float32)
        self._rows_et = np.zeros(0, np.float32)
        self._rows_t = np.zeros((0, PATCH_SIZE * PATCH_SIZE), np.float32)   # W[:, 2] kept contiguous (gathered per pair)
        self._pair_buf: tuple[np.ndarray, np.ndarray] | None = None      # reused gather buffers of `_search`
        # the corner table of the frame being tracked: every search of one frame uses the same one
        self._corners: tuple[Pyramid, _CornerTable] | None = None

    # ------------------------------------------------------------------ public
    def reset(self) -> None:
        """Forget the motion model (a new map, or the map frame changed)."""
        self.T_last = self.T_prev = None
        self._image_last = self._sbi_last = None
        self.lost_frames = 0
        self._cache_key = None
        self._disp_hist.clear()

    def motion_prior(self, sbi: SmallBlurryImage | None = None) -> np.ndarray | None:
        """Constant-velocity extrapolation of the last two tracked poses (T_cam_from_map).
        With `sbi` (this frame's small blurry image) the rotation is instead the one that
        aligns the last tracked frame's thumbnail with this one (PTAM's rotation
        estimator): a hand-held camera turns faster and more abruptly than a constant
        velocity predicts, and blurred frames in between do not break the chain. None
        with `sbi` when the thumbnails do not align."""
        if self.T_last is None:
            return None
        if self.T_prev is None or self.lost_frames > 0:
            D = np.eye(4)
        else:
            D = self.T_last @ invert(self.T_prev)
        if sbi is not None:
            if self._sbi_last is None and self._image_last is not None:
                self._sbi_last = small_blurry_image(self._image_last)
            R = rotation_between(self.camera, self._sbi_last, sbi) if self._sbi_last is not None else None
            if R is None:
                return None
            D = D.copy()
            D[:3, :3] = R
            self.sbi_priors += 1
        return orthonormalised(D @ self.T_last)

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
        if sum(corners) < MIN_CORNERS:
            self._lost()
            return empty
        use_sbi = self.s.rotation_prior
        reloc = self.lost_frames >= self.s.lost_frames_before_reloc
        # this frame's small blurry image, made when needed: after a lost frame (the prior's
        # rotation, the relocaliser's query), for a new map, or when the first try is not good
        sbi = small_blurry_image(pyr.levels[0].image) if self.lost_frames or reloc or self.T_last is None else None
        priors: list[np.ndarray] = []
        if prior_T_cam_from_map is not None:
            priors.append(orthonormalised(np.asarray(prior_T_cam_from_map, float)))
        mp = self.motion_prior(sbi if use_sbi and self.lost_frames else None)
        if mp is None and self.lost_frames:
            mp = self.motion_prior()
        if mp is not None:
            priors.append(mp)
        n_own = len(priors)                   # priors before the relocaliser's
        if reloc:
            for _, T_map_from_cam, _ in self.relocaliser.candidates(sbi, self.replica.keyframes):
                priors.append(invert(T_map_from_cam))
        if not priors:
            # no pose yet (a new map): start from the newest keyframe's view, the init's
            # second keyframe, turned by the thumbnails' rotation when they align
            kf = self.replica.keyframes[max(self.replica.keyframes)]
            T0 = invert(kf.T_map_from_cam)
            R = rotation_between(self.camera, kf.thumbnail, sbi) if use_sbi and kf.thumbnail is not None else None
            if R is not None:
                T0[:3, :3] = R @ T0[:3, :3]
                T0[:3, 3] = R @ T0[:3, 3]
            priors.append(T0)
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
                if best is None or _better(res, best):
                    best = res
                if res.quality != "lost":
                    break
            if best.quality != "good" and use_sbi and not self.lost_frames and self.T_last is not None:
                # the view jumped further than the priors predict (a fast turn starting or
                # stopping): once more from the thumbnails' rotation
                sbi = small_blurry_image(pyr.levels[0].image)
                T_sbi = self.motion_prior(sbi)
                if T_sbi is not None:
                    res = self._track_from(pyr, T_sbi, timings, coarse=self._needs_coarse(T_sbi))
                    if _better(res, best):
                        best = res
        assert best is not None
        best.timings_ms = timings
        if best.quality == "lost":
            self._lost()
        else:
            self.T_prev, self.T_last = self.T_last, best.T_cam_from_map
            if self.lost_frames:
                self.T_prev = None
            self.lost_frames = 0
            self._image_last, self._sbi_last = pyr.levels[0].image, sbi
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
        return self._fine(pyr, T, proj, coarse_done, timings, adapt=not coarse)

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
        # the coarsest levels that hold coarse_points candidates: a young map made on
        # blurred real footage has few points at the top levels, and a screening that
        # finds none there can never relocalise
        coarse_level = max(1, self.levels - 2)
        idx = np.flatnonzero(proj.level >= coarse_level)
        while len(idx) < s.coarse_points and coarse_level > 0:
            coarse_level -= 1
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

    def _fine(self, pyr: Pyramid, T: np.ndarray, proj: "_Projection", coarse_done: bool, timings: dict,
              adapt: bool = False) -> TrackResult:
        """Fine stage: up to fine_points over all levels, final pose, quality.

        adapt (the prior is our own recent pose, no coarse stage ran): search within
        `_adaptive_radius` instead of the full fine radius, and search again with the
        full radius when that does not give good tracking or the matches reach out
        towards its edge (the prior got worse than it recently was)."""
        s = self.s
        corners = pyr.corners_per_level
        n = len(proj.slots)
        if n < MIN_POINTS:
            return TrackResult("lost", T, np.eye(6) * 1e6, 0, n, np.zeros((0, 2)), corners)
        idx = np.arange(n)
        if n > s.fine_points:
            idx = np.sort(self.rng.choice(idx, s.fine_points, replace=False))
        radius_full = s.fine_radius_px * (0.5 if coarse_done else 1.0)
        radius = self._adaptive_radius(radius_full) if adapt else radius_full
        res, disp = self._fine_search(pyr, T, proj, idx, radius, timings)
        if radius < radius_full and (res.quality != "good" or disp > ADAPTIVE_EDGE_FRACTION * radius):
            self.adaptive_retries += 1
            radius = radius_full
            res, disp = self._fine_search(pyr, T, proj, idx, radius, timings)
        self.last_fine_radius_px = radius
        res.n_in_view = n
        if res.quality == "good" and np.isfinite(disp):
            self._disp_hist.append(disp)
        else:
            self._disp_hist.clear()
        return res

    def _adaptive_radius(self, radius_full: float) -> float:
        """The fine search radius (level-0 px) from how far the last frames' level-0
        inlier matches were from their predictions; the full radius until enough
        frames are known, or with [tracker] adaptive_fine_radius off."""
        if not self.s.adaptive_fine_radius or len(self._disp_hist) < self._disp_hist.maxlen:
            return radius_full
        r = ADAPTIVE_GAIN * max(self._disp_hist) + ADAPTIVE_MARGIN_PX
        return float(min(radius_full, max(ADAPTIVE_MIN_PX, r)))

    def _fine_search(self, pyr: Pyramid, T: np.ndarray, proj: "_Projection", idx: np.ndarray, radius: float,
                     timings: dict) -> tuple[TrackResult, float]:
        """Search proj[idx] within radius, pose, quality; and the largest level-0
        inlier distance from its prediction (inf when there are too few of those)."""
        s = self.s
        corners = pyr.corners_per_level
        t0 = time.thread_time()
        m_slots, m_uv, m_lv, m_pred = self._search(pyr, proj, idx, radius)
        timings["search"] += (time.thread_time() - t0) * 1e3
        searched = len(idx)
        if len(m_slots) < MIN_POINTS:
            return TrackResult("lost", T, np.eye(6) * 1e6, len(m_slots), searched, m_uv, corners), np.inf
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
        lv0 = inl & (m_lv == 0)
        disp = float(np.abs(m_uv[lv0] - m_pred[lv0]).max()) if lv0.sum() >= ADAPTIVE_MIN_MATCHES else np.inf
        return TrackResult(quality, res.T_cam_from_map, res.covariance_map, found, searched, m_uv[inl], corners), disp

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
        ok = self.camera.in_image(uv, 4.0)          # NaN (non-finite map points) compares False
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
        # inverse of each 2x2 written out (np.linalg.inv on (N, 2, 2) costs ~10x more),
        # scaled from the source level's pixels to the search level's
        det = det[inside]
        scale = np.power(2.0, (level - src_level).astype(float)) / det
        M = np.empty_like(A)
        M[:, 0, 0] = A[:, 1, 1] * scale
        M[:, 0, 1] = -A[:, 0, 1] * scale
        M[:, 1, 0] = -A[:, 1, 0] * scale
        M[:, 1, 1] = A[:, 0, 0] * scale
        return _Projection(slots, uv, level, M)

    # ------------------------------------------------------------------ search
    def _templates(self, slots: np.ndarray, M: np.ndarray, level: np.ndarray) -> None:
        """Bring the cached refinement rows of these point slots' warped templates up
        to date, re-warping only those whose sampling matrix or search level changed
        since they were cached."""
        rp = self.replica
        key = (rp.map_id, rp.generation, id(rp))
        cap = len(rp.point_id)
        if key != self._cache_key or len(self._tpl_ok) < cap:
            if key != self._cache_key:
                self._tpl_ok = np.zeros(cap, bool)
            else:
                self._tpl_ok = np.concatenate([self._tpl_ok, np.zeros(cap - len(self._tpl_ok), bool)])
            tM = np.zeros((cap, 2, 2), np.float32)
            tl = np.zeros(cap, np.int64)
            n_old = min(len(self._tpl_M), cap) if key == self._cache_key else 0
            tM[:n_old], tl[:n_old] = self._tpl_M[:n_old], self._tpl_level[:n_old]
            self._tpl_M, self._tpl_level = tM, tl
            W = np.zeros((cap, 4, PATCH_SIZE * PATCH_SIZE), np.float32)
            kt = np.zeros((cap, 2), np.float32)
            et = np.zeros(cap, np.float32)
            W[:n_old], kt[:n_old], et[:n_old] = self._rows_W[:n_old], self._rows_kt[:n_old], self._rows_et[:n_old]
            self._rows_W, self._rows_kt, self._rows_et = W, kt, et
            self._rows_t = np.ascontiguousarray(W[:, 2])
            self._cache_key = key
        dM = np.abs(self._tpl_M[slots] - M).reshape(len(slots), 4)
        # max over the four entries by element-wise calls (an axis-1 max over 4 columns is slow)
        dM_max = np.maximum(np.maximum(dM[:, 0], dM[:, 1]), np.maximum(dM[:, 2], dM[:, 3]))
        stale = ~self._tpl_ok[slots] | (self._tpl_level[slots] != level) | (dM_max > WARP_REUSE_TOL)
        todo = np.flatnonzero(stale)
        if len(todo):
            s_todo = slots[todo]
            groups = rp.source_kf[s_todo] * 16 + rp.level[s_todo]
            # the warped templates are only needed for their refinement rows (a point
            # whose keyframe is gone keeps its rows)
            k = PATCH_SIZE + 2 * TEMPLATE_BORDER
            tpl = np.empty((len(todo), k, k), np.float32)
            warped = np.zeros(len(todo), bool)
            for g in np.unique(groups):
                in_g = groups == g
                sel = todo[in_g]
                ss = slots[sel]
                kf = rp.keyframes.get(int(rp.source_kf[ss[0]]))
                if kf is None:
                    continue
                Ls = int(rp.level[ss[0]])
                img = kf.pyramid.levels[Ls].image_f32      # made once per keyframe level
                tpl[in_g] = warp_patches(img, to_level(rp.uv[ss], Ls), M[sel], PATCH_SIZE, TEMPLATE_BORDER)
                warped |= in_g
            self._tpl_M[s_todo] = M[todo]
            self._tpl_level[s_todo] = level[todo]
            self._tpl_ok[s_todo] = True
            if warped.any():
                s_w = s_todo[warped]
                self._rows_W[s_w], self._rows_kt[s_w], self._rows_et[s_w] = refinement_rows(tpl[warped])
                self._rows_t[s_w] = self._rows_W[s_w, 2]

    def _search(self, pyr: Pyramid, proj: _Projection, idx: np.ndarray, radius0_px: float):
        """Patch search for proj[idx]: returns (slots, level-0 uv, level, predicted
        level-0 uv) of the found ones.

        All levels in one pass (the per-level numpy calls were most of the cost): every
        (point, corner) pair within the point's level radius is scored, the best corner
        per point kept, and those refined in one call on the pyramid's atlas image."""
        slots, uv0, level, M = proj.slots[idx], proj.uv0[idx], proj.level[idx], proj.M[idx]
        self._templates(slots, M, level)
        energy = self._rows_et[slots]
        max_ssd = self.s.max_ssd_per_pixel * PATCH_SIZE * PATCH_SIZE
        table = self._corner_table_of(pyr)
        # points grouped by level (stable), so the output keeps the per-level order
        pts = np.flatnonzero(energy >= MIN_TEMPLATE_ENERGY)
        pts = pts[np.argsort(level[pts], kind="stable")]
        lv_pts = level[pts]
        radius_L = np.maximum(radius0_px / 2.0 ** np.arange(self.levels), 2.0)
        pred = to_level(uv0[pts], lv_pts).astype(np.float32)
        pi, ci = _pairs_within(pred, lv_pts, table, radius_L)
        if len(pi) == 0:
            return _no_matches()
        # zero-mean SSD = |t|^2 + |c|^2 - 2 t.c (both zero-mean); gathers into reused
        # buffers (fresh multi-MB temporaries cost page faults every frame)
        s_p = slots[pts[pi]]
        A, B = self._pair_buffers(len(pi))
        np.take(self._rows_t, s_p, axis=0, out=A)
        np.take(table.raw, ci, axis=0, out=B)         # t is zero-mean: t.c = t.zm(c)
        ssd = self._rows_et[s_p] + table.energy[ci] - 2.0 * np.einsum("ij,ij->i", A, B)
        # pairs come grouped by point (pi ascending): the best corner of each group is
        # its first pair at the group's minimum
        new_group = np.r_[True, pi[1:] != pi[:-1]]
        first = np.flatnonzero(new_group)
        seg = np.cumsum(new_group) - 1
        at_min = np.flatnonzero(ssd <= np.minimum.reduceat(ssd, first)[seg])
        best = at_min[np.r_[True, seg[at_min[1:]] != seg[at_min[:-1]]]]
        best = best[ssd[best] < max_ssd]
        if len(best) == 0:
            return _no_matches()
        sel, bc = pts[pi[best]], ci[best]
        lv = level[sel]
        atlas, offsets = pyr.atlas_f32()
        s_sel = slots[sel]
        rows = (self._rows_W[s_sel], self._rows_kt[s_sel], self._rows_et[s_sel])
        pos, ok, fin = refine_subpixel(atlas, None, table.xy[bc] + offsets[lv], SUBPIXEL_ITERATIONS,
                                       max_shift_px=2.0, start_patches=table.raw[bc], rows=rows)
        pos = pos - offsets[lv]
        # the atlas holds all levels: keep what stays inside its own level, as the
        # refinement on that level's image alone would
        half = PATCH_SIZE / 2
        wL, hL = table.width[lv], table.height[lv]
        ok &= (pos[:, 0] >= half) & (pos[:, 1] >= half) & (pos[:, 0] <= wL - 2 - half) & (pos[:, 1] <= hL - 2 - half)
        ok &= fin < max_ssd
        return s_sel[ok], from_level(pos[ok].astype(float), lv[ok]), lv[ok], uv0[sel[ok]]

    def _corner_table_of(self, pyr: Pyramid) -> _CornerTable:
        if self._corners is None or self._corners[0] is not pyr:
            self._corners = (pyr, _corner_table(pyr))
        return self._corners[1]

    def _pair_buffers(self, n: int) -> tuple[np.ndarray, np.ndarray]:
        buf = self._pair_buf
        if buf is None or len(buf[0]) < n:
            k = PATCH_SIZE * PATCH_SIZE
            m = max(n, 2 * (0 if buf is None else len(buf[0])), 4096)
            buf = (np.empty((m, k), np.float32), np.empty((m, k), np.float32))
            self._pair_buf = buf
        return buf[0][:n], buf[1][:n]


_RANK = {"lost": 0, "bad": 1, "good": 2}


def _better(a: TrackResult, b: TrackResult) -> bool:
    """Whether result a beats b: better quality, or the same quality and more inliers."""
    return (_RANK[a.quality], a.n_found) > (_RANK[b.quality], b.n_found)


def _no_matches():
    return np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros((0, 2))


@dataclass
class _CornerTable:
    """Every level's FAST corners in one table (made once per pyramid: `Tracker._corner_table_of`)."""
    xy: np.ndarray          # (K, 2) float32 corner pixels in their own level
    level: np.ndarray       # (K,) level of each corner
    raw: np.ndarray         # (K, S*S) float32 patches at the corners
    energy: np.ndarray      # (K,) |zero-mean patch|^2
    width: np.ndarray       # (levels,) level image sizes
    height: np.ndarray


def _corner_table(pyr: Pyramid) -> _CornerTable:
    raw = np.concatenate([extract_patches(lvl.image, lvl.corners) for lvl in pyr.levels])
    total = raw.sum(axis=1)
    return _CornerTable(
        xy=np.concatenate([lvl.corners for lvl in pyr.levels]).astype(np.float32).reshape(-1, 2),
        level=np.concatenate([np.full(len(lvl.corners), L, np.int64) for L, lvl in enumerate(pyr.levels)]),
        raw=raw, energy=np.einsum("ij,ij->i", raw, raw) - total * total / raw.shape[1],
        width=np.array([lvl.image.shape[1] for lvl in pyr.levels]),
        height=np.array([lvl.image.shape[0] for lvl in pyr.levels]))


def _pairs_within(pred: np.ndarray, pred_level: np.ndarray, table: _CornerTable, radius_L: np.ndarray):
    """All (prediction index, corner index) pairs on the same level closer than that
    level's radius, sorted by prediction index.

    Row sweep: every level is cut into rows one radius high and the corners are sorted
    by one integer key (level, row, x). A prediction's disc lies within its own row and
    the two beside it, and in each of those the corners within +-radius in x are one
    contiguous run of the sorted keys; with the predictions sorted by the same key,
    the run ends come from `searchsorted` on sorted queries (5x faster than unsorted
    ones). Only a 2r x 3r box of candidates per prediction is distance-tested."""
    n_lv = len(table.width)
    row_h = np.maximum(np.asarray(radius_L, float)[:n_lv], 1.0)
    n_rows = (table.height // row_h).astype(np.int64) + 1            # rows holding pixels
    row_base = np.concatenate([[0], np.cumsum(n_rows + 2)[:-1]])     # + an empty row each side
    # key = (row_base + row + 1) * stride + x + pad: x +- radius never reaches the next row
    pad = int(np.ceil(row_h.max())) + 2
    stride = int(table.width.max()) + 2 * pad + 2
    cl = table.level
    key_c = (row_base[cl] + (table.xy[:, 1] // row_h[cl]).astype(np.int64) + 1) * stride \
        + table.xy[:, 0].astype(np.int64) + pad
    order_c = np.argsort(key_c)
    key_c = key_c[order_c]
    n = len(pred)
    if n == 0 or len(key_c) == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    r = np.asarray(radius_L, float)[pred_level]
    px, py = pred[:, 0].astype(float), pred[:, 1].astype(float)
    rows_p = n_rows[pred_level]
    row_p = np.clip(np.floor(py / row_h[pred_level]).astype(np.int64), -1, rows_p)
    x_lo = np.clip(np.ceil(px - r), 1 - pad, stride - 2 * pad).astype(np.int64)
    x_hi = np.clip(np.floor(px + r), 1 - pad, stride - 2 * pad).astype(np.int64)
    base_p = row_base[pred_level] + 1
    order_p = np.argsort((base_p + row_p) * stride + x_lo)           # queries in key order
    base_p, row_p, rows_p, x_lo, x_hi = base_p[order_p], row_p[order_p], rows_p[order_p], x_lo[order_p], x_hi[order_p]
    lo, hi = [], []
    for d_row in (-1, 0, 1):
        row_key = (base_p + np.clip(row_p + d_row, -1, rows_p)) * stride + pad
        lo.append(np.searchsorted(key_c, row_key + x_lo, "left"))
        hi.append(np.searchsorted(key_c, row_key + x_hi, "right"))
    lo, hi = np.stack(lo, axis=1).ravel(), np.stack(hi, axis=1).ravel()
    counts = np.maximum(hi - lo, 0)
    total = int(counts.sum())
    if total == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    owner = np.repeat(np.repeat(order_p, 3), counts)                 # original prediction index
    ci = order_c[np.repeat(lo - (np.cumsum(counts) - counts), counts) + np.arange(total)]
    dx = table.xy[ci, 0] - pred[owner, 0]
    dy = table.xy[ci, 1] - pred[owner, 1]
    r32 = r.astype(np.float32)
    near = np.flatnonzero(dx * dx + dy * dy <= (r32 * r32)[owner])
    near = near[np.argsort(owner[near], kind="stable")]
    return owner[near], ci[near]

"""Map initialisation from two keyframes: relative pose by the 5-point algorithm, then triangulation.

The mapper (`MapMaker.initialise`) calls `initialise_two_view` with the two
"init" keyframe images (the flow of the reference thesis, Škoda 2014: keyframe 1, move the drone ~10 cm to
the right, keyframe 2). Correspondences come from KLT optical flow between the
two images (forward-backward checked; a second run starts from the global image
motion of the two small blurry images when that is beyond the KLT window, for a
view that turned between the keyframes), or from matches the tracker passed.
The pixels are undistorted to normalised coordinates with `dronehold.camera`,
the essential matrix is found with RANSAC (`cv2.findEssentialMat`, 5-point
solver) and decomposed with `cv2.recoverPose`; the pose is refined by a
two-view bundle adjustment on the inliers, which are triangulated and kept
only when in front of both cameras, with enough triangulation angle and
a small reprojection error. The unknown scale is fixed by the assumed baseline
(`[mapper] init_baseline_m`): |t| = baseline.

Failure is normal (a hovering drone barely moves), so every failure raises
`InitError` with a reason a user can act on: too few corners or matches, too
little parallax, or a degenerate geometry (planar/rotation-only, too few
inliers, points behind the cameras).

Frames: the map frame is keyframe 1's camera frame (T_map_from_cam1 = I);
`T_cam2_from_cam1` is returned. The stage anchors the map to the world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from dronehold.camera import Camera
from dronehold.errors import DroneholdError
from dronehold.geometry import so3_log
from dronehold.vision.sbi import align, small_blurry_image


class InitError(DroneholdError):
    """Two-view initialisation failed; `reason` is a short machine-readable cause."""

    def __init__(self, reason: str, text: str) -> None:
        super().__init__(text)
        self.reason = reason     # "few_corners" | "few_matches" | "low_parallax" | "degenerate"


@dataclass
class TwoViewParams:
    max_corners: int = 1500
    corner_quality: float = 0.005       # goodFeaturesToTrack quality level (dim drone imagery)
    corner_min_distance_px: float = 7.0
    klt_window_px: int = 21
    klt_levels: int = 3
    fb_max_error_px: float = 1.0        # forward-backward KLT consistency
    min_matches: int = 40
    min_median_flow_px: float = 2.0     # below this the images are practically the same view
    ransac_threshold_px: float = 1.0
    min_inliers: int = 30
    min_inlier_ratio: float = 0.4
    min_parallax_deg: float = 0.6       # median triangulation angle of the kept points (10 cm at ~10 m)
    min_point_parallax_deg: float = 0.2
    max_reprojection_px: float = 2.0
    # with the IMU's relative rotation known, a two-view pose whose rotation differs from it by more
    # than this is the rotation/translation look-alike of a small baseline, not the motion
    prior_rotation_tol_deg: float = 1.0


@dataclass
class TwoViewResult:
    T_cam2_from_cam1: np.ndarray    # 4x4, translation |t| = baseline
    points_xyz: np.ndarray          # (N,3) in keyframe 1's camera frame (= map frame)
    uv1: np.ndarray                 # (N,2) pixels in image 1 (level 0)
    uv2: np.ndarray                 # (N,2) pixels in image 2
    n_matches: int                  # correspondences before RANSAC
    n_inliers: int                  # essential-matrix inliers
    median_parallax_deg: float
    median_flow_px: float


def klt_matches(img1: np.ndarray, img2: np.ndarray, p: TwoViewParams | None = None,
                corners1: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Corners of img1 (`corners1`, else Shi-Tomasi corners) tracked into img2 by
    pyramidal KLT, forward-backward checked: (uv1, uv2)."""
    p = p or TwoViewParams()
    if corners1 is not None:
        corners = np.asarray(corners1, np.float32).reshape(-1, 1, 2)
    else:
        corners = cv2.goodFeaturesToTrack(img1, p.max_corners, p.corner_quality, p.corner_min_distance_px, blockSize=5)
    if corners is None or len(corners) < p.min_matches:
        n = 0 if corners is None else len(corners)
        raise InitError("few_corners", f"too few corners in the first keyframe ({n} < {p.min_matches}): point the camera at a textured scene")
    best = _klt_checked(img1, img2, corners, None, p)
    # a hand-held view that turned between the keyframes moves further than the pyramid's
    # reach: start a second run from the thumbnails' global image motion, keep the better
    W = align(small_blurry_image(img1), small_blurry_image(img2))
    if W is not None and float(np.abs(W[:, 2]).max()) > p.klt_window_px:
        guided = _klt_checked(img1, img2, corners, corners.reshape(-1, 2) @ W[:, :2].T + W[:, 2], p)
        if len(guided[0]) > len(best[0]):
            best = guided
    return best


def _klt_checked(img1: np.ndarray, img2: np.ndarray, corners: np.ndarray, guess: np.ndarray | None,
                 p: TwoViewParams) -> tuple[np.ndarray, np.ndarray]:
    """Pyramidal KLT of `corners` from img1 into img2 (from `guess` pixels when given),
    forward-backward checked and inside img2: (uv1, uv2)."""
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    win = (p.klt_window_px, p.klt_window_px)
    if guess is None:
        fwd, st1, _ = cv2.calcOpticalFlowPyrLK(img1, img2, corners, None, winSize=win, maxLevel=p.klt_levels,
                                               criteria=crit)
    else:
        fwd, st1, _ = cv2.calcOpticalFlowPyrLK(img1, img2, corners, np.asarray(guess, np.float32).reshape(-1, 1, 2),
                                               winSize=win, maxLevel=p.klt_levels, criteria=crit,
                                               flags=cv2.OPTFLOW_USE_INITIAL_FLOW)
    back, st2, _ = cv2.calcOpticalFlowPyrLK(img2, img1, fwd, None, winSize=win, maxLevel=p.klt_levels, criteria=crit)
    ok = (st1.ravel() == 1) & (st2.ravel() == 1)
    ok &= np.linalg.norm((back - corners).reshape(-1, 2), axis=1) < p.fb_max_error_px
    h, w = img2.shape[:2]
    f = fwd.reshape(-1, 2)
    ok &= (f[:, 0] >= 0) & (f[:, 1] >= 0) & (f[:, 0] <= w - 1) & (f[:, 1] <= h - 1)
    return corners.reshape(-1, 2)[ok].astype(float), f[ok].astype(float)


def triangulate(T_cam2_from_cam1: np.ndarray, xy1: np.ndarray, xy2: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of normalised correspondences; points in camera 1's frame (N,3)."""
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = T_cam2_from_cam1[:3, :]
    X = cv2.triangulatePoints(P1, P2, xy1.T.astype(float), xy2.T.astype(float))
    with np.errstate(divide="ignore", invalid="ignore"):
        return (X[:3] / X[3]).T


def parallax_deg(X_1: np.ndarray, T_cam2_from_cam1: np.ndarray) -> np.ndarray:
    """Angle at each point between the rays to the two camera centres."""
    c2 = -T_cam2_from_cam1[:3, :3].T @ T_cam2_from_cam1[:3, 3]
    a = X_1
    b = X_1 - c2
    cosang = np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) + 1e-12)
    return np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))


def _refine(T21: np.ndarray, X1: np.ndarray, xy1: np.ndarray, xy2: np.ndarray, inl: np.ndarray, focal: float,
            baseline_m: float) -> np.ndarray:
    """Two-view bundle adjustment of the RANSAC pose on its inliers (camera 1 fixed),
    rescaled to the baseline: the 5-point minimal solution is noisy for small
    baselines (rotation and sideways translation trade off)."""
    from dronehold.vision.ba import BAProblem, BundleAdjuster

    ok = inl & np.isfinite(X1).all(axis=1) & (X1[:, 2] > 0)
    n = int(ok.sum())
    if n < 8:
        return T21
    idx = np.arange(n)
    prob = BAProblem(np.array([np.eye(4), T21]), X1[ok], np.r_[np.zeros(n, np.int64), np.ones(n, np.int64)],
                     np.r_[idx, idx], np.vstack([xy1[ok], xy2[ok]]), np.array([True, False]), focal)
    ba = BundleAdjuster(prob, max_iterations=30)
    ba.run()
    T = ba.T[1].copy()
    norm = np.linalg.norm(T[:3, 3])
    if not np.isfinite(norm) or norm < 1e-12:
        return T21
    T[:3, 3] *= baseline_m / norm
    return T


def _relative_pose(xy1: np.ndarray, xy2: np.ndarray, focal: float, p: TwoViewParams) -> tuple[np.ndarray, np.ndarray]:
    """T_cam2_from_cam1 with a unit translation and the RANSAC inlier mask, by the
    5-point algorithm on normalised correspondences; InitError when nothing fits."""
    E, mask = cv2.findEssentialMat(xy1, xy2, np.eye(3), method=cv2.RANSAC, prob=0.999,
                                   threshold=p.ransac_threshold_px / focal)
    if E is None or E.shape != (3, 3):
        raise InitError("degenerate", "no essential matrix fits the matches (degenerate motion or scene)")
    inl = mask.ravel().astype(bool)
    n_inl = int(inl.sum())
    if n_inl < p.min_inliers or n_inl < p.min_inlier_ratio * len(xy1):
        raise InitError("degenerate", f"only {n_inl} of {len(xy1)} matches fit one relative pose; "
                        "the scene moved or the matches are unreliable")
    _, R, t, _ = cv2.recoverPose(E, xy1[inl], xy2[inl], np.eye(3))
    T21 = np.eye(4)
    T21[:3, :3] = R
    T21[:3, 3] = t.ravel() / max(np.linalg.norm(t), 1e-12)
    return T21, inl


def _reprojection_px(T21: np.ndarray, xy1: np.ndarray, xy2: np.ndarray, focal: float) -> np.ndarray:
    """Per-correspondence reprojection error (pixels, the worse of the two views) after
    triangulating under T21; inf behind either camera."""
    X1 = triangulate(T21, xy1, xy2)
    X2 = X1 @ T21[:3, :3].T + T21[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        e1 = focal * np.linalg.norm(X1[:, :2] / X1[:, 2:3] - xy1, axis=1)
        e2 = focal * np.linalg.norm(X2[:, :2] / X2[:, 2:3] - xy2, axis=1)
    e = np.maximum(e1, e2)
    e[~((X1[:, 2] > 0) & (X2[:, 2] > 0)) | ~np.isfinite(e)] = np.inf
    return e


def _translation_for(R: np.ndarray, xy1: np.ndarray, xy2: np.ndarray) -> np.ndarray | None:
    """T_cam2_from_cam1 with the given rotation and the unit translation that best satisfies
    the epipolar constraint x2 . (t x R x1) = t . (R x1 x x2) = 0 (linear least squares),
    signed so that most points are in front."""
    h1 = np.c_[xy1, np.ones(len(xy1))] @ R.T
    h2 = np.c_[xy2, np.ones(len(xy2))]
    _, _, Vt = np.linalg.svd(np.cross(h1, h2), full_matrices=False)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = Vt[-1]
    X1 = triangulate(T, xy1, xy2)
    if np.count_nonzero(X1[:, 2] > 0) < len(X1) / 2:
        T[:3, 3] = -T[:3, 3]
    return T if np.all(np.isfinite(T)) else None


def _best_pose(xy1: np.ndarray, xy2: np.ndarray, focal: float, p: TwoViewParams,
               R21_prior: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The refined relative pose (unit translation) and the RANSAC inliers. At the thesis's
    small baselines the 5-point solution confuses a rotation with a sideways translation
    (same image motion to first order) and the two-view BA stays in that valley, which
    under-estimates the parallax (a 10 cm move at 9 m read as 0.2 deg instead of 0.6).
    Two more starts are refined: the rotation-free solution (a drone moved sideways barely
    rotates) and the 5-point rotation with its best translation; the one that reprojects
    best (median over the inliers) is kept. The look-alikes reproject almost equally well
    (measured in the gusty room: forward motion + 2.1 deg, 0.107 px, against the true sideways
    move + 1.0 deg, 0.115 px), so with `R21_prior` (cam2-from-cam1 rotation from the EKF's
    attitude, good to a fraction of a degree) the prior's rotation is one more start and only
    poses within `prior_rotation_tol_deg` of it compete, when any is."""
    T5, inl = _relative_pose(xy1, xy2, focal, p)
    starts = [T5]
    rotations = [np.eye(3), T5[:3, :3]] + ([np.asarray(R21_prior, float)] if R21_prior is not None else [])
    for R in rotations:
        T = _translation_for(R, xy1[inl], xy2[inl])
        if T is not None:
            starts.append(T)
    scored = []
    for T in starts:
        T = _refine(T, triangulate(T, xy1, xy2), xy1, xy2, inl, focal, 1.0)
        scored.append((float(np.median(_reprojection_px(T, xy1[inl], xy2[inl], focal))), T))
    if R21_prior is not None:
        agree = [c for c in scored if math.degrees(float(np.linalg.norm(so3_log(c[1][:3, :3].T @ R21_prior)))) <= p.prior_rotation_tol_deg]
        scored = agree or scored        # none agrees: the prior is the suspect, keep the image's answer
    return min(scored, key=lambda c: c[0])[1], inl


def views_parallax_deg(camera: Camera, uv1: np.ndarray, uv2: np.ndarray, params: TwoViewParams | None = None,
                       R21_prior: np.ndarray | None = None) -> float:
    """Median triangulation angle (deg) of the correspondences (pixels) under the relative pose
    the 5-point algorithm finds: what `initialise_two_view` checks against `min_parallax_deg`,
    without its refinement (the angle does not depend on the unknown scale). 0.0 when the
    views are practically the same or no pose fits. The tracker uses it to pick the second
    init keyframe: pixel flow alone mixes rotation (no parallax) with translation, and the
    translation a given angle needs grows with the scene's depth. `R21_prior` as in
    `_best_pose`, so the gate judges the motion the mapper will pick."""
    p = params or TwoViewParams()
    uv1 = np.asarray(uv1, float).reshape(-1, 2)
    uv2 = np.asarray(uv2, float).reshape(-1, 2)
    if len(uv1) < p.min_matches or len(uv1) != len(uv2):
        return 0.0
    if float(np.median(np.linalg.norm(uv2 - uv1, axis=1))) < p.min_median_flow_px:
        return 0.0
    xy1 = camera.unproject(uv1)[:, :2]
    xy2 = camera.unproject(uv2)[:, :2]
    focal = 0.5 * (camera.fx + abs(camera.fy))
    try:
        T21, inl = _best_pose(xy1, xy2, focal, p, R21_prior)
    except InitError:
        return 0.0
    X1 = triangulate(T21, xy1[inl], xy2[inl])
    X2 = X1 @ T21[:3, :3].T + T21[:3, 3]
    front = np.isfinite(X1).all(axis=1) & (X1[:, 2] > 0) & (X2[:, 2] > 0)
    if front.sum() < p.min_inliers:
        return 0.0
    return float(np.median(parallax_deg(X1[front], T21)))


def initialise_two_view(camera: Camera, img1: np.ndarray | None, img2: np.ndarray | None, baseline_m: float,
                        params: TwoViewParams | None = None,
                        matches: tuple[np.ndarray, np.ndarray] | None = None,
                        corners1: np.ndarray | None = None,
                        R21_prior: np.ndarray | None = None) -> TwoViewResult:
    """Relative pose and initial points from two views; raises InitError with the reason.
    `corners1`: the pixels of image 1 to track (the mapper passes FAST corners, which
    the tracker's corner-based patch search can find again). `R21_prior`: camera 2 from
    camera 1 rotation from the drone's attitude, if known (see `_best_pose`)."""
    p = params or TwoViewParams()
    if matches is None:
        if img1 is None or img2 is None:
            raise DroneholdError("initialise_two_view needs two images or a set of matches")
        if img1.shape != img2.shape:
            raise DroneholdError(f"the two init images differ in size: {img1.shape} vs {img2.shape}")
        uv1, uv2 = klt_matches(img1, img2, p, corners1)
    else:
        uv1, uv2 = (np.asarray(m, float).reshape(-1, 2) for m in matches)
        if len(uv1) != len(uv2):
            raise DroneholdError("initialise_two_view: the match arrays differ in length")
    n_matches = len(uv1)
    if n_matches < p.min_matches:
        raise InitError("few_matches", f"too few matches between the init keyframes ({n_matches} < {p.min_matches}): "
                        "the view changed too much or the scene has too little texture")
    flow = np.linalg.norm(uv2 - uv1, axis=1)
    median_flow = float(np.median(flow))
    if median_flow < p.min_median_flow_px:
        raise InitError("low_parallax", f"too little parallax: the image moved only {median_flow:.2f} px (median) between "
                        f"the init keyframes (need {p.min_median_flow_px:g}); translate the camera ~10 cm sideways")

    xy1 = camera.unproject(uv1)[:, :2]
    xy2 = camera.unproject(uv2)[:, :2]
    focal = 0.5 * (camera.fx + abs(camera.fy))
    T21, inl = _best_pose(xy1, xy2, focal, p, R21_prior)
    n_inl = int(inl.sum())
    T21[:3, 3] *= baseline_m
    X1 = triangulate(T21, xy1, xy2)
    X2 = X1 @ T21[:3, :3].T + T21[:3, 3]
    ang = parallax_deg(X1, T21)
    with np.errstate(divide="ignore", invalid="ignore"):
        e1 = focal * np.linalg.norm(X1[:, :2] / X1[:, 2:3] - xy1, axis=1)
        e2 = focal * np.linalg.norm(X2[:, :2] / X2[:, 2:3] - xy2, axis=1)
    good = inl & np.isfinite(X1).all(axis=1) & (X1[:, 2] > 0) & (X2[:, 2] > 0)
    good &= (e1 < p.max_reprojection_px) & (e2 < p.max_reprojection_px) & (ang > p.min_point_parallax_deg)
    n_good = int(good.sum())
    med_par = float(np.median(ang[inl & np.isfinite(ang)])) if n_inl else 0.0
    if med_par < p.min_parallax_deg:
        raise InitError("low_parallax", f"too little parallax: median triangulation angle {med_par:.2f} deg "
                        f"(need {p.min_parallax_deg:g}); move the camera further sideways between the init keyframes")
    if n_good < p.min_inliers:
        raise InitError("degenerate", f"only {n_good} points triangulate in front of both cameras "
                        f"({n_inl} inliers): the motion may be a pure rotation")
    return TwoViewResult(T21, X1[good], uv1[good], uv2[good], n_matches, n_inl, med_par, median_flow)

"""Map initialisation from two keyframes: relative pose by the 5-point algorithm, then triangulation.

The mapper (`MapMaker.initialise`) calls `initialise_two_view` with the two
"init" keyframe images (the seed's flow: keyframe 1, move the drone ~10 cm to
the right, keyframe 2). Correspondences come from KLT optical flow between the
two images (forward-backward checked), or from matches the tracker passed.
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

from dataclasses import dataclass

import cv2
import numpy as np

from dronehold.camera import Camera
from dronehold.errors import DroneholdError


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
    crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
    win = (p.klt_window_px, p.klt_window_px)
    fwd, st1, _ = cv2.calcOpticalFlowPyrLK(img1, img2, corners, None, winSize=win, maxLevel=p.klt_levels, criteria=crit)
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
    from dronehold.mapper.ba import BAProblem, BundleAdjuster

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


def initialise_two_view(camera: Camera, img1: np.ndarray | None, img2: np.ndarray | None, baseline_m: float,
                        params: TwoViewParams | None = None,
                        matches: tuple[np.ndarray, np.ndarray] | None = None,
                        corners1: np.ndarray | None = None) -> TwoViewResult:
    """Relative pose and initial points from two views; raises InitError with the reason.
    `corners1`: the pixels of image 1 to track (the mapper passes FAST corners, which
    the tracker's corner-based patch search can find again)."""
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
    E, mask = cv2.findEssentialMat(xy1, xy2, np.eye(3), method=cv2.RANSAC, prob=0.999,
                                   threshold=p.ransac_threshold_px / focal)
    if E is None or E.shape != (3, 3):
        raise InitError("degenerate", "no essential matrix fits the matches (degenerate motion or scene)")
    inl = mask.ravel().astype(bool)
    n_inl = int(inl.sum())
    if n_inl < p.min_inliers or n_inl < p.min_inlier_ratio * n_matches:
        raise InitError("degenerate", f"only {n_inl} of {n_matches} matches fit one relative pose; "
                        "the scene moved or the matches are unreliable")
    _, R, t, pose_mask = cv2.recoverPose(E, xy1[inl], xy2[inl], np.eye(3))
    T21 = np.eye(4)
    T21[:3, :3] = R
    T21[:3, 3] = t.ravel() / max(np.linalg.norm(t), 1e-12) * baseline_m

    X1 = triangulate(T21, xy1, xy2)
    T21 = _refine(T21, X1, xy1, xy2, inl, focal, baseline_m)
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

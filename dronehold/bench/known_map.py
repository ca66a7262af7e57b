"""Maps made from known geometry, for tracker tests, the tracker benchmark and sanity checks.

The tracker normally gets its map from the mapper. To test and measure the
tracker alone, this module builds the same `MapUpdate(reset=True)` the mapper
would send, from keyframe images whose poses and scene depth are known:
FAST corners of each keyframe (strongest by Shi-Tomasi score, spread over the
levels) are lifted to 3-D by a depth function — a ray cast into a simulator
`Scene` (`scene_depth_fn`) or an assumed plane in front of the camera
(`plane_depth_fn`, for real imagery without ground truth).
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from dronehold.config import TrackerSettings
from dronehold.messages import MapUpdate
from dronehold.vision.pyramid import build_pyramid, from_level

# depth_fn(keyframe index, T_map_from_cam, uv0 (N,2)) -> (X_map (N,3), ok (N,))
DepthFn = Callable[[int, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


def scene_depth_fn(scene, camera) -> DepthFn:
    """Ray cast into a `dronehold.sim.scene.Scene` (its world frame is the map frame):
    the nearest surface hit along each pixel's ray."""
    surfaces = list(scene.surfaces)

    def fn(_k: int, T_map_from_cam: np.ndarray, uv0: np.ndarray):
        rays = camera.unproject(uv0) @ T_map_from_cam[:3, :3].T          # (N, 3) map frame
        C = T_map_from_cam[:3, 3]
        best = np.full(len(uv0), np.inf)
        for s in surfaces:
            n = np.cross(s.u, s.v)
            denom = rays @ n
            with np.errstate(divide="ignore", invalid="ignore"):
                lam = ((s.origin - C) @ n) / denom
            P = C + lam[:, None] * rays
            rel = P - s.origin
            su = rel @ s.u / (s.u @ s.u)
            sv = rel @ s.v / (s.v @ s.v)
            hit = np.isfinite(lam) & (lam > 0.03) & (su >= 0) & (su <= 1) & (sv >= 0) & (sv <= 1)
            if not s.two_sided:
                hit &= denom < 0
            best = np.where(hit & (lam < best), lam, best)
        ok = np.isfinite(best)
        return C + np.where(ok, best, 1.0)[:, None] * rays, ok

    return fn


def plane_depth_fn(camera, depth: float) -> DepthFn:
    """Every pixel at `depth` map units in front of its keyframe (a fronto-parallel wall)."""
    def fn(_k: int, T_map_from_cam: np.ndarray, uv0: np.ndarray):
        X_cam = camera.unproject(uv0) * depth
        return X_cam @ T_map_from_cam[:3, :3].T + T_map_from_cam[:3, 3], np.ones(len(uv0), bool)
    return fn


def map_update_from_views(images: list[np.ndarray], poses_map_from_cam: list[np.ndarray], depth_fn: DepthFn, *,
                          levels: int = TrackerSettings.levels, fast_thresholds=TrackerSettings.fast_thresholds,
                          points_per_level=(400, 200, 100, 50),
                          map_id: int = 1, first_point_id: int = 0, world_from_map: list[float] | None = None) -> MapUpdate:
    """A full map (reset=True) with one keyframe per image and its strongest corners as points
    (pyramid levels and FAST thresholds by default the [tracker] settings' defaults)."""
    if len(images) != len(poses_map_from_cam) or not images:
        raise ValueError("need one pose per image and at least one image")
    kfs, ids, xyz, kf_of, lv_of, uv_of = [], [], [], [], [], []
    pid = first_point_id
    for k, (img, T) in enumerate(zip(images, poses_map_from_cam)):
        h, w = img.shape
        kfs.append({"id": k, "T_map_from_cam": [float(v) for v in np.asarray(T).ravel()], "width": w, "height": h,
                    "image": img.tobytes()})
        pyr = build_pyramid(img, levels, fast_thresholds, max_corners_per_level=10 ** 9)
        for L, lvl in enumerate(pyr.levels):
            n = points_per_level[L] if L < len(points_per_level) else 0
            if n <= 0 or len(lvl.corners) == 0:
                continue
            order = np.argsort(-lvl.scores, kind="stable")[:n]
            uv0 = from_level(lvl.corners[order].astype(float), L)
            X, ok = depth_fn(k, np.asarray(T, float), uv0)
            for x, u in zip(X[ok], uv0[ok]):
                ids.append(pid)
                pid += 1
                xyz.extend(float(c) for c in x)
                kf_of.append(k)
                lv_of.append(L)
                uv_of.extend(float(c) for c in u)
    return MapUpdate(map_id=map_id, version=1, reset=True, keyframes=kfs, point_ids=ids, point_xyz=xyz,
                     point_keyframe=kf_of, point_level=lv_of, point_uv=uv_of,
                     world_from_map=list(world_from_map) if world_from_map else [])

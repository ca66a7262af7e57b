"""New map points for a keyframe by epipolar search in a neighbouring keyframe.

Called by `MapMaker` for each new keyframe (and right after two-view
initialisation, to seed points on every pyramid level). For every FAST corner of
the new keyframe that is not near a point the keyframe already observes, the
corner's ray is cut to the scene's depth range [d_min, d_max]; its two ends
projected into the reference keyframe give an epipolar segment. Reference FAST
corners on the same pyramid level within `line_tolerance_px` of the segment are
compared by zero-mean SSD of 8x8 patches (`dronehold.vision.patch`), the best
is refined to sub-pixel and the pair triangulated; a point survives when it is
in front of both cameras, inside the depth range, with enough triangulation
angle and a small reprojection error.

The segment test works in undistorted normalised coordinates (reference corners
undistorted once), so the lens distortion does not bend the epipolar line.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dronehold.camera import Camera
from dronehold.config import TrackerSettings
from dronehold.mapper.map import MapKeyframe
from dronehold.vision.twoview import parallax_deg, triangulate
from dronehold.vision.patch import PATCH_SIZE, extract_patches, refine_subpixel, warp_patches, zmssd
from dronehold.vision.pyramid import from_level, to_level


@dataclass
class EpipolarParams:
    max_candidates_per_level: int = 300     # corners of the new keyframe tried per level
    line_tolerance_px: float = 1.5          # distance from the epipolar segment, level pixels
    max_ssd_per_pixel: float = TrackerSettings.max_ssd_per_pixel   # zero-mean SSD acceptance (the tracker's setting)
    ambiguity_ratio: float = 0.85           # best must beat the best distinct rival by this factor
    exclusion_radius_px: float = 4.0        # level pixels around points already in the keyframe
    min_parallax_deg: float = 1.0
    max_reprojection_px: float = 1.5        # level-0 pixels, after triangulation
    levels: tuple[int, ...] = (0, 1, 2, 3)


@dataclass
class NewPoints:
    xyz: np.ndarray         # (N,3) map frame
    level: np.ndarray       # (N,)
    uv_new: np.ndarray      # (N,2) level-0 pixels in the new keyframe (the patch source)
    uv_ref: np.ndarray      # (N,2) level-0 pixels in the reference keyframe
    n_candidates: int = 0   # corners tried

    def __len__(self) -> int:
        return len(self.xyz)


def _empty() -> NewPoints:
    return NewPoints(np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros((0, 2)))


def corner_scores(kf: MapKeyframe, level: int) -> np.ndarray:
    lv = kf.pyramid.levels[level]
    return lv.scores if len(lv.scores) == len(lv.corners) and np.any(lv.scores) else np.zeros(len(lv.corners))


def search_new_points(camera: Camera, kf_new: MapKeyframe, kf_ref: MapKeyframe, depth_min: float, depth_max: float,
                      existing_uv_new: np.ndarray | None = None, params: EpipolarParams | None = None,
                      existing_level_new: np.ndarray | None = None) -> NewPoints:
    """Triangulated new points of `kf_new` matched along epipolar segments in `kf_ref`."""
    p = params or EpipolarParams()
    T_ref_from_new = kf_ref.T_cam_from_map @ kf_new.T_map_from_cam
    R, t = T_ref_from_new[:3, :3], T_ref_from_new[:3, 3]
    focal = 0.5 * (camera.fx + abs(camera.fy))
    existing = np.zeros((0, 2)) if existing_uv_new is None else np.asarray(existing_uv_new, float).reshape(-1, 2)
    # a point excludes new ones on its own level only: the same corner may be mapped
    # once per level, as the tracker's coarse stage needs coarse-level points
    existing_level = (np.zeros(len(existing), np.int64) if existing_level_new is None
                      else np.asarray(existing_level_new, np.int64).reshape(-1))
    out = []
    n_tried = 0
    for L in p.levels:
        if L >= len(kf_new.pyramid) or L >= len(kf_ref.pyramid):
            continue
        scale = 2.0 ** L
        cn = kf_new.pyramid.levels[L].corners.astype(float)
        cr = kf_ref.pyramid.levels[L].corners.astype(float)
        if len(cn) == 0 or len(cr) == 0:
            continue
        # skip corners where the keyframe already has a point on this level
        if np.any(existing_level == L):
            ex_L = to_level(existing[existing_level == L], L)
            # per coordinate: a reduction over a length-2 axis is slow in numpy
            dx = cn[:, 0, None] - ex_L[None, :, 0]
            dy = cn[:, 1, None] - ex_L[None, :, 1]
            cn = cn[~(dx * dx + dy * dy <= p.exclusion_radius_px ** 2).any(axis=1)]
        if len(cn) > p.max_candidates_per_level:
            # spread the tries over the image instead of taking the first in raster order
            step = len(cn) / p.max_candidates_per_level
            cn = cn[(np.arange(p.max_candidates_per_level) * step).astype(int)]
        if len(cn) == 0:
            continue
        n_tried += len(cn)
        ray_new = camera.unproject(from_level(cn, L))                   # (N,3) z = 1
        ref_xy = camera.unproject(from_level(cr, L))[:, :2]             # (M,2)
        A = (ray_new * depth_min) @ R.T + t
        B = (ray_new * depth_max) @ R.T + t
        okz = (A[:, 2] > 1e-6) & (B[:, 2] > 1e-6)
        a = A[:, :2] / np.where(okz, A[:, 2], 1.0)[:, None]
        b = B[:, :2] / np.where(okz, B[:, 2], 1.0)[:, None]
        # distance of every reference corner to every segment (N, M), per coordinate
        # (no (N, M, 2) temporaries, no square root: compared squared, in normalised units)
        sx, sy = b[:, 0] - a[:, 0], b[:, 1] - a[:, 1]
        seg_len2 = np.maximum(sx * sx + sy * sy, 1e-18)
        rx = ref_xy[None, :, 0] - a[:, 0, None]
        ry = ref_xy[None, :, 1] - a[:, 1, None]
        s = np.clip((rx * sx[:, None] + ry * sy[:, None]) / seg_len2[:, None], 0.0, 1.0)
        rx -= s * sx[:, None]
        ry -= s * sy[:, None]
        tol = p.line_tolerance_px * scale / focal                         # normalised units
        near = (rx * rx + ry * ry < tol * tol) & okz[:, None]
        ci, ri = np.nonzero(near)
        if len(ci) == 0:
            continue
        img_new = kf_new.pyramid.levels[L].image
        img_ref = kf_ref.pyramid.levels[L].image
        pn = extract_patches(img_new, cn.astype(np.int64))
        pr = extract_patches(img_ref, cr.astype(np.int64))
        ssd = zmssd(pn[ci], pr[ri])
        # best and best distinct rival per candidate
        order = np.lexsort((ssd, ci))
        ci, ri, ssd = ci[order], ri[order], ssd[order]
        first = np.r_[True, ci[1:] != ci[:-1]]
        best_idx = np.flatnonzero(first)
        ok = np.ones(len(best_idx), bool)
        max_ssd = p.max_ssd_per_pixel * PATCH_SIZE * PATCH_SIZE
        ok &= ssd[best_idx] < max_ssd
        # the best distinct rival: the lowest score of the group's other corners more
        # than 3 px from the best one (groups are contiguous and sorted by score)
        group = np.cumsum(first) - 1
        d_best = np.linalg.norm(cr[ri] - cr[ri[best_idx]][group], axis=1)
        rival_ssd = np.where(~first & (d_best > 3.0), ssd, np.inf)
        best_rival = np.minimum.reduceat(rival_ssd, best_idx)
        ok &= ~(ssd[best_idx] > p.ambiguity_ratio * best_rival)
        cand = ci[best_idx][ok]
        match = ri[best_idx][ok]
        if len(cand) == 0:
            continue
        # sub-pixel position of the new keyframe's patch in the reference image
        templates = warp_patches(img_new, cn[cand], np.broadcast_to(np.eye(2), (len(cand), 2, 2)), border=1)
        pos, ok_ref, _ = refine_subpixel(img_ref, templates, cr[match], max_shift_px=2.0)
        cand, pos = cand[ok_ref], pos[ok_ref]
        if len(cand) == 0:
            continue
        uv_new = from_level(cn[cand], L)
        uv_ref = from_level(pos.astype(float), L)
        xy_new = camera.unproject(uv_new)[:, :2]
        xy_ref = camera.unproject(uv_ref)[:, :2]
        X_new = triangulate(T_ref_from_new, xy_new, xy_ref)
        X_ref = X_new @ R.T + t
        with np.errstate(divide="ignore", invalid="ignore"):
            e1 = focal * np.linalg.norm(X_new[:, :2] / X_new[:, 2:3] - xy_new, axis=1)
            e2 = focal * np.linalg.norm(X_ref[:, :2] / X_ref[:, 2:3] - xy_ref, axis=1)
            ang = parallax_deg(X_new, T_ref_from_new)
        good = np.isfinite(X_new).all(axis=1) & (X_new[:, 2] > depth_min * 0.8) & (X_new[:, 2] < depth_max * 1.25)
        good &= (X_ref[:, 2] > 0) & (e1 < p.max_reprojection_px * scale) & (e2 < p.max_reprojection_px * scale)
        good &= ang > p.min_parallax_deg
        if not good.any():
            continue
        X_map = X_new[good] @ kf_new.T_map_from_cam[:3, :3].T + kf_new.T_map_from_cam[:3, 3]
        out.append(NewPoints(X_map, np.full(int(good.sum()), L, np.int64), uv_new[good], uv_ref[good]))
    if not out:
        r = _empty()
        r.n_candidates = n_tried
        return r
    return NewPoints(np.concatenate([o.xyz for o in out]), np.concatenate([o.level for o in out]),
                     np.concatenate([o.uv_new for o in out]), np.concatenate([o.uv_ref for o in out]), n_tried)


def depth_range(median_depth: float, spread: float) -> tuple[float, float]:
    """Search depth range around a keyframe's scene depth: generous, since new
    structure may lie well in front of or behind what is mapped already."""
    d_min = max(0.25 * median_depth, median_depth - 4.0 * spread, 1e-3)
    d_max = max(4.0 * median_depth, median_depth + 4.0 * spread)
    return d_min, d_max


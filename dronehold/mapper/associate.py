"""Re-finding existing map points in a new keyframe (data association for bundle adjustment).

The tracker sends a keyframe with its pose but not its matches, so `MapMaker`
projects the map points near the new keyframe into it and searches each by its
reference patch: the source keyframe's 8x8 patch at the point's pyramid level,
warped by the affine change between the two views (`patch_plane_steps`,
`affine_warps`), scored by zero-mean SSD at every integer position within
`radius_px` of the prediction (the keyframe pose comes from the tracker, so the
prediction is close; a point need not lie on one of this keyframe's FAST
corners), then refined to sub-pixel. The
found positions become observations, which is what ties keyframes together in
bundle adjustment.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dronehold.camera import Camera
from dronehold.mapper.map import Map, MapKeyframe
from dronehold.vision.patch import PATCH_SIZE, affine_warps, patch_plane_steps, refine_subpixel, warp_patches
from dronehold.vision.pyramid import from_level, to_level


@dataclass
class AssociationParams:
    radius_px: float = 4.0              # search radius around the prediction, level pixels (the tracker pose is close)
    max_ssd_per_pixel: float = 500.0
    border_px: float = 6.0              # predictions closer than this to the border are skipped (level pixels)


@dataclass
class Found:
    point_ids: np.ndarray   # (N,) found points
    uv: np.ndarray          # (N,2) level-0 pixels in the keyframe
    level: np.ndarray       # (N,)
    missed_ids: np.ndarray  # predicted inside the image but not found


def find_points(camera: Camera, m: Map, kf: MapKeyframe, point_ids: list[int],
                params: AssociationParams | None = None) -> Found:
    p = params or AssociationParams()
    ids = np.array([i for i in point_ids if kf.id not in m.points[i].obs], np.int64)
    empty = Found(np.zeros(0, np.int64), np.zeros((0, 2)), np.zeros(0, np.int64), np.zeros(0, np.int64))
    if len(ids) == 0:
        return empty
    pts = [m.points[i] for i in ids]
    X = np.array([q.xyz for q in pts])
    T = kf.T_cam_from_map
    Xc = X @ T[:3, :3].T + T[:3, 3]
    front = Xc[:, 2] > 1e-6
    uv = np.full((len(ids), 2), np.nan)
    uv[front] = camera.project(Xc[front])
    levels = np.array([q.level for q in pts], np.int64)
    found_ids, found_uv, found_lv, missed = [], [], [], []
    for L in np.unique(levels):
        if L >= len(kf.pyramid):
            continue
        img = kf.pyramid.levels[L].image
        h, w = img.shape
        sel = np.flatnonzero((levels == L) & front)
        if len(sel) == 0:
            continue
        pred = to_level(uv[sel], int(L))
        inside = (pred[:, 0] > p.border_px) & (pred[:, 1] > p.border_px) & (pred[:, 0] < w - 1 - p.border_px) & (pred[:, 1] < h - 1 - p.border_px)
        sel, pred = sel[inside], pred[inside]
        if len(sel) == 0:
            continue
        # reference patches warped into this keyframe's view
        warps = np.empty((len(sel), 2, 2))
        templates = np.empty((len(sel), PATCH_SIZE + 2, PATCH_SIZE + 2), np.float32)
        src_of = np.array([pts[i].source_kf for i in sel], np.int64)
        uv_of = np.array([pts[i].uv for i in sel], float)
        for src in np.unique(src_of):
            group = np.flatnonzero(src_of == src)
            skf = m.keyframes[int(src)]
            uv_src = uv_of[group]
            du, dv = patch_plane_steps(camera, uv_src, skf.T_map_from_cam, X[sel[group]])
            A = affine_warps(camera, T, X[sel[group]], du, dv)               # source -> this keyframe
            det = np.linalg.det(A)
            A_inv = np.linalg.inv(np.where(np.abs(det)[:, None, None] > 1e-9, A, np.eye(2)))
            warps[group] = A_inv
            templates[group] = warp_patches(skf.pyramid.levels[L].image, to_level(uv_src, int(L)), A_inv, border=1)
        tmpl_inner = templates[:, 1:-1, 1:-1].reshape(len(sel), -1)
        # dense search: every integer position within the radius of the prediction
        # (map points need not sit on this keyframe's FAST corners)
        r = int(np.ceil(p.radius_px))
        g = np.arange(-r, r + 1)
        gx, gy = np.meshgrid(g, g)
        inside_r = gx ** 2 + gy ** 2 <= p.radius_px ** 2
        grid = np.stack([gx[inside_r], gy[inside_r]], axis=-1)                 # (G,2)
        centres = np.round(pred).astype(np.int64)[:, None, :] + grid[None]     # (N,G,2)
        half = PATCH_SIZE // 2
        centres[..., 0] = np.clip(centres[..., 0], half, w - half)
        centres[..., 1] = np.clip(centres[..., 1], half, h - half)
        o = np.arange(-half, half)
        idx = (centres[..., 1, None, None] + o[None, None, :, None]) * w + (centres[..., 0, None, None] + o[None, None, None, :])
        cand = img.reshape(-1)[idx.reshape(len(sel), len(grid), -1)].astype(np.float32)   # (N,G,64)
        cand -= cand.mean(axis=-1, keepdims=True)
        t0 = tmpl_inner - tmpl_inner.mean(axis=-1, keepdims=True)
        ssd = ((cand - t0[:, None, :]) ** 2).sum(-1)                              # (N,G)
        k_best = np.argmin(ssd, axis=1)
        max_ssd = p.max_ssd_per_pixel * PATCH_SIZE * PATCH_SIZE
        ok_best = ssd[np.arange(len(sel)), k_best] < max_ssd
        best_pos = centres[np.arange(len(sel)), k_best].astype(float)
        best = np.where(ok_best, 0, -1)
        has = best >= 0
        missed.extend(ids[sel[~has]].tolist())
        if not has.any():
            continue
        pos, ok, final = refine_subpixel(img, templates[has], best_pos[has], max_shift_px=1.5)
        ok &= final < max_ssd
        sel_has = sel[has]
        missed.extend(ids[sel_has[~ok]].tolist())
        found_ids.extend(ids[sel_has[ok]].tolist())
        found_uv.append(from_level(pos[ok].astype(float), int(L)))
        found_lv.extend([int(L)] * int(ok.sum()))
    if not found_ids:
        return Found(empty.point_ids, empty.uv, empty.level, np.array(missed, np.int64))
    return Found(np.array(found_ids, np.int64), np.concatenate(found_uv), np.array(found_lv, np.int64),
                 np.array(missed, np.int64))

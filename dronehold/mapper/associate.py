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
from dronehold.config import TrackerSettings
from dronehold.mapper.map import Map, MapKeyframe
from dronehold.vision.patch import PATCH_SIZE, affine_warps, patch_plane_steps, refine_subpixel, warp_patches
from dronehold.vision.pyramid import from_level, to_level


@dataclass
class AssociationParams:
    radius_px: float = 4.0              # search radius around the prediction, level pixels (the tracker pose is close)
    max_ssd_per_pixel: float = TrackerSettings.max_ssd_per_pixel   # the setting's default (the mapper passes the setting)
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
    # only points predicted inside the image are searched: one just in front of the camera
    # plane projects ~1e23 px away, and its patch warp overflows to NaN
    front &= camera.in_image(uv)
    levels = np.array([q.level for q in pts], np.int64)
    src_of = np.array([q.source_kf for q in pts], np.int64)
    uv_of = np.array([q.uv for q in pts], float)
    # affine warps source -> this keyframe, for every point at once (one batched
    # unprojection instead of one per source keyframe and level)
    A_inv = np.tile(np.eye(2), (len(ids), 1, 1))
    f_idx = np.flatnonzero(front)
    if len(f_idx):
        T_src = np.array([m.keyframes[int(k)].T_map_from_cam for k in src_of[f_idx]])
        du, dv = patch_plane_steps(camera, uv_of[f_idx], T_src, X[f_idx])
        A = affine_warps(camera, T, X[f_idx], du, dv)
        det = np.linalg.det(A)
        A_inv[f_idx] = np.linalg.inv(np.where(np.abs(det)[:, None, None] > 1e-9, A, np.eye(2)))
    max_ssd = p.max_ssd_per_pixel * PATCH_SIZE * PATCH_SIZE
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
        templates = np.empty((len(sel), PATCH_SIZE + 2, PATCH_SIZE + 2), np.float32)
        for src in np.unique(src_of[sel]):
            group = np.flatnonzero(src_of[sel] == src)
            skf = m.keyframes[int(src)]
            templates[group] = warp_patches(skf.pyramid.levels[L].image, to_level(uv_of[sel[group]], int(L)),
                                            A_inv[sel[group]], border=1)
        ssd, best_pos = _window_search(img, templates[:, 1:-1, 1:-1], pred, p.radius_px)
        has = ssd < max_ssd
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


def _window_search(img: np.ndarray, templates: np.ndarray, pred: np.ndarray, radius_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Dense zero-mean SSD search: for each template (N, S, S), every integer patch
    centre within radius_px of the prediction (map points need not sit on this
    keyframe's FAST corners). Returns the best score (N,) and its centre (N, 2).

    One (2r + S)^2 window per point instead of an S x S patch per candidate position
    (1/12 of the pixels for r = 4), with ZMSSD = sum (c - t0)^2 - (sum c)^2 / S^2
    (t0 the zero-mean template): the window sums come from its integral image and
    the cross term from a strided view of the window."""
    S = templates.shape[-1]
    half = S // 2
    h, w = img.shape
    r = int(np.ceil(radius_px))
    W = 2 * r + S
    centre = np.round(pred).astype(np.int64)
    # window top-left so that its candidate centres are centre - r .. centre + r, kept
    # inside the image (a clipped window still holds the in-image candidates)
    x0 = np.clip(centre[:, 0] - r - half, 0, w - W)
    y0 = np.clip(centre[:, 1] - r - half, 0, h - W)
    windows = np.lib.stride_tricks.sliding_window_view(img, (W, W))[y0, x0].astype(np.float64)   # (N,W,W)
    t0 = templates.reshape(len(templates), -1).astype(np.float64)
    t0 = (t0 - t0.mean(axis=1, keepdims=True)).reshape(-1, S, S)
    n_pos = W - S + 1
    ii = np.zeros((len(windows), W + 1, W + 1))
    ii[:, 1:, 1:] = windows.cumsum(1).cumsum(2)
    ii2 = np.zeros((len(windows), W + 1, W + 1))
    ii2[:, 1:, 1:] = (windows * windows).cumsum(1).cumsum(2)

    def box(a):
        return a[:, S:, S:] - a[:, :n_pos, S:] - a[:, S:, :n_pos] + a[:, :n_pos, :n_pos]

    sum_c, sum_c2 = box(ii), box(ii2)                                          # (N, n_pos, n_pos)
    views = np.lib.stride_tricks.sliding_window_view(windows, (S, S), axis=(1, 2))   # (N, n_pos, n_pos, S, S)
    cross = np.einsum("nabij,nij->nab", views, t0)
    ssd = sum_c2 - 2.0 * cross + (t0 * t0).sum(axis=(1, 2))[:, None, None] - sum_c * sum_c / (S * S)
    # only candidate centres within the radius of the prediction
    cy = y0[:, None] + half + np.arange(n_pos)[None, :]                        # (N, n_pos) centre rows
    cx = x0[:, None] + half + np.arange(n_pos)[None, :]
    d2 = (cy - centre[:, 1:2])[:, :, None] ** 2 + (cx - centre[:, 0:1])[:, None, :] ** 2
    ssd = np.where(d2 <= radius_px ** 2, ssd, np.inf).reshape(len(windows), -1)
    k = np.argmin(ssd, axis=1)
    best = ssd[np.arange(len(windows)), k]
    pos = np.stack([cx[np.arange(len(windows)), k % n_pos], cy[np.arange(len(windows)), k // n_pos]], axis=1).astype(float)
    return best, pos

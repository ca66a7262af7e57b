"""8x8 image patches: extraction, affine warping, zero-mean SSD, sub-pixel refinement.

A map point carries a reference patch from its source keyframe. To find it in a
new frame, the tracker warps that patch by the local affine change between the
two views (`affine_warps`), scores it by zero-mean SSD against patches at FAST
corners near the predicted position (`extract_patches`, `zmssd`), then refines
the best match to sub-pixel accuracy (`refine_subpixel`). The mapper uses the
same functions for the epipolar search of new points.

Patch geometry: a patch of size S holds the samples at integer offsets
o = -S/2 .. S/2-1 (x and y) from its centre; `border` adds rings around that
(used for template gradients). Everything is vectorised over N patches; images
are 2-D uint8 or float32 arrays; positions are (x, y) pixels.
"""

from __future__ import annotations

import cv2
import numpy as np

from dronehold.errors import DroneholdError

PATCH_SIZE = 8
REMAP_MAX_ROWS = 32000      # cv2.remap needs fewer than SHRT_MAX output rows


def patch_offsets(size: int = PATCH_SIZE, border: int = 0) -> np.ndarray:
    """(K, K, 2) float offsets (x, y) of a patch's samples, K = size + 2*border."""
    r = np.arange(-size // 2 - border, size // 2 + border, dtype=np.float32)
    ox, oy = np.meshgrid(r, r)
    return np.stack([ox, oy], axis=-1)


def extract_patches(image: np.ndarray, centres: np.ndarray, size: int = PATCH_SIZE) -> np.ndarray:
    """(N, size*size) float32 patches at integer centres (N, 2) x, y, which must be at
    least size/2 + 1 pixels inside the image (FAST corners from `pyramid` are)."""
    c = np.asarray(centres, np.int64)
    if len(c) == 0:
        return np.zeros((0, size * size), np.float32)
    h, w = image.shape
    half = size // 2
    if c[:, 0].min() < half or c[:, 1].min() < half or c[:, 0].max() > w - half or c[:, 1].max() > h - half:
        raise DroneholdError("patch centre too close to the image border")
    # a view of every size x size window (no copy); indexing it by the windows' top-left
    # corners copies whole patches (2x faster than gathering flat pixel indices)
    windows = np.lib.stride_tricks.sliding_window_view(image, (size, size))
    return windows[c[:, 1] - half, c[:, 0] - half].reshape(len(c), size * size).astype(np.float32)


def warp_patches(image: np.ndarray, centres: np.ndarray, warps: np.ndarray, size: int = PATCH_SIZE,
                 border: int = 0) -> np.ndarray:
    """(N, K, K) float32 patches sampled from `image` at centre + warp @ o for each
    patch offset o (K = size + 2*border). warps (N, 2, 2) map patch offsets to
    image-pixel displacements (identity = a plain sub-pixel extraction)."""
    c = np.asarray(centres, np.float32).reshape(-1, 2)
    A = np.asarray(warps, np.float32).reshape(-1, 2, 2)
    if len(c) != len(A):
        raise DroneholdError(f"{len(c)} centres but {len(A)} warps")
    k = size + 2 * border
    if len(c) == 0:
        return np.zeros((0, k, k), np.float32)
    o = _offsets_flat(size, border)                              # (K*K, 2)
    # sample positions written out per warp entry (an einsum over (N, 2, 2) x (K, K, 2)
    # cost ~15x more), one remap row per patch as in `sample_patches`
    mx = c[:, 0, None] + A[:, 0, 0, None] * o[None, :, 0] + A[:, 0, 1, None] * o[None, :, 1]
    my = c[:, 1, None] + A[:, 1, 0, None] * o[None, :, 0] + A[:, 1, 1, None] * o[None, :, 1]
    return _remap_rows(image, mx, my).reshape(len(c), k, k)


def zero_mean(patches: np.ndarray) -> np.ndarray:
    """Patches (..., P) minus their mean over the last axis."""
    p = np.asarray(patches, np.float32)
    return p - p.mean(axis=-1, keepdims=True)


def zmssd(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Zero-mean sum of squared differences between patches (..., P) (flattened);
    invariant to a brightness offset between the two."""
    a = np.asarray(a, np.float32)
    b = np.asarray(b, np.float32)
    a = a.reshape(a.shape[0], -1) if a.ndim > 2 else a
    b = b.reshape(b.shape[0], -1) if b.ndim > 2 else b
    d = zero_mean(a) - zero_mean(b)
    return (d * d).sum(axis=-1)


def sample_patches(image: np.ndarray, centres: np.ndarray, size: int = PATCH_SIZE) -> np.ndarray:
    """(N, size*size) unwarped float32 patches at float centres (bilinear; cv2.remap on
    a float image is exact bilinear and several times faster than numpy gathers).
    Samples outside the image repeat the border."""
    c = np.asarray(centres, np.float32).reshape(-1, 2)
    n = len(c)
    if n == 0:
        return np.zeros((0, size * size), np.float32)
    o = _offsets_flat(size)
    return _remap_rows(image, c[:, 0, None] + o[None, :, 0], c[:, 1, None] + o[None, :, 1])


def _remap_rows(image: np.ndarray, mx: np.ndarray, my: np.ndarray) -> np.ndarray:
    """Bilinear samples of `image` at float32 maps (N, P), one map row per patch:
    remap's cost is mostly per output row, so (N, S*S) maps sample ~3x faster than
    (N*S, S); rows are limited to < 32767 per call. Outside the image the border repeats."""
    img = image if image.dtype == np.float32 else image.astype(np.float32)
    n = len(mx)
    if n < REMAP_MAX_ROWS:
        return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return np.concatenate([cv2.remap(img, mx[i:i + REMAP_MAX_ROWS], my[i:i + REMAP_MAX_ROWS], cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE) for i in range(0, n, REMAP_MAX_ROWS)])


_OFFSETS: dict[tuple[int, int], np.ndarray] = {}


def _offsets_flat(size: int, border: int = 0) -> np.ndarray:
    if (size, border) not in _OFFSETS:
        _OFFSETS[size, border] = patch_offsets(size, border).reshape(-1, 2)
    return _OFFSETS[size, border]


def refinement_rows(templates: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What `refine_subpixel` precomputes per template (N, S+2, S+2), for callers that
    keep templates across frames and would otherwise redo it every call:
    (W (N, 4, S*S) float32 rows [K_x, K_y, zero-mean template t, ones], K t (N, 2),
    |t|^2 (N,)). K = H^-1 G, the Gauss-Newton step rows of the template gradients."""
    T = np.asarray(templates, np.float32)
    if T.ndim != 3 or T.shape[1] != T.shape[2] or T.shape[1] < 4:
        raise DroneholdError(f"templates must be (N, S+2, S+2), got {T.shape}")
    n = len(T)
    size = T.shape[1] - 2
    inner = zero_mean(T[:, 1:-1, 1:-1].reshape(n, -1))
    # gradients of the zero-mean template = zero-mean gradients
    gx = zero_mean((0.5 * (T[:, 1:-1, 2:] - T[:, 1:-1, :-2])).reshape(n, -1))
    gy = zero_mean((0.5 * (T[:, 2:, 1:-1] - T[:, :-2, 1:-1])).reshape(n, -1))
    hxx = np.einsum("np,np->n", gx, gx) + 1e-3
    hyy = np.einsum("np,np->n", gy, gy) + 1e-3
    hxy = np.einsum("np,np->n", gx, gy)
    det = hxx * hyy - hxy * hxy
    W = np.empty((n, 4, size * size), np.float32)
    W[:, 0] = (hyy[:, None] * gx - hxy[:, None] * gy) / det[:, None]
    W[:, 1] = (hxx[:, None] * gy - hxy[:, None] * gx) / det[:, None]
    W[:, 2] = inner
    W[:, 3] = 1.0
    return W, np.einsum("nkp,np->nk", W[:, :2], inner), np.einsum("np,np->n", inner, inner)


def refine_subpixel(image: np.ndarray, templates: np.ndarray | None, start: np.ndarray, iterations: int = 6,
                    max_shift_px: float = 3.0, start_patches: np.ndarray | None = None,
                    rows: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sub-pixel positions of templates near `start` (N, 2), by Gauss-Newton on the
    translation that minimises the zero-mean SSD (a brightness offset drops out by
    working with zero-mean residuals). Inverse-compositional style: the template's own
    gradients, so the 2x2 normal matrix is fixed per template. Patches that have
    converged (step < 0.05 px) stop iterating.

    templates: (N, S+2, S+2) patches with a one-pixel border (`warp_patches(...,
    border=1)`), or None when rows are given; rows: their `refinement_rows`,
    when the caller keeps them.
    start_patches: the image patches (N, S*S) already extracted at `start` (e.g.
    at FAST corners), which saves the first sampling. Returns
    (positions (N, 2), ok (N,) bool — converged and moved less than max_shift_px,
    zmssd (N,) at the last evaluated position, within the final < 0.05 px step of
    the returned one)."""
    start = np.asarray(start, np.float32).reshape(-1, 2)
    if rows is None:
        if templates is None:
            raise DroneholdError("refine_subpixel needs templates or their refinement rows")
        if len(templates) == 0:
            return start.copy(), np.zeros(0, bool), np.zeros(0, np.float32)
        rows = refinement_rows(templates)                # checks the templates' shape
    # Everything an iteration needs is a dot product of the raw image samples s with a
    # fixed per-template row (the rows are zero-mean, so the samples' mean drops out):
    #   step  = -H^-1 G (zm(s) - t) = -(K s) + K t,   K = H^-1 G
    #   zmssd = |s|^2 - (1.s)^2 / P - 2 t.s + |t|^2
    # one batched (N, 4, P) x (N, P) product per iteration instead of a dozen passes.
    W, k_t, e_t = rows
    n, P = len(W), int(W.shape[-1])
    size = int(round(P ** 0.5))
    if n == 0:
        return start.copy(), np.zeros(0, bool), np.zeros(0, np.float32)
    if len(start) != n:
        raise DroneholdError(f"{n} templates but {len(start)} start positions")
    if size * size != P or W.shape != (n, 4, P) or k_t.shape != (n, 2) or e_t.shape != (n,):
        raise DroneholdError(f"refinement rows do not fit {n} templates of {size}x{size}")
    image = image if image.dtype == np.float32 else image.astype(np.float32)
    pos = start.copy()
    last_step = np.full(n, np.inf, np.float32)
    ssd = np.full(n, np.inf, np.float32)
    # working set: the still-iterating patches; arrays are compacted only when it has
    # shrunk noticeably (fancy-indexing (N, 4, P) every iteration would cost more than
    # iterating a few converged patches along)
    work = np.arange(n)
    Ww, ktw, etw = W, k_t, e_t
    live = np.ones(n, bool)
    for it in range(iterations):
        if not live.any():
            break
        if live.sum() < 0.6 * len(work):
            keep = np.flatnonzero(live)
            work, Ww, ktw, etw = work[keep], Ww[keep], ktw[keep], etw[keep]
            live = np.ones(len(work), bool)
        if it == 0 and start_patches is not None:
            sp = np.asarray(start_patches, np.float32).reshape(n, -1)
        else:
            sp = sample_patches(image, pos[work], size)
        d = np.einsum("nkp,np->nk", Ww, sp)                   # (M, 4): K s, t.s, 1.s
        ss = np.einsum("np,np->n", sp, sp)
        cur = ss - d[:, 3] * d[:, 3] / P - 2.0 * d[:, 2] + etw
        step = ktw - d[:, :2]                                 # (M, 2)
        lw = np.flatnonzero(live)
        idx = work[lw]
        ssd[idx] = np.maximum(cur[lw], 0.0)
        step = step[lw]
        pos[idx] += step
        mag = _max_abs(step)
        last_step[idx] = mag
        moving = (mag >= 0.05) & (_max_abs(pos[idx] - start[idx]) <= max_shift_px + 1.0)
        live[lw[~moving]] = False
    h, w = image.shape
    inside = (pos[:, 0] >= size / 2) & (pos[:, 1] >= size / 2) & (pos[:, 0] <= w - 2 - size / 2) & (pos[:, 1] <= h - 2 - size / 2)
    ok = (last_step < 0.1) & (_max_abs(pos - start) <= max_shift_px) & inside
    return pos, ok, ssd


def _max_abs(v: np.ndarray) -> np.ndarray:
    """max(|x|, |y|) per row of (M, 2): two element-wise calls, several times faster
    than numpy's axis-1 reduction over two columns."""
    return np.maximum(np.abs(v[:, 0]), np.abs(v[:, 1]))


def patch_plane_steps(camera, uv_src: np.ndarray, T_map_from_src: np.ndarray, X_map: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The map-frame displacement of one source-keyframe pixel step in u and in v on
    each point's patch plane (assumed facing the source camera): (dX_du, dX_dv),
    each (N, 3). Constant while the source keyframe does not move, so the map
    replica computes it once per point. T_map_from_src is (4, 4) or (N, 4, 4)."""
    uv = np.asarray(uv_src, float).reshape(-1, 2)
    X = np.asarray(X_map, float).reshape(-1, 3)
    T = np.asarray(T_map_from_src, float)
    T = np.broadcast_to(T, (len(uv), 4, 4)) if T.ndim == 2 else T
    R, C = T[:, :3, :3], T[:, :3, 3]
    normal = X - C
    normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-12
    steps = []
    for du in ((1.0, 0.0), (0.0, 1.0)):
        ray_src = camera.unproject(uv + np.array(du))                 # (N, 3), z = 1
        d = np.einsum("nij,nj->ni", R, ray_src)
        lam = np.einsum("ni,ni->n", normal, X - C) / np.einsum("ni,ni->n", normal, d)
        steps.append(C + lam[:, None] * d - X)
    return steps[0], steps[1]


def affine_warps(camera, T_cam_from_map: np.ndarray, X_map: np.ndarray, dX_du: np.ndarray, dX_dv: np.ndarray) -> np.ndarray:
    """(N, 2, 2) matrices mapping a source-keyframe level-0 pixel displacement to the
    current image's level-0 pixel displacement (columns: images of the u and v steps)."""
    R, t = T_cam_from_map[:3, :3], T_cam_from_map[:3, 3]
    Xc = X_map @ R.T + t
    p0 = camera.project(Xc)
    pu = camera.project(Xc + dX_du @ R.T)
    pv = camera.project(Xc + dX_dv @ R.T)
    return np.stack([pu - p0, pv - p0], axis=-1)

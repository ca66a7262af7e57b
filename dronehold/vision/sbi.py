"""Small blurry images: a frame shrunk and blurred, and the camera rotation between two of them.

PTAM keeps such a thumbnail of every keyframe for its relocaliser and aligns the
previous frame's with the current one to predict fast rotations. Here one
`SmallBlurryImage` per frame holds two sizes: the fine one (SBI_WIDTH pixels wide)
and the coarse one (half of it). `align` finds the 2-D Euclidean image motion
(shift + in-plane rotation) between two by ECC, coarse to fine (the coarse
level takes jumps of a quarter of the image; the blur is what lets a ~1 px
basin reach that far), and `rotation_between` turns that image motion into the
3-D camera rotation that explains it best (rays through a grid of pixels before
and after the warp, aligned by Kabsch). A failed or implausible alignment gives
None, never a guess. Costs ~0.1 ms per thumbnail and ~0.5 ms per alignment.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

SBI_WIDTH = 80              # fine thumbnail width (PTAM: the coarsest pyramid level of 640x480)
SBI_BLUR_SIGMA = 1.5        # thumbnail pixels, on each size
MIN_TEXTURE_STD = 2.0       # grey levels: below this the thumbnail is flat (covered lens, black frame)
ECC_ITERATIONS = 40
ECC_FINE_ITERATIONS = 10   # from the coarse level's answer a few steps suffice
ECC_EPS = 1e-4
MIN_ECC_CORRELATION = 0.6   # normalised correlation after alignment: below it the views are not the same scene
GRID = 4                    # GRID x GRID rays turn the 2-D warp into a 3-D rotation


@dataclass
class SmallBlurryImage:
    fine: np.ndarray         # (h, SBI_WIDTH) float32, blurred, zero-mean
    coarse: np.ndarray       # (h/2, SBI_WIDTH/2) float32, blurred, zero-mean
    px_per_fine: float       # level-0 pixels per fine thumbnail pixel

    @property
    def textured(self) -> bool:
        return float(self.fine.std()) >= MIN_TEXTURE_STD


def _blurred(small: np.ndarray) -> np.ndarray:
    small = cv2.GaussianBlur(small, (0, 0), SBI_BLUR_SIGMA)
    return small - small.mean()


def small_blurry_image(image: np.ndarray, width: int = SBI_WIDTH) -> SmallBlurryImage:
    h = max(8, 2 * round(width * image.shape[0] / image.shape[1] / 2))
    small = cv2.resize(image, (width, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    half = cv2.resize(small, (width // 2, h // 2), interpolation=cv2.INTER_AREA)
    return SmallBlurryImage(_blurred(small), _blurred(half), image.shape[1] / width)


def zmssd(a: SmallBlurryImage, b: SmallBlurryImage) -> float:
    """Mean squared difference of the coarse thumbnails (the relocaliser's keyframe ranking)."""
    d = a.coarse - b.coarse
    return float((d * d).mean())


def _ecc(template: np.ndarray, image: np.ndarray, W: np.ndarray, iterations: int) -> tuple[float, np.ndarray] | None:
    try:
        rho, W = cv2.findTransformECC(template, image, W.astype(np.float32), cv2.MOTION_EUCLIDEAN,
                                      (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, iterations, ECC_EPS),
                                      None, 1)
    except cv2.error:
        return None
    return (float(rho), W.astype(float)) if np.all(np.isfinite(W)) else None


def align(a: SmallBlurryImage, b: SmallBlurryImage) -> np.ndarray | None:
    """2x3 Euclidean warp taking level-0 pixels of a's image to where they appear in b's,
    or None when the thumbnails are flat, do not converge or do not correlate."""
    if not (a.textured and b.textured):
        return None
    got = _ecc(a.coarse, b.coarse, np.eye(2, 3), ECC_ITERATIONS)
    if got is None:
        return None
    W = got[1].copy()
    W[:, 2] *= 2.0                               # coarse -> fine pixels
    got = _ecc(a.fine, b.fine, W, ECC_FINE_ITERATIONS)
    if got is None or got[0] < MIN_ECC_CORRELATION:
        return None
    W = got[1]
    # fine thumbnail pixels -> level-0 pixels (pixel centres: x0 = s (x + 0.5) - 0.5)
    s = a.px_per_fine
    S = np.array([[s, 0.0, 0.5 * s - 0.5], [0.0, s, 0.5 * s - 0.5], [0.0, 0.0, 1.0]])
    Wh = np.vstack([W, [0.0, 0.0, 1.0]])
    return (S @ Wh @ np.linalg.inv(S))[:2]


def rotation_from_warp(camera, W: np.ndarray) -> np.ndarray | None:
    """R_b_from_a: the camera rotation whose image motion is closest to the 2-D warp
    (rays of a GRID x GRID pixel grid in image a and their warped pixels in b, Kabsch).
    Pinhole rays: the prior needs a fraction of a degree, and the iterative undistortion
    would cost more than the alignment."""
    u = np.linspace(0.2, 0.8, GRID) * (camera.width - 1)
    v = np.linspace(0.2, 0.8, GRID) * (camera.height - 1)
    uv_a = np.array([(x, y) for y in v for x in u], float)
    uv_b = uv_a @ W[:, :2].T + W[:, 2]
    K_inv = np.array([[1.0 / camera.fx, 0.0, -camera.cx / camera.fx], [0.0, 1.0 / camera.fy, -camera.cy / camera.fy]])
    ra = np.c_[uv_a, np.ones(len(uv_a))] @ np.vstack([K_inv, [0.0, 0.0, 1.0]]).T
    rb = np.c_[uv_b, np.ones(len(uv_b))] @ np.vstack([K_inv, [0.0, 0.0, 1.0]]).T
    if not np.all(np.isfinite(rb)):
        return None
    ra /= np.linalg.norm(ra, axis=1, keepdims=True)
    rb /= np.linalg.norm(rb, axis=1, keepdims=True)
    U, _, Vt = np.linalg.svd(rb.T @ ra)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rotation_between(camera, a: SmallBlurryImage, b: SmallBlurryImage) -> np.ndarray | None:
    """R_b_from_a (camera b from camera a, a pure rotation) from the two thumbnails, or None."""
    W = align(a, b)
    return None if W is None else rotation_from_warp(camera, W)

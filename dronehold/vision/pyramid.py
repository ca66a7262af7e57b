"""The image pyramid and its FAST corners (PTAM's per-frame first step).

Level 0 is the camera image; each further level halves both sides by 2x2
averaging (cv2.INTER_AREA at 0.5), so a level-L pixel covers 2^L x 2^L level-0
pixels and pixel centres map as

    u_L = (u_0 + 0.5) / 2^L - 0.5        (`to_level`, `from_level`)

— the same convention as `Camera.scaled(0.5 ** L)`. FAST corners (OpenCV's
FAST 9/16 with non-maximum suppression) are found on every level with one
threshold per level (PTAM-GPL: 10/15/15/10); an optional Shi-Tomasi
(minimum-eigenvalue) score filters weak corners on low-texture imagery.

Called by the tracker for every frame and by the mapper for every new keyframe.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from dronehold.errors import DroneholdError

# corners closer than this to the border cannot hold a full 8x8 patch (+1 for gradients)
CORNER_BORDER_PX = 5
ATLAS_PAD_PX = 8          # replicated border around each level in `Pyramid.atlas_f32`


@dataclass
class PyramidLevel:
    image: np.ndarray                 # uint8, this level's image
    corners: np.ndarray               # (N, 2) int32 x, y FAST corners in this level's pixels
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))  # Shi-Tomasi score per corner (0 when not computed)

    @property
    def shape(self) -> tuple[int, int]:
        return self.image.shape  # type: ignore[return-value]

    @property
    def image_f32(self) -> np.ndarray:
        """The level image as float32 (made once; sub-pixel sampling works on it)."""
        f = self.__dict__.get("_f32")
        if f is None:
            f = self.image.astype(np.float32)
            self.__dict__["_f32"] = f
        return f


@dataclass
class Pyramid:
    levels: list[PyramidLevel]        # levels[0] is full resolution

    def __len__(self) -> int:
        return len(self.levels)

    @property
    def corners_per_level(self) -> list[int]:
        return [int(len(lv.corners)) for lv in self.levels]

    def atlas_f32(self) -> tuple[np.ndarray, np.ndarray]:
        """All levels in one float32 image, so sub-pixel sampling of every level's
        patches takes one cv2.remap call instead of one per level: (atlas, offsets
        (levels, 2) x, y of each level's pixel (0, 0) in the atlas). Level 0 sits at
        the left, the others stacked beside it; each level is padded by ATLAS_PAD_PX
        replicated border pixels, so sampling just outside a level reads what
        cv2.BORDER_REPLICATE would on the level alone. Made once per pyramid."""
        cached = self.__dict__.get("_atlas")
        if cached is not None:
            return cached
        p = ATLAS_PAD_PX
        padded = [cv2.copyMakeBorder(lv.image, p, p, p, p, cv2.BORDER_REPLICATE) for lv in self.levels]
        x_right = padded[0].shape[1]
        offsets = np.zeros((len(padded), 2), np.float32)
        y = 0
        for L in range(1, len(padded)):
            offsets[L] = (x_right, y)
            y += padded[L].shape[0]
        h = max(padded[0].shape[0], y)
        w = x_right + (max(pd.shape[1] for pd in padded[1:]) if len(padded) > 1 else 0)
        atlas = np.zeros((h, w), np.float32)
        for L, pd in enumerate(padded):
            x0, y0 = int(offsets[L, 0]), int(offsets[L, 1])
            atlas[y0:y0 + pd.shape[0], x0:x0 + pd.shape[1]] = pd
        self.__dict__["_atlas"] = (atlas, offsets + p)
        return self.__dict__["_atlas"]


def to_level(uv0: np.ndarray, level: int | np.ndarray) -> np.ndarray:
    """Level-0 pixel coordinates -> level-L pixel coordinates (broadcasts over level)."""
    f = np.power(0.5, np.asarray(level, float))
    f = f[..., None] if np.ndim(f) else f
    return (np.asarray(uv0, float) + 0.5) * f - 0.5


def from_level(uvL: np.ndarray, level: int | np.ndarray) -> np.ndarray:
    """Level-L pixel coordinates -> level-0 pixel coordinates."""
    f = np.power(2.0, np.asarray(level, float))
    f = f[..., None] if np.ndim(f) else f
    return (np.asarray(uvL, float) + 0.5) * f - 0.5


def as_gray_image(image: np.ndarray | bytes, width: int | None = None, height: int | None = None) -> np.ndarray:
    """A 2-D uint8 array from an array or from row-major bytes (Frame.image); clear error otherwise."""
    if isinstance(image, (bytes, bytearray, memoryview)):
        if width is None or height is None or width <= 0 or height <= 0:
            raise DroneholdError("image bytes need a positive width and height")
        if len(image) != width * height:
            raise DroneholdError(f"image has {len(image)} bytes, expected {width}x{height} = {width * height}")
        return np.frombuffer(image, np.uint8).reshape(height, width)
    arr = np.asarray(image)
    if arr.ndim != 2 or arr.dtype != np.uint8:
        raise DroneholdError(f"expected a 2-D uint8 gray image, got shape {arr.shape} dtype {arr.dtype}")
    if arr.shape[0] < 16 or arr.shape[1] < 16:
        raise DroneholdError(f"image {arr.shape[1]}x{arr.shape[0]} is too small")
    return arr


_FAST: dict[int, cv2.FastFeatureDetector] = {}


def fast_corners(image: np.ndarray, threshold: int, border: int = CORNER_BORDER_PX) -> np.ndarray:
    """FAST 9/16 corners with non-maximum suppression, (N, 2) int32 x, y, at least
    `border` pixels inside the image."""
    det = _FAST.get(threshold)
    if det is None:
        det = cv2.FastFeatureDetector_create(int(threshold), True, cv2.FAST_FEATURE_DETECTOR_TYPE_9_16)
        _FAST[threshold] = det
    kps = det.detect(image, None)
    if not kps:
        return np.zeros((0, 2), np.int32)
    xy = np.round(cv2.KeyPoint_convert(kps).reshape(-1, 2)).astype(np.int32)   # C-level, not a Python loop
    h, w = image.shape
    keep = (xy[:, 0] >= border) & (xy[:, 1] >= border) & (xy[:, 0] < w - border) & (xy[:, 1] < h - border)
    return xy[keep]


def shi_tomasi_scores(image: np.ndarray, corners: np.ndarray, block_size: int = 3) -> np.ndarray:
    """Minimum eigenvalue of the structure tensor at each corner, in (grey levels)^2
    per pixel (Sobel 3x3 gradients scaled to unit kernels)."""
    if len(corners) == 0:
        return np.zeros(0, np.float32)
    gx = cv2.Sobel(image, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    gy = cv2.Sobel(image, cv2.CV_32F, 0, 1, ksize=3) / 8.0
    r = block_size // 2
    offs = np.arange(-r, r + 1)
    ys = corners[:, 1, None, None] + offs[None, :, None]
    xs = corners[:, 0, None, None] + offs[None, None, :]
    ix, iy = gx[ys, xs], gy[ys, xs]
    sxx = (ix * ix).sum((1, 2))
    syy = (iy * iy).sum((1, 2))
    sxy = (ix * iy).sum((1, 2))
    n = float(block_size * block_size)
    tr, det = (sxx + syy) / n, (sxx * syy - sxy * sxy) / (n * n)
    return (tr / 2.0 - np.sqrt(np.maximum(tr * tr / 4.0 - det, 0.0))).astype(np.float32)


def build_pyramid(image: np.ndarray, levels: int, fast_thresholds: tuple[int, ...] | list[int],
                  min_shi_tomasi: float = 0.0, max_corners_per_level: int | None = None) -> Pyramid:
    """The pyramid of `image` (2-D uint8) with FAST corners on each level.

    min_shi_tomasi > 0 drops corners whose score is below it; max_corners_per_level
    keeps the strongest (by Shi-Tomasi score when computed, else FAST order)."""
    img = as_gray_image(image)
    if levels < 1:
        raise DroneholdError("a pyramid needs at least one level")
    if len(fast_thresholds) < levels:
        raise DroneholdError(f"need {levels} FAST thresholds, got {len(fast_thresholds)}")
    out: list[PyramidLevel] = []
    for lv in range(levels):
        if lv > 0:
            prev = out[-1].image
            if prev.shape[0] < 2 * (CORNER_BORDER_PX + 1) or prev.shape[1] < 2 * (CORNER_BORDER_PX + 1):
                raise DroneholdError(f"image too small for {levels} pyramid levels")
            img = cv2.resize(prev, (prev.shape[1] // 2, prev.shape[0] // 2), interpolation=cv2.INTER_AREA)
        corners = fast_corners(img, int(fast_thresholds[lv]))
        scores = np.zeros(len(corners), np.float32)
        if min_shi_tomasi > 0.0 or max_corners_per_level is not None:
            scores = shi_tomasi_scores(img, corners)
            if min_shi_tomasi > 0.0:
                keep = scores >= min_shi_tomasi
                corners, scores = corners[keep], scores[keep]
            if max_corners_per_level is not None and len(corners) > max_corners_per_level:
                order = np.argsort(-scores)[:max_corners_per_level]
                corners, scores = corners[order], scores[order]
        out.append(PyramidLevel(img, corners, scores))
    return Pyramid(out)

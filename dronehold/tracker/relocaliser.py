"""Recovering the camera pose after tracking is lost (PTAM's small-blurry-image relocaliser).

Every keyframe gets a thumbnail on arrival: the image shrunk to 40 pixels wide,
blurred and made zero-mean. When the tracker has been lost for a few frames it
asks `Relocaliser.candidates` for poses to try: the keyframes whose thumbnails
match the current one best (zero-mean SSD), each corrected by the image shift
between the two thumbnails (cv2.findTransformECC, translation only: on a 40-pixel
thumbnail an in-plane rotation estimate is mostly noise, and a hovering drone
barely rolls) turned into a small camera pan/tilt. The
tracker then runs its normal two-stage tracking from each candidate and keeps
the first that tracks.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from dronehold.geometry import rot_x, rot_y

THUMB_WIDTH = 40
THUMB_BLUR_SIGMA = 1.5


class Relocaliser:
    def __init__(self, camera, width: int = THUMB_WIDTH) -> None:
        self.camera = camera
        self.width = width
        self.height = max(8, round(width * camera.height / camera.width))
        self.px_per_thumb = camera.width / width          # level-0 pixels per thumbnail pixel

    def thumbnail(self, image: np.ndarray) -> np.ndarray:
        small = cv2.resize(image, (self.width, self.height), interpolation=cv2.INTER_AREA).astype(np.float32)
        small = cv2.GaussianBlur(small, (0, 0), THUMB_BLUR_SIGMA)
        return small - small.mean()

    def candidates(self, image: np.ndarray, keyframes: dict, k: int = 2) -> list[tuple[int, np.ndarray, float]]:
        """Up to k (keyframe id, T_map_from_cam guess, zmssd per pixel) for `image`, best first.
        Nothing when the image has no texture (a covered lens or a black frame)."""
        thumb = self.thumbnail(image)
        if float(thumb.std()) < 2.0 or not keyframes:
            return []
        scored = []
        for kf in keyframes.values():
            if kf.thumbnail is None:
                continue
            d = thumb - kf.thumbnail
            scored.append((float((d * d).mean()), kf))
        scored.sort(key=lambda s: s[0])
        out = []
        for score, kf in scored[:k]:
            R_cur_from_kf = self._rotation(kf.thumbnail, thumb)
            T = kf.T_map_from_cam.copy()
            T[:3, :3] = kf.T_map_from_cam[:3, :3] @ R_cur_from_kf.T
            out.append((kf.id, T, score))
        return out

    def _rotation(self, kf_thumb: np.ndarray, cur_thumb: np.ndarray) -> np.ndarray:
        """Camera rotation (current from keyframe) that best explains the image shift
        between the thumbnails; identity when the alignment fails."""
        W = np.eye(2, 3, dtype=np.float32)
        try:
            _, W = cv2.findTransformECC(kf_thumb.astype(np.float32), cur_thumb.astype(np.float32), W,
                                        cv2.MOTION_TRANSLATION,
                                        (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 1e-4), None, 1)
        except cv2.error:
            return np.eye(3)
        # W maps keyframe thumbnail pixels to where they appear in the current one
        shift = W[:, 2].astype(float) * self.px_per_thumb          # level-0 pixels
        if not np.all(np.isfinite(shift)) or np.abs(shift).max() > self.camera.width / 2:
            return np.eye(3)
        pan = math.atan2(float(shift[0]), self.camera.fx)          # image moves right: camera turned about +y
        tilt = -math.atan2(float(shift[1]), self.camera.fy)        # image moves down: camera turned about -x
        return rot_y(pan) @ rot_x(tilt)

"""Recovering the camera pose after tracking is lost (PTAM's small-blurry-image relocaliser).

Every keyframe gets a small blurry image on arrival (`vision.sbi`). When the
tracker is lost it asks `Relocaliser.candidates` for poses to try: the
keyframes whose coarse thumbnails match the current one best (zero-mean SSD),
each turned by the camera rotation that the Euclidean alignment of the two
thumbnails gives (`sbi.rotation_between`: shift and in-plane roll, so a view
rolled by 30 degrees is found as well as a panned one). The tracker screens
every candidate with its coarse stage and runs the fine stage (the PnP on map
points) from the best.
"""

from __future__ import annotations

import numpy as np

from dronehold.vision.sbi import SmallBlurryImage, rotation_between, small_blurry_image, zmssd


class Relocaliser:
    def __init__(self, camera) -> None:
        self.camera = camera

    def thumbnail(self, image: np.ndarray) -> SmallBlurryImage:
        return small_blurry_image(image)

    def candidates(self, image: np.ndarray | SmallBlurryImage, keyframes: dict,
                   k: int = 3) -> list[tuple[int, np.ndarray, float]]:
        """Up to k (keyframe id, T_map_from_cam guess, zmssd per pixel) for `image`, best first.
        Nothing when the image has no texture (a covered lens or a black frame). A keyframe
        whose thumbnail does not align keeps its own orientation."""
        sbi = image if isinstance(image, SmallBlurryImage) else self.thumbnail(image)
        if not sbi.textured or not keyframes:
            return []
        scored = sorted(((zmssd(sbi, kf.thumbnail), kf) for kf in keyframes.values() if kf.thumbnail is not None),
                        key=lambda s: s[0])
        out = []
        for score, kf in scored[:k]:
            R_cur_from_kf = rotation_between(self.camera, kf.thumbnail, sbi)
            T = kf.T_map_from_cam.copy()
            if R_cur_from_kf is not None:
                T[:3, :3] = kf.T_map_from_cam[:3, :3] @ R_cur_from_kf.T
            out.append((kf.id, T, score))
        return out

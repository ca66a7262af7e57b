"""The simulated AR.Drone 2 front camera: renders a `Scene` from a known camera pose.

    Renderer(scene, camera).render(T_world_from_cam, angular_rate_rad_s=(0, 0, 0),
                                   gain=None, exposure_s=None, noise_seed=0, occluded=False)
        -> np.uint8 array (camera.height, camera.width)

`T_world_from_cam` is a 4x4 pose in dronehold.geometry's conventions (camera
x right, y down, z forward); `angular_rate_rad_s` is the camera's angular rate in
its own frame (x, y, z), which smears the image (motion blur over the exposure
time). `gain=None` is auto exposure for this frame alone (so a render depends
only on its arguments); a number fixes the gain. `noise_seed` makes the sensor
noise reproducible. The result is distorted exactly like the calibration in
`camera` (any `dronehold.camera.Camera`): a world point X appears at
`camera.project(T_cam_from_world @ X)` (see `project_world`).

How: every surface is warped with its homography into an undistorted pinhole
image wide enough to hold the whole distorted field of view (cv2.warpPerspective
on the surface's bounding box only, texture mip level chosen from the on-screen
texel density, painter's order: room shell first, then objects far to near),
then one cv2.remap applies the lens distortion using a ray per pixel computed
once. Photometry after that: light level, vignetting, optics and motion blur,
auto gain, and sensor noise that grows with the gain (a dim room is noisy).

Called by `sim.core` (the simulated video), and directly by tests of the
tracker and the calibration tool to make images with known poses.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from dronehold.camera import Camera
from dronehold.geometry import invert
from dronehold.sim.scene import Scene, Surface

NEAR_M = 0.03              # near clipping distance
TARGET_MEAN_DN = 105.0     # auto exposure aims at this mean grey level
MAX_GAIN = 8.0
OPTICS_BLUR_PX = 0.7       # the AR.Drone's small lens is soft


class Renderer:
    def __init__(self, scene: Scene, camera: Camera, *, background_dn: float | None = None) -> None:
        self.scene = scene
        self.camera = camera
        # ray per pixel (undistorted normalised coordinates), once
        u, v = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
        rays = camera.unproject(np.stack([u, v], axis=-1).reshape(-1, 2))[:, :2]
        x_min, x_max = rays[:, 0].min(), rays[:, 0].max()
        y_min, y_max = rays[:, 1].min(), rays[:, 1].max()
        # virtual pinhole with the centre's pixel density, covering every ray plus a margin
        self.f_v = float(max(camera.fx, abs(camera.fy)))
        margin = 3.0
        self.cx_v = -x_min * self.f_v + margin
        self.cy_v = -y_min * self.f_v + margin
        self.w_v = int(math.ceil((x_max - x_min) * self.f_v + 2 * margin))
        self.h_v = int(math.ceil((y_max - y_min) * self.f_v + 2 * margin))
        self.K_v = np.array([[self.f_v, 0, self.cx_v], [0, self.f_v, self.cy_v], [0, 0, 1.0]])
        map_x = (rays[:, 0] * self.f_v + self.cx_v).reshape(camera.height, camera.width).astype(np.float32)
        map_y = (rays[:, 1] * self.f_v + self.cy_v).reshape(camera.height, camera.width).astype(np.float32)
        self._map1, self._map2 = cv2.convertMaps(map_x, map_y, cv2.CV_16SC2)
        r2 = (rays ** 2).sum(axis=1).reshape(camera.height, camera.width)
        cos3 = (1.0 / np.sqrt(1.0 + r2)) ** 3
        self.vignette = (0.45 + 0.55 * cos3).astype(np.float32)
        if background_dn is None:
            background_dn = getattr(scene, "background_dn", 0.0)
        self.background_dn = int(background_dn)

    # ------------------------------------------------------------------ geometry

    def project_world(self, points_world: np.ndarray, T_world_from_cam: np.ndarray) -> np.ndarray:
        """Where world points (N,3) appear in a rendered image (N,2), distortion included."""
        T = invert(np.asarray(T_world_from_cam, float))
        P = np.asarray(points_world, float) @ T[:3, :3].T + T[:3, 3]
        return self.camera.project(P)

    def _draw_surface(self, canvas: np.ndarray, s: Surface, R_cw: np.ndarray, t_cw: np.ndarray,
                      cam_pos: np.ndarray) -> None:
        if not s.two_sided and float(np.dot(cam_pos - s.origin, np.cross(s.u, s.v))) <= 0.0:
            return   # seen from behind
        pts = s.corners @ R_cw.T + t_cw
        pts = _clip_near(pts, NEAR_M)
        if len(pts) < 3:
            return
        proj = pts @ self.K_v.T
        uv = proj[:, :2] / proj[:, 2:3]
        x0 = max(int(math.floor(uv[:, 0].min())), 0)
        y0 = max(int(math.floor(uv[:, 1].min())), 0)
        x1 = min(int(math.ceil(uv[:, 0].max())) + 1, self.w_v)
        y1 = min(int(math.ceil(uv[:, 1].max())) + 1, self.h_v)
        if x1 <= x0 or y1 <= y0:
            return
        tex0 = s.pyramid[0]
        th, tw = tex0.shape
        # texel (a, b) centre -> surface (s, t) -> camera -> virtual pixel
        M = np.array([[1.0 / tw, 0, 0.5 / tw], [0, 1.0 / th, 0.5 / th], [0, 0, 1.0]])
        A = np.column_stack([R_cw @ s.u, R_cw @ s.v, R_cw @ s.origin + t_cw])
        H = self.K_v @ A @ M
        level = self._mip_level(H, uv.mean(axis=0), len(s.pyramid))
        f = 2.0 ** level
        H_level = H @ np.array([[f, 0, 0.5 * f - 0.5], [0, f, 0.5 * f - 0.5], [0, 0, 1.0]])
        H_roi = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]) @ H_level
        w, h = x1 - x0, y1 - y0
        warped = cv2.warpPerspective(s.pyramid[level], H_roi, (w, h), flags=cv2.INTER_LINEAR,
                                     borderMode=cv2.BORDER_REPLICATE)
        mask = np.zeros((h, w), np.uint8)
        poly = np.round((uv - [x0, y0]) * 16).astype(np.int32)
        cv2.fillConvexPoly(mask, poly, 255, lineType=cv2.LINE_8, shift=4)
        roi = canvas[y0:y1, x0:x1]
        np.copyto(roi, warped, where=mask.astype(bool))

    @staticmethod
    def _mip_level(H: np.ndarray, p: np.ndarray, n_levels: int) -> int:
        try:
            Hi = np.linalg.inv(H)
        except np.linalg.LinAlgError:
            return 0
        q = np.array([[p[0], p[1], 1.0], [p[0] + 1, p[1], 1.0], [p[0], p[1] + 1, 1.0]]) @ Hi.T
        if np.any(np.abs(q[:, 2]) < 1e-12):
            return 0
        q = q[:, :2] / q[:, 2:3]
        J = np.column_stack([q[1] - q[0], q[2] - q[0]])
        texels_per_px = math.sqrt(abs(float(np.linalg.det(J))))
        if not math.isfinite(texels_per_px) or texels_per_px <= 1.0:
            return 0
        return int(min(n_levels - 1, math.floor(math.log2(texels_per_px) + 0.3)))

    def render_geometry(self, T_world_from_cam: np.ndarray) -> np.ndarray:
        """The distorted image of the scene's albedo (uint8), before photometry."""
        T = np.asarray(T_world_from_cam, float)
        T_cw = invert(T)
        R_cw, t_cw = T_cw[:3, :3], T_cw[:3, 3]
        cam_pos = T[:3, 3]
        canvas = np.full((self.h_v, self.w_v), self.background_dn, np.uint8)
        shell = [s for s in self.scene.surfaces if s.layer == "shell"]
        objects = [s for s in self.scene.surfaces if s.layer != "shell"]
        for s in shell:
            self._draw_surface(canvas, s, R_cw, t_cw, cam_pos)
        # painter's order by group: far groups first
        groups: dict[int, list[Surface]] = {}
        for s in objects:
            groups.setdefault(s.group, []).append(s)
        dist = {g: float(np.linalg.norm(np.mean([x.centre for x in ss], axis=0) - cam_pos)) for g, ss in groups.items()}
        for g in sorted(groups, key=lambda g: -dist[g]):
            for s in groups[g]:
                self._draw_surface(canvas, s, R_cw, t_cw, cam_pos)
        return cv2.remap(canvas, self._map1, self._map2, cv2.INTER_LINEAR)

    # ------------------------------------------------------------------ photometry

    def render(self, T_world_from_cam: np.ndarray, angular_rate_rad_s=(0.0, 0.0, 0.0), *,
               gain: float | None = None, exposure_s: float | None = None, noise_seed: int = 0,
               occluded: bool = False) -> np.ndarray:
        """One camera frame (uint8, height x width) seen from T_world_from_cam (4x4)."""
        light = float(self.scene.light)
        if occluded:
            # a hand or an object right in front of the lens: dark, featureless
            rng = np.random.default_rng(noise_seed)
            img = np.full((self.camera.height, self.camera.width), 18.0, np.float32)
            img += cv2.GaussianBlur(rng.standard_normal(img.shape).astype(np.float32), (0, 0), 25) * 60
        else:
            img = self.render_geometry(T_world_from_cam).astype(np.float32) * (light * self.vignette)
            if exposure_s is None:
                exposure_s = float(np.clip(0.005 / light, 0.004, 0.033))
            img = cv2.GaussianBlur(img, (0, 0), OPTICS_BLUR_PX)
            img = self._motion_blur(img, np.asarray(angular_rate_rad_s, float), exposure_s)
        if gain is None:
            gain = float(np.clip(TARGET_MEAN_DN / max(float(img.mean()), 1.0), 1.0, MAX_GAIN))
        img *= gain
        rng = np.random.default_rng(noise_seed)
        sigma = 0.8 + 0.9 * gain     # read noise amplified by the gain
        img += rng.standard_normal(img.shape, dtype=np.float32) * sigma
        return np.clip(img, 0, 255).astype(np.uint8)

    def _motion_blur(self, img: np.ndarray, w_cam: np.ndarray, exposure_s: float) -> np.ndarray:
        # rotation about cam y moves the image horizontally, about cam x vertically
        dx = -w_cam[1] * exposure_s * self.camera.fx
        dy = w_cam[0] * exposure_s * abs(self.camera.fy)
        length = math.hypot(dx, dy)
        if length < 1.0:
            return img
        n = int(min(61, math.ceil(length)) | 1)
        k = np.zeros((n, n), np.float32)
        c = n // 2
        for i in range(n):
            a = (i - c) / max(n - 1, 1)
            k[int(round(c + a * dy / length * (n - 1))), int(round(c + a * dx / length * (n - 1)))] += 1.0
        return cv2.filter2D(img, -1, k / k.sum(), borderType=cv2.BORDER_REPLICATE)


def _clip_near(pts: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a convex polygon (N,3, camera frame) to z >= near."""
    out = []
    n = len(pts)
    for i in range(n):
        a, b = pts[i], pts[(i + 1) % n]
        a_in, b_in = a[2] >= near, b[2] >= near
        if a_in:
            out.append(a)
        if a_in != b_in:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
    return np.array(out) if out else np.zeros((0, 3))

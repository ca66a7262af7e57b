"""The AR.Drone 2 front camera: pinhole with radial-tangential ("plumb-bob") distortion.

    x = X/Z, y = Y/Z, r^2 = x^2 + y^2
    x_d = x (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x y + p2 (r^2 + 2 x^2)
    y_d = y (1 + k1 r^2 + k2 r^4 + k3 r^6) + p1 (r^2 + 2 y^2) + 2 p2 x y
    u = fx x_d + cx,  v = fy y_d + cy

This is OpenCV's model, so `cv2.undistortPoints`, `cv2.calibrateCamera` and this
class agree. Used by the simulator's renderer, the tracker, the mapper and the
calibration tool. All methods are vectorised over N points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dronehold.config import CameraSettings


@dataclass(frozen=True)
class Camera:
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    @classmethod
    def from_settings(cls, c: CameraSettings) -> "Camera":
        return cls(c.width, c.height, c.fx, c.fy, c.cx, c.cy, c.k1, c.k2, c.p1, c.p2, c.k3)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        """OpenCV order: k1, k2, p1, p2, k3."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3])

    def scaled(self, factor: float) -> "Camera":
        """The same camera at a pyramid level (factor 0.5 per level), pixel centres kept."""
        f = factor
        return Camera(round(self.width * f), round(self.height * f), self.fx * f, self.fy * f,
                      (self.cx + 0.5) * f - 0.5, (self.cy + 0.5) * f - 0.5, self.k1, self.k2, self.p1, self.p2, self.k3)

    def distort(self, xy: np.ndarray) -> np.ndarray:
        """Normalised undistorted (N,2) -> normalised distorted (N,2)."""
        x, y = xy[..., 0], xy[..., 1]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        return np.stack([xd, yd], axis=-1)

    def undistort_normalised(self, xyd: np.ndarray, iterations: int = 20) -> np.ndarray:
        """Normalised distorted -> undistorted, by fixed-point iteration (converges
        within the image for the AR.Drone's barrel distortion)."""
        xy = np.array(xyd, dtype=float, copy=True)
        for _ in range(iterations):
            x, y = xy[..., 0], xy[..., 1]
            r2 = x * x + y * y
            radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
            dx = 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
            dy = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
            xy = np.stack([(xyd[..., 0] - dx) / radial, (xyd[..., 1] - dy) / radial], axis=-1)
        return xy

    def project(self, X_cam: np.ndarray) -> np.ndarray:
        """Camera-frame points (N,3) -> pixels (N,2). Points behind the camera give NaN."""
        X_cam = np.asarray(X_cam, float)
        z = X_cam[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = X_cam[..., :2] / z[..., None]
        xy[z <= 1e-9] = np.nan
        d = self.distort(xy)
        return np.stack([self.fx * d[..., 0] + self.cx, self.fy * d[..., 1] + self.cy], axis=-1)

    def unproject(self, uv: np.ndarray) -> np.ndarray:
        """Pixels (N,2) -> unit-depth rays (N,3) with z = 1."""
        uv = np.asarray(uv, float)
        xyd = np.stack([(uv[..., 0] - self.cx) / self.fx, (uv[..., 1] - self.cy) / self.fy], axis=-1)
        xy = self.undistort_normalised(xyd)
        return np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)

    def in_image(self, uv: np.ndarray, border: float = 0.0) -> np.ndarray:
        u, v = uv[..., 0], uv[..., 1]
        return (u >= border) & (v >= border) & (u <= self.width - 1 - border) & (v <= self.height - 1 - border)


# ----------------------------------------------------------------------------- calibration files
#
# A calibration file is TOML with one [camera] table (what `dronehold calibrate`
# writes, what `dronehold vo --calib` and `[camera] calib_file` read):
#
#   [camera]
#   width = 640          # image size the calibration is for
#   height = 360
#   fx = 569.883         # focal lengths and principal point, pixels
#   fy = 568.007
#   cx = 331.403
#   cy = 135.879
#   k1 = -0.52663        # radial-tangential distortion, OpenCV order k1 k2 p1 p2 k3
#   k2 = 0.27436
#   p1 = 0.02114
#   p2 = -0.00639
#   k3 = 0.0
#   rms_px = 0.31        # optional: reprojection RMS of the calibration
#   views = 24           # optional: number of views used
#   flip_y = false       # optional: the dataset's images are upside down (fy sign convention)

CALIBRATION_KEYS = ("width", "height", "fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
_OPTIONAL_KEYS = ("rms_px", "views", "flip_y")


def load_calibration(path) -> "Camera":
    """Read a calibration file (format above); errors name the file and the key."""
    from pathlib import Path

    from dronehold.config import read_toml
    from dronehold.errors import ConfigError

    p = Path(path)
    raw = read_toml(p, "calibration file")
    cam = raw.get("camera")
    if not isinstance(cam, dict):
        raise ConfigError(f"{p}: a calibration file needs a [camera] table")
    unknown = sorted(set(cam) - set(CALIBRATION_KEYS) - set(_OPTIONAL_KEYS))
    if unknown:
        raise ConfigError(f"{p}: unknown key 'camera.{unknown[0]}'")
    values = {}
    for key in CALIBRATION_KEYS:
        if key not in cam:
            if key in ("k1", "k2", "p1", "p2", "k3"):
                values[key] = 0.0
                continue
            raise ConfigError(f"{p}: missing key 'camera.{key}'")
        v = cam[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ConfigError(f"{p}: key 'camera.{key}' must be a number, got {v!r}")
        values[key] = int(v) if key in ("width", "height") else float(v)
    if values["width"] <= 0 or values["height"] <= 0 or values["fx"] <= 0 or abs(values["fy"]) <= 0:
        raise ConfigError(f"{p}: image size and focal lengths must be positive")
    return Camera(**values)


def calibration_toml(camera: "Camera", **extra) -> str:
    """A calibration file's text for `camera` (+ rms_px, views, ...)."""
    lines = ["[camera]"]
    for key in CALIBRATION_KEYS:
        v = getattr(camera, key)
        lines.append(f"{key} = {v if isinstance(v, int) else repr(float(v))}")
    for key, v in extra.items():
        lines.append(f"{key} = {str(v).lower() if isinstance(v, bool) else repr(v)}")
    return "\n".join(lines) + "\n"


def camera_from_settings_or_file(settings) -> "Camera":
    """The camera the pipeline uses: `[camera] calib_file` when set, else the [camera] keys."""
    from dronehold.config import resolve_path

    if settings.camera.calib_file:
        return load_calibration(resolve_path(settings, settings.camera.calib_file))
    return Camera.from_settings(settings.camera)

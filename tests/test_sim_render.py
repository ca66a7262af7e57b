"""The front-camera renderer: geometry matches the calibration (distortion included),
and frames have AR.Drone-like statistics."""

import struct

import cv2
import numpy as np
import pytest

from dronehold.camera import Camera
from dronehold.config import SCENES_DIR, Settings
from dronehold.geometry import T_world_from_cam
from dronehold.sim.render import Renderer
from dronehold.sim.scene import Scene, board_pose_facing

CAM = Camera.from_settings(Settings().camera)


def _board_scene(centre, yaw_deg=0.0, tilt_deg=0.0):
    scene = Scene(light=1.0, background_dn=90)
    board = scene.add_chessboard(9, 6, 0.06, board_pose_facing(centre, yaw_deg, tilt_deg, 9, 6, 0.06))
    return scene, board


@pytest.mark.parametrize("centre", [(0.0, 1.2, 1.0), (-0.36, 1.0, 1.08), (0.36, 1.0, 0.88)])
def test_chessboard_corners_where_the_calibration_says(centre):
    scene, board = _board_scene(centre, yaw_deg=10.0 * np.sign(centre[0]))
    r = Renderer(scene, CAM)
    T = T_world_from_cam(np.array([0.0, -0.2, 1.0]), 0.0, 0.0, 0.0, 0.2)
    img = r.render(T, gain=1.0)
    found, corners = cv2.findChessboardCorners(img, board.pattern_size)
    assert found, "the rendered chessboard must be detectable"
    corners = cv2.cornerSubPix(img, corners, (5, 5), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.01)).reshape(-1, 2)
    expected = r.project_world(board.corners_world(), T)
    # OpenCV may list the corners from either end
    err = min(np.abs(corners - expected).max(), np.abs(corners[::-1] - expected).max())
    assert err < 0.6, f"max corner error {err:.2f} px"
    if abs(centre[0]) > 0.3:
        # away from the centre the barrel distortion is large: a pinhole projection would be far off
        P = (board.corners_world() - T[:3, 3]) @ T[:3, :3]
        pinhole = np.c_[CAM.fx * P[:, 0] / P[:, 2] + CAM.cx, CAM.fy * P[:, 1] / P[:, 2] + CAM.cy]
        assert np.abs(pinhole - expected).max() > 8.0


def test_box_corner_projects_where_the_calibration_says():
    scene = Scene(light=1.0, background_dn=20)
    scene.add_box((0.3, 1.5), (0.4, 0.4, 0.4), texture={"type": "plain", "mean": 230, "contrast": 0.0}, z0_m=0.8)
    r = Renderer(scene, CAM)
    T = T_world_from_cam(np.array([0.0, 0.0, 1.0]), 0.0, 0.0, 0.0, 0.2)
    img = r.render(T, gain=1.0).astype(float)
    # top-left corner of the near face, above the camera: the box is down-right of it, background up-left
    u, v = r.project_world(np.array([[0.1, 1.3, 1.2]]), T)[0]
    ui, vi = int(round(u)), int(round(v))
    inside = img[vi + 3:vi + 6, ui + 3:ui + 6].mean()
    outside = img[vi - 6:vi - 3, ui - 6:ui - 3].mean()
    assert inside > 150 and outside < 60


def _real_frames(ardrone_data):
    import av
    data = (ardrone_data / "video-pave64.bin").read_bytes()
    codec = av.CodecContext.create("h264", "r")
    frames, off = [], 0
    while off + 64 <= len(data):
        hs, ps = struct.unpack_from("<H", data, off + 6)[0], struct.unpack_from("<I", data, off + 8)[0]
        try:
            frames += [f.to_ndarray(format="gray")[:360] for f in codec.decode(av.Packet(data[off + hs:off + hs + ps]))]
        except av.error.InvalidDataError:
            pass   # P frames before the first IDR
        off += hs + ps
    return frames


def test_fast_corner_counts_like_the_real_drone(ardrone_data):
    fast = cv2.FastFeatureDetector_create(20)
    real = np.mean([len(fast.detect(f)) for f in _real_frames(ardrone_data)])
    T = T_world_from_cam(np.array([0.0, 0.0, 0.9]), 0.0, 0.0, 0.0, 0.2)
    counts = {}
    for name in ("room", "facade", "corridor"):
        scene = Scene.load(SCENES_DIR / f"{name}.toml")
        img = Renderer(scene, CAM).render(T)
        counts[name] = len(fast.detect(img))
    print(f"FAST-20 corners: real capture {real:.0f}, " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    assert 120 <= real <= 260
    # rich room: same order as the real capture, not crisp noise; the corridor is feature-poor
    assert 100 <= counts["room"] <= 4 * real
    assert 30 <= counts["facade"] <= 4 * real
    assert counts["corridor"] < counts["room"] / 3


def test_motion_blur_smears_and_dim_light_is_noisier():
    scene = Scene.load(SCENES_DIR / "room.toml")
    r = Renderer(scene, CAM)
    T = T_world_from_cam(np.array([0.0, 0.0, 0.9]), 0.0, 0.0, 0.0, 0.2)
    sharp = r.render(T, gain=2.0)
    blurred = r.render(T, angular_rate_rad_s=(0.0, 3.0, 0.0), gain=2.0)
    # a yaw-like rotation (about camera y) smears horizontally: horizontal gradients above the noise scale drop
    lap = lambda im: cv2.Sobel(cv2.GaussianBlur(im, (0, 0), 1.5), cv2.CV_64F, 1, 0).var()
    assert lap(blurred) < 0.6 * lap(sharp)
    # the same view in a dimmer room: auto gain brings the mean back, noise grows
    bright = Renderer(Scene.load(SCENES_DIR / "room.toml"), CAM)
    bright.scene.light = 1.0
    flat = np.s_[300:340, 20:60]   # floor patch
    d_bright = bright.render(T, noise_seed=1).astype(float) - bright.render(T, noise_seed=2)
    d_dim = r.render(T, noise_seed=1).astype(float) - r.render(T, noise_seed=2)
    assert d_dim[flat].std() > 1.5 * d_bright[flat].std()


def test_render_is_reproducible_and_shaped():
    scene = Scene.load(SCENES_DIR / "corridor.toml")
    r = Renderer(scene, CAM)
    T = T_world_from_cam(np.array([0.2, 1.0, 1.2]), 0.05, -0.1, 0.3, 0.2)
    a, b = r.render(T, noise_seed=5), r.render(T, noise_seed=5)
    assert a.shape == (360, 640) and a.dtype == np.uint8 and np.array_equal(a, b)
    assert r.render(T, occluded=True).std() < a.std() + 30

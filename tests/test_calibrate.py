"""Camera calibration from chessboard views rendered by the simulator's camera
(the real AR.Drone 2 intrinsics and barrel distortion), H.264-compressed and
decoded like the live stream."""

import math

import cv2
import numpy as np
import pytest

from dronehold.app.calibrate import CalibrationError, main as calibrate_main
from dronehold.camera import Camera, load_calibration
from dronehold.config import CameraSettings
from dronehold.link.video import H264Decoder
from dronehold.protocol.pave import PaveFramer
from dronehold.sim.render import Renderer
from dronehold.sim.scene import Scene
from dronehold.sim.video import VideoEncoder

TRUE = Camera.from_settings(CameraSettings())
BOARD_SQUARES = (10, 7)          # squares; 9x6 inner corners
SQUARE_M = 0.03
R_WORLD_FROM_BOARD = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])   # faces the camera along -y


def _scene() -> Scene:
    scene = Scene(name="calibration", light=0.6, background_dn=70.0)
    T = np.eye(4)
    T[:3, :3] = R_WORLD_FROM_BOARD
    T[:3, 3] = [-0.135, 0.0, 0.09]     # board centred on the world origin
    scene.add_chessboard(*BOARD_SQUARES, SQUARE_M, T)
    return scene


def _look_at(position, target, roll_rad) -> np.ndarray:
    z = np.asarray(target, float) - position
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    R = R @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, position
    return T


def _views(n: int, seed: int, fronto: bool = False) -> list[np.ndarray]:
    """Camera poses around the board: distances 0.35-0.7 m, board tilted up to 40 deg,
    aimed off-centre so the board visits every part of the image (where distortion is)."""
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(n):
        d = rng.uniform(0.35, 0.7)
        az, el = (0.0, 0.0) if fronto else (rng.uniform(-0.7, 0.7), rng.uniform(-0.5, 0.5))
        pos = d * np.array([math.sin(az) * math.cos(el), -math.cos(az) * math.cos(el), math.sin(el)])
        # aim away from the board so it lands off-centre in the image
        off = rng.uniform(-1, 1, 3) * np.array([0.22, 0.0, 0.12]) * d * (0.5 if fronto else 1.0)
        poses.append(_look_at(pos, off, 0.0 if fronto else rng.uniform(-0.3, 0.3)))
    return poses


def _stream_images(poses) -> list[np.ndarray]:
    """Render, encode as the drone's H.264 stream, decode as the link does."""
    renderer = Renderer(_scene(), TRUE)
    enc = VideoEncoder(fps=30)
    framer, dec = PaveFramer(), H264Decoder()
    out = []
    for k, T in enumerate(poses):
        img = renderer.render(T, noise_seed=k)
        for _ in range(3):  # hold each view a few frames, as an operator would
            for header, payload in framer.feed(enc.encode(img, k, 33 * k)):
                gray = dec.decode(header, payload)
                if gray is not None:
                    last = gray
        out.append(last)
    return out


def _write(folder, images):
    folder.mkdir(exist_ok=True)
    for k, img in enumerate(images):
        cv2.imwrite(str(folder / f"view{k:02d}.png"), img)
    return folder


@pytest.fixture(scope="module")
def calibration_run(tmp_path_factory):
    folder = _write(tmp_path_factory.mktemp("views") / "img", _stream_images(_views(30, seed=7)))
    out = folder.parent / "cal.toml"
    assert calibrate_main(["--images", str(folder), "--board", "9x6", "--square", str(SQUARE_M),
                           "--out", str(out)]) == 0
    return out


def test_recovers_intrinsics_within_one_percent(calibration_run):
    cam = load_calibration(calibration_run)
    for key in ("fx", "fy", "cx", "cy"):
        got, want = getattr(cam, key), getattr(TRUE, key)
        assert abs(got - want) / want < 0.01, f"{key}: {got:.2f} vs {want:.2f}"
    text = calibration_run.read_text()
    rms = float(text.split("rms_px = ")[1].split()[0])
    print(f"calibration: fx {cam.fx:.2f} fy {cam.fy:.2f} cx {cam.cx:.2f} cy {cam.cy:.2f} "
          f"k1 {cam.k1:.4f} k2 {cam.k2:.4f} rms {rms:.3f} px")
    assert rms < 0.5


def test_distortion_good_enough_to_undistort(calibration_run):
    # the recovered model maps image points to the same rays as the true one
    cam = load_calibration(calibration_run)
    rng = np.random.default_rng(1)
    uv = np.stack([rng.uniform(20, 620, 400), rng.uniform(15, 345, 400)], axis=1)
    reproj = TRUE.project(cam.unproject(uv))
    err = np.sqrt(np.mean(np.sum((reproj - uv) ** 2, axis=1)))
    print(f"ray reprojection RMS through the true model: {err:.3f} px")
    assert err < 0.5


def test_errors_say_what_to_do(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CalibrationError, match="no images"):
        calibrate_main(["--images", str(empty), "--out", str(tmp_path / "c.toml")])
    blank = _write(tmp_path / "blank", [np.full((360, 640), 100, np.uint8)] * 3)
    with pytest.raises(CalibrationError, match="no 9x6 chessboard found"):
        calibrate_main(["--images", str(blank), "--out", str(tmp_path / "c.toml")])
    few = _write(tmp_path / "few", _stream_images(_views(4, seed=3)))
    with pytest.raises(CalibrationError, match="at least 8"):
        calibrate_main(["--images", str(few), "--square", str(SQUARE_M), "--out", str(tmp_path / "c.toml")])
    mixed = _write(tmp_path / "mixed", [np.zeros((360, 640), np.uint8), np.zeros((480, 640), np.uint8)])
    with pytest.raises(CalibrationError, match="calibrate one resolution"):
        calibrate_main(["--images", str(mixed), "--out", str(tmp_path / "c.toml")])


def test_fronto_parallel_views_are_degenerate(tmp_path):
    flat = _write(tmp_path / "flat", _stream_images(_views(16, seed=5, fronto=True)))
    with pytest.raises(CalibrationError, match="fronto-parallel"):
        calibrate_main(["--images", str(flat), "--square", str(SQUARE_M), "--out", str(tmp_path / "c.toml")])

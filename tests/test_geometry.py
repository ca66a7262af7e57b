import math

import numpy as np
import pytest

from dronehold import geometry as g
from dronehold.camera import Camera
from dronehold.config import CameraSettings
from dronehold.errors import MessageError
from dronehold.frames import WorldFromMap


def test_conventions():
    # yaw 90 deg clockwise: nose points along world +x
    R = g.R_world_from_body(0.0, 0.0, math.radians(90))
    assert np.allclose(R @ [0, 1, 0], [1, 0, 0], atol=1e-12)
    # pitch negative = nose down
    R = g.R_world_from_body(0.0, math.radians(-10), 0.0)
    assert (R @ [0, 1, 0])[2] < 0
    # roll positive = right side down
    R = g.R_world_from_body(math.radians(10), 0.0, 0.0)
    assert (R @ [1, 0, 0])[2] < 0


def test_euler_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(100):
        r, p, y = rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-3.1, 3.1)
        assert np.allclose(g.euler_from_R_world_from_body(g.R_world_from_body(r, p, y)), (r, p, y))


def test_camera_pose_round_trip_and_forward_axis():
    T = g.T_world_from_cam(np.array([1.0, 2.0, 1.0]), 0.05, -0.1, 0.7, 0.2)
    p, r, pi, y = g.body_from_camera_pose(T, 0.2)
    assert np.allclose(p, [1, 2, 1]) and np.allclose((r, pi, y), (0.05, -0.1, 0.7))
    T0 = g.T_world_from_cam(np.zeros(3), 0, 0, 0, 0.2)
    assert np.allclose(T0[:3, 2], [0, 1, 0])  # optical axis = body forward
    assert np.allclose(T0[:3, 3], [0, 0.2, 0])


def test_quaternion_and_se3():
    rng = np.random.default_rng(2)
    for _ in range(50):
        w = rng.normal(size=3)
        R = g.so3_exp(w)
        assert np.allclose(g.R_from_quat(g.quat_from_R(R)), R)
        assert np.allclose(g.so3_exp(g.so3_log(R)), R)


def test_projection_round_trip_with_distortion():
    cam = Camera.from_settings(CameraSettings())
    rng = np.random.default_rng(3)
    uv = np.stack([rng.uniform(0, 639, 500), rng.uniform(0, 359, 500)], axis=1)
    rays = cam.unproject(uv)
    assert np.abs(cam.project(rays * 3.0) - uv).max() < 1e-6


def test_world_from_map_inverse():
    a = WorldFromMap(1.3, g.so3_exp(np.array([0.1, 0.2, -0.3])), np.array([1.0, -2.0, 0.5]))
    b = WorldFromMap.from_list(a.to_list())
    T = g.T_world_from_cam(np.array([0.3, 0.2, 1.0]), 0.0, 0.1, 0.4, 0.2)
    assert np.allclose(b.world_from_map_pose(b.map_from_world_pose(T, 0.8), 0.8), T)


def test_calibration_file_round_trip(tmp_path):
    import pytest
    from dronehold.camera import calibration_toml, load_calibration
    from dronehold.errors import ConfigError
    cam = Camera.from_settings(CameraSettings())
    p = tmp_path / "cal.toml"
    p.write_text(calibration_toml(cam, rms_px=0.3, views=20))
    assert load_calibration(p) == cam
    p.write_text("[camera]\nwidth = 640\n")
    with pytest.raises(ConfigError, match="camera.height"):
        load_calibration(p)


def test_pose16_round_trip_and_refusals():
    T = g.T_world_from_cam(np.array([0.3, -1.0, 1.2]), 0.1, -0.2, 0.7, 0.2)
    v = g.pose16(T)
    assert len(v) == 16 and all(type(x) is float for x in v)
    np.testing.assert_array_equal(g.pose_from16(v, "pose"), T)
    for bad, word in (([1.0] * 15, "16 numbers"), (["a"] * 16, "non-numbers"),
                      (g.pose16(2.0 * T), "rigid"), ([float("nan")] * 16, "rigid")):
        with pytest.raises(MessageError, match=word):
            g.pose_from16(bad, "pose")

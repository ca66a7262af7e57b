"""`dronehold vo` inputs and outputs: image folders, times, calibration flips, TUM files, clear errors."""

import cv2
import numpy as np
import pytest

from dronehold.camera import Camera, calibration_toml
from dronehold.errors import DroneholdError
from dronehold.geometry import so3_exp
from dronehold.app import vo

CAM = Camera(64, 48, 50.0, 50.0, 31.5, 20.0, -0.1, 0.01, 0.001, 0.0, 0.0)


def _folder(tmp_path, n=3, size=(48, 64)):
    d = tmp_path / "imgs"
    d.mkdir()
    rng = np.random.default_rng(0)
    for i in range(n):
        cv2.imwrite(str(d / f"f{i:03d}.png"), rng.integers(0, 255, size, dtype=np.uint8))
    (d / "notes.txt").write_text("not an image")
    return d


def test_lists_images_sorted_and_reads_times(tmp_path):
    d = _folder(tmp_path)
    files = vo.list_images(d)
    assert [f.name for f in files] == ["f000.png", "f001.png", "f002.png"]
    (tmp_path / "t1.txt").write_text("# times\n0.0\n0.05\n0.1\n")
    assert vo.read_times(tmp_path / "t1.txt", files) == [0.0, 0.05, 0.1]
    (tmp_path / "t2.txt").write_text("10.2 imgs/f002.png\n10.0 imgs/f000.png\n10.1 imgs/f001.png\n")
    assert vo.read_times(tmp_path / "t2.txt", files) == [10.0, 10.1, 10.2]
    (tmp_path / "t3.txt").write_text("0.0\n0.1\n")
    with pytest.raises(DroneholdError, match="2 times for 3 images"):
        vo.read_times(tmp_path / "t3.txt", files)
    (tmp_path / "t4.txt").write_text("0.0\n0.1\n0.1\n")
    with pytest.raises(DroneholdError, match="increase"):
        vo.read_times(tmp_path / "t4.txt", files)


def test_empty_folder_and_bad_images_are_clear_errors(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DroneholdError, match="no images"):
        vo.list_images(tmp_path / "empty")
    with pytest.raises(DroneholdError, match="not a folder"):
        vo.list_images(tmp_path / "missing")
    d = _folder(tmp_path, size=(40, 64))
    with pytest.raises(DroneholdError, match="calibration is 64x48"):
        list(vo.iter_images(vo.list_images(d), CAM, False))
    (d / "zz.png").write_bytes(b"garbage")
    files = vo.list_images(d)
    with pytest.raises(DroneholdError, match="cannot read"):
        list(vo.iter_images(files[-1:], CAM, False))


def test_calibration_flip(tmp_path):
    p = tmp_path / "cal.toml"
    p.write_text(calibration_toml(CAM, flip_y=True))
    cam, flip = vo.load_vo_camera(p)
    assert flip and cam == CAM
    neg = Camera(64, 48, 50.0, -50.0, 31.5, 20.0)
    p.write_text(calibration_toml(neg))
    cam, flip = vo.load_vo_camera(p)
    assert flip and cam.fy == 50.0 and cam.cy == pytest.approx(47 - 20.0)
    # a flipped image with the converted camera sees a point where the original camera did
    X = np.array([[0.1, -0.2, 1.0]])
    u, v = neg.project(X)[0]
    u2, v2 = cam.project(X)[0]
    assert u2 == pytest.approx(u) and v2 == pytest.approx(47 - v)
    d = _folder(tmp_path, n=1)
    raw = cv2.imread(str(vo.list_images(d)[0]), cv2.IMREAD_GRAYSCALE)
    (img,) = vo.iter_images(vo.list_images(d), cam, True)
    np.testing.assert_array_equal(img, raw[::-1])


def test_tum_roundtrip(tmp_path):
    T = np.eye(4)
    T[:3, :3] = so3_exp(np.array([0.1, 0.2, -0.3]))
    T[:3, 3] = [1.0, 2.0, 3.0]
    vo.write_tum(tmp_path / "traj.txt", [0.5, 1.0], [np.eye(4), T])
    t, xyz = vo.read_tum(tmp_path / "traj.txt")
    np.testing.assert_allclose(t, [0.5, 1.0])
    np.testing.assert_allclose(xyz[1], [1.0, 2.0, 3.0])
    line = (tmp_path / "traj.txt").read_text().splitlines()[2].split()
    q = np.array([float(v) for v in line[4:]])
    from dronehold.geometry import R_from_quat
    np.testing.assert_allclose(R_from_quat(q), T[:3, :3], atol=1e-5)
    (tmp_path / "bad.txt").write_text("1 2 3\n")
    with pytest.raises(DroneholdError):
        vo.read_tum(tmp_path / "bad.txt")

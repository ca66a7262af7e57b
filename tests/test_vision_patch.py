"""Pyramid, FAST corners and the 8x8 patch tools on a smooth random texture."""

import cv2
import numpy as np
import pytest

from dronehold.errors import DroneholdError
from dronehold.vision import patch, pyramid


def texture(seed=1, w=640, h=360):
    rng = np.random.default_rng(seed)
    img = rng.uniform(0, 255, (h // 4, w // 4)).astype(np.float32)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_CUBIC)
    img = cv2.GaussianBlur(img, (0, 0), 1.2)
    return np.clip(img, 0, 255).astype(np.uint8)


def test_pyramid_levels_corners_and_coordinates():
    img = texture()
    pyr = pyramid.build_pyramid(img, 4, (10, 15, 15, 10))
    assert [lv.image.shape for lv in pyr.levels] == [(360, 640), (180, 320), (90, 160), (45, 80)]
    assert all(n > 10 for n in pyr.corners_per_level)
    for lv in pyr.levels:
        h, w = lv.image.shape
        assert lv.corners[:, 0].min() >= pyramid.CORNER_BORDER_PX and lv.corners[:, 0].max() < w - pyramid.CORNER_BORDER_PX
        assert lv.corners[:, 1].max() < h - pyramid.CORNER_BORDER_PX
    # a higher threshold finds fewer corners
    strict = pyramid.build_pyramid(img, 4, (40, 40, 40, 40))
    assert strict.corners_per_level[0] < pyr.corners_per_level[0]
    uv = np.array([[10.0, 20.0], [639.0, 359.0]])
    assert np.allclose(pyramid.from_level(pyramid.to_level(uv, 3), 3), uv)
    assert np.allclose(pyramid.to_level(np.array([[1.5, 1.5]]), 1), [[0.5, 0.5]])  # 2x2 block centre


def test_shi_tomasi_filter_keeps_strong_corners():
    img = texture()
    pyr = pyramid.build_pyramid(img, 2, (10, 10), min_shi_tomasi=20.0)
    assert all(np.all(lv.scores >= 20.0) for lv in pyr.levels)
    capped = pyramid.build_pyramid(img, 2, (10, 10), max_corners_per_level=25)
    assert capped.corners_per_level == [25, 25]


def test_bad_images_raise_clear_errors():
    with pytest.raises(DroneholdError):
        pyramid.build_pyramid(np.zeros((360, 640, 3), np.uint8), 4, (10, 15, 15, 10))
    with pytest.raises(DroneholdError):
        pyramid.as_gray_image(b"\0" * 10, 640, 360)
    with pytest.raises(DroneholdError):
        pyramid.build_pyramid(np.zeros((360, 640), np.uint8), 4, (10, 10))


def test_identity_warp_equals_extraction_and_zmssd_ignores_brightness():
    img = texture()
    c = np.array([[100, 50], [300, 200], [600, 300]])
    ext = patch.extract_patches(img, c)
    warped = patch.warp_patches(img, c, np.tile(np.eye(2), (3, 1, 1))).reshape(3, -1)
    assert np.allclose(ext, warped, atol=1e-3)
    assert np.allclose(patch.zmssd(ext, ext + 17.0), 0.0, atol=1e-2)
    assert np.all(patch.zmssd(ext, np.roll(ext, 1, axis=0)) > 1000.0)
    with pytest.raises(DroneholdError):
        patch.extract_patches(img, np.array([[1, 1]]))


def test_affine_warp_matches_rotated_and_scaled_view():
    img = texture(2)
    centre = (320.0, 180.0)
    M = cv2.getRotationMatrix2D(centre, 25.0, 1.3)            # new = A @ old + b
    rotated = cv2.warpAffine(img, M, (640, 360), flags=cv2.INTER_LINEAR)
    A = M[:, :2]
    pts = np.array([[300.0, 170.0], [350.0, 200.0], [280.0, 150.0]])
    pts_new = pts @ A.T + M[:, 2]
    # sampling the ORIGINAL with A^-1 reproduces the patch seen in the rotated image
    ref = patch.warp_patches(rotated, pts_new, np.tile(np.eye(2), (3, 1, 1)))
    warped = patch.warp_patches(img, pts, np.tile(np.linalg.inv(A), (3, 1, 1)))
    plain = patch.warp_patches(img, pts, np.tile(np.eye(2), (3, 1, 1)))
    good = patch.zmssd(ref, warped)
    bad = patch.zmssd(ref, plain)
    assert np.all(good < 0.15 * bad)
    assert np.all(good / 64 < 40.0)


def test_subpixel_refinement_finds_a_known_shift():
    img = texture(3)
    shift = np.array([0.37, -0.61])
    M = np.array([[1.0, 0.0, shift[0]], [0.0, 1.0, shift[1]]])
    moved = cv2.warpAffine(img, M, (640, 360), flags=cv2.INTER_CUBIC)
    pyr = pyramid.build_pyramid(img, 1, (20,))
    c = pyr.levels[0].corners
    c = c[(c[:, 0] > 20) & (c[:, 0] < 620) & (c[:, 1] > 20) & (c[:, 1] < 340)][:50]
    templates = patch.warp_patches(img, c, np.tile(np.eye(2), (len(c), 1, 1)), border=1)
    pos, ok, ssd = patch.refine_subpixel(moved, templates, c.astype(float), iterations=8)
    assert ok.mean() > 0.9
    err = np.abs(pos[ok] - (c[ok] + shift))
    assert np.median(err) < 0.05 and err.max() < 0.3
    assert np.median(ssd[ok]) / 64 < 20.0


def test_plane_steps_and_affine_warps_for_a_pure_zoom():
    from dronehold.camera import Camera
    cam = Camera(640, 360, 500.0, 500.0, 320.0, 180.0)
    X = np.array([[0.1, -0.05, 2.0], [-0.3, 0.2, 2.5]])
    uv = cam.project(X)
    du, dv = patch.patch_plane_steps(cam, uv, np.eye(4), X)
    # one source pixel at depth z is about z/f map units on the patch plane (which faces the camera)
    assert np.allclose(np.linalg.norm(du, axis=1), X[:, 2] / 500.0, rtol=0.02)
    T_cam_from_map = np.eye(4)
    T_cam_from_map[2, 3] = -1.0                                 # camera 1 unit closer: bigger by z/(z-1)
    A = patch.affine_warps(cam, T_cam_from_map, X, du, dv)
    for i, z in enumerate(X[:, 2]):
        assert np.allclose(A[i], np.eye(2) * z / (z - 1.0), atol=0.03)

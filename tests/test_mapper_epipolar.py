"""Epipolar search: finds planted matches at the right depth, only inside the depth range;
re-finding existing points in a new keyframe."""

import cv2
import numpy as np

from dronehold.camera import Camera
from dronehold.mapper.associate import find_points
from dronehold.mapper.epipolar import EpipolarParams, search_new_points
from dronehold.mapper.map import Map

CAM = Camera(640, 360, 500.0, 500.0, 319.5, 179.5)
DEPTH_M = 4.0
BASELINE_M = 0.2
SHIFT_PX = 500.0 * BASELINE_M / DEPTH_M      # 25 px


def _texture(seed=0, w=640 + 64, h=360):
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w), np.float32)
    for _ in range(600):
        cv2.circle(img, (int(rng.integers(0, w)), int(rng.integers(0, h))), int(rng.integers(2, 9)),
                   float(rng.uniform(40, 220)), -1)
    return cv2.GaussianBlur(img, (0, 0), 1.0).clip(0, 255).astype(np.uint8)


def _two_keyframes():
    """A fronto-parallel textured plane at 4 m seen by two cameras 20 cm apart:
    the second image is the first shifted left by f*b/Z = 25 px."""
    tex = _texture()
    ref_img = np.ascontiguousarray(tex[:, 20:20 + 640])
    new_img = np.ascontiguousarray(tex[:, 20 + int(SHIFT_PX):20 + int(SHIFT_PX) + 640])
    m = Map(CAM, 1, levels=4, fast_thresholds=(10, 15, 15, 10))
    ref = m.add_keyframe(ref_img, np.eye(4))
    T_new = np.eye(4)
    T_new[0, 3] = BASELINE_M
    new = m.add_keyframe(new_img, T_new)
    return m, ref, new


def test_epipolar_search_finds_planted_matches():
    m, ref, new = _two_keyframes()
    pts = search_new_points(CAM, new, ref, 1.0, 16.0)
    assert len(pts) > 100
    assert set(np.unique(pts.level)) >= {0, 1}
    disparity = pts.uv_ref - pts.uv_new
    np.testing.assert_allclose(np.median(disparity, axis=0), [SHIFT_PX, 0.0], atol=0.2)
    # triangulated on the plane
    assert np.median(np.abs(pts.xyz[:, 2] - DEPTH_M)) < 0.05
    assert np.mean(np.abs(pts.xyz[:, 2] - DEPTH_M) < 0.3) > 0.95


def test_epipolar_search_respects_depth_range():
    m, ref, new = _two_keyframes()
    # the plane is at 4 m: a search at 10-20 m looks at disparities of 5-10 px only
    pts = search_new_points(CAM, new, ref, 10.0, 20.0)
    assert len(pts) < 10


def test_existing_points_exclude_corners():
    m, ref, new = _two_keyframes()
    # try every corner, both times (levels 1-2 keep the test quick)
    every = EpipolarParams(max_candidates_per_level=100000, levels=(1, 2))
    first = search_new_points(CAM, new, ref, 1.0, 16.0, params=every)
    again = search_new_points(CAM, new, ref, 1.0, 16.0, existing_uv_new=first.uv_new, existing_level_new=first.level,
                              params=every)
    assert len(first) > 100
    assert len(again) < 0.05 * len(first)
    assert again.n_candidates < 0.6 * first.n_candidates


def test_find_points_refinds_map_points_in_a_new_keyframe():
    m, ref, new = _two_keyframes()
    pts = search_new_points(CAM, new, ref, 1.0, 16.0)
    for k in range(len(pts)):
        p = m.add_point(pts.xyz[k], new.id, int(pts.level[k]), pts.uv_new[k])
        m.add_observation(p.id, new.id, pts.uv_new[k], int(pts.level[k]))
    # a third keyframe 10 cm further right: the plane shifts another 12.5 px
    tex = _texture()
    shift3 = int(round(SHIFT_PX * 1.5))
    img3 = np.ascontiguousarray(tex[:, 20 + shift3:20 + shift3 + 640])
    T3 = np.eye(4)
    T3[0, 3] = BASELINE_M * 1.5 + (shift3 - SHIFT_PX * 1.5) * DEPTH_M / 500.0
    kf3 = m.add_keyframe(img3, T3)
    found = find_points(CAM, m, kf3, sorted(m.points))
    # points whose prediction stays inside the image (the view moved 12 px) are found
    assert len(found.point_ids) > 0.8 * len(m.points)
    # found where the geometry says
    X = np.array([m.points[int(i)].xyz for i in found.point_ids])
    pred = CAM.project(X - T3[:3, 3])
    assert np.median(np.linalg.norm(found.uv - pred, axis=1)) < 0.5

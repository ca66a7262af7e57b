"""Two-view initialisation: 5-point essential matrix + RANSAC, triangulation, clear failures."""

from pathlib import Path

import numpy as np
import pytest

from dronehold.camera import Camera
from dronehold.config import Settings
from dronehold.geometry import invert, so3_exp, so3_log
from dronehold.bench.synthetic_map import hover_pose
from dronehold.vision.twoview import InitError, initialise_two_view

CAM = Camera.from_settings(Settings().camera)
REPO = Path(__file__).resolve().parent.parent


def _synthetic_matches(T_cam2_from_cam1, n=300, seed=0, noise_px=0.3, outliers=0):
    rng = np.random.default_rng(seed)
    X1 = np.column_stack([rng.uniform(-2, 2, n), rng.uniform(-1, 1, n), rng.uniform(2.5, 6.0, n)])
    X2 = X1 @ T_cam2_from_cam1[:3, :3].T + T_cam2_from_cam1[:3, 3]
    uv1 = CAM.project(X1) + rng.normal(0, noise_px, (n, 2))
    uv2 = CAM.project(X2) + rng.normal(0, noise_px, (n, 2))
    uv2[:outliers] = rng.uniform([0, 0], [CAM.width, CAM.height], (outliers, 2))
    keep = CAM.in_image(uv1) & CAM.in_image(uv2)
    return uv1[keep], uv2[keep], X1[keep]


def test_recovers_known_relative_pose_synthetic():
    T_map_from_cam2 = np.eye(4)
    T_map_from_cam2[:3, :3] = so3_exp(np.array([0.01, -0.03, 0.02]))
    T_map_from_cam2[:3, 3] = [0.1, 0.01, -0.005]        # ~10 cm to the right
    T21 = invert(T_map_from_cam2)
    uv1, uv2, X1 = _synthetic_matches(T21, outliers=30)
    res = initialise_two_view(CAM, None, None, 0.1, matches=(uv1, uv2))
    rot_err_deg = np.degrees(np.linalg.norm(so3_log(res.T_cam2_from_cam1[:3, :3] @ T21[:3, :3].T)))
    t_true = T21[:3, 3] / np.linalg.norm(T21[:3, 3])
    t_est = res.T_cam2_from_cam1[:3, 3]
    assert rot_err_deg < 0.1
    # 0.3 px noise over a 10 cm baseline: the direction is good to a few degrees
    assert np.degrees(np.arccos(np.clip(t_est @ t_true / np.linalg.norm(t_est), -1, 1))) < 4.0
    assert np.linalg.norm(t_est) == pytest.approx(0.1)
    # points: the true scale is |t| = 0.1005, so they match up to that ratio
    s = np.linalg.norm(T21[:3, 3]) / 0.1
    assert len(res.points_xyz) > 200
    # the planted outliers are not in the map
    assert res.n_inliers < len(uv1) - 20
    idx = [int(np.argmin(np.linalg.norm(uv1 - u, axis=1))) for u in res.uv1]
    rel = np.linalg.norm(res.points_xyz * s - X1[idx], axis=1) / X1[idx, 2]
    # depth from a 10 cm baseline at 2.5-6 m with 0.3 px noise: several per cent
    assert np.median(rel) < 0.1


def test_rendered_room_two_views():
    """Two simulator renders 10 cm apart (the init move of the reference thesis, Škoda 2014): KLT + 5-point."""
    from dronehold.sim.render import Renderer
    from dronehold.sim.scene import Scene

    r = Renderer(Scene.load(REPO / "etc" / "scenes" / "room.toml"), CAM)
    T_w_c1, T_w_c2 = hover_pose(0.0), hover_pose(0.1)
    res = initialise_two_view(CAM, r.render(T_w_c1, noise_seed=1), r.render(T_w_c2, noise_seed=2), 0.1)
    T21 = invert(T_w_c2) @ T_w_c1
    rot_err_deg = np.degrees(np.linalg.norm(so3_log(res.T_cam2_from_cam1[:3, :3] @ T21[:3, :3].T)))
    cosang = res.T_cam2_from_cam1[:3, 3] @ T21[:3, 3] / (0.1 * np.linalg.norm(T21[:3, 3]))
    assert rot_err_deg < 0.3
    assert np.degrees(np.arccos(min(cosang, 1.0))) < 5.0
    assert len(res.points_xyz) > 300
    # map depths (metric here, since the true move is the assumed 10 cm) match the render
    depths = res.points_xyz[:, 2]
    assert 0.5 < np.median(depths) < 5.0


def test_real_capture_hovering_drone_reports_low_parallax(ardrone_data):
    """The real capture is a drone standing on a desk: frames barely move, and the
    initialisation must say so (not crash, not build a bogus map)."""
    from dronehold.link.video import H264Decoder
    from dronehold.protocol.pave import PaveFramer

    dec = H264Decoder()
    frames = [im for h, p in PaveFramer().feed((ardrone_data / "video-pave64.bin").read_bytes())
              if (im := dec.decode(h, p)) is not None]
    assert len(frames) >= 10
    with pytest.raises(InitError) as exc:
        initialise_two_view(CAM, frames[0], frames[-1], 0.1)
    assert exc.value.reason == "low_parallax"


def test_too_little_parallax_is_a_clear_failure():
    T21 = np.eye(4)
    T21[:3, 3] = [-0.001, 0, 0]          # 1 mm
    uv1, uv2, _ = _synthetic_matches(T21, noise_px=0.05)
    with pytest.raises(InitError) as exc:
        initialise_two_view(CAM, None, None, 0.1, matches=(uv1, uv2))
    assert exc.value.reason == "low_parallax"
    assert "parallax" in str(exc.value)


def test_pure_rotation_is_rejected():
    T21 = np.eye(4)
    T21[:3, :3] = so3_exp(np.array([0.0, 0.04, 0.0]))     # 2.3 deg pan, no translation
    uv1, uv2, _ = _synthetic_matches(T21, noise_px=0.2)
    with pytest.raises(InitError) as exc:
        initialise_two_view(CAM, None, None, 0.1, matches=(uv1, uv2))
    assert exc.value.reason in ("low_parallax", "degenerate")


def test_too_few_matches():
    T21 = np.eye(4)
    T21[:3, 3] = [-0.1, 0, 0]
    uv1, uv2, _ = _synthetic_matches(T21, n=20)
    with pytest.raises(InitError) as exc:
        initialise_two_view(CAM, None, None, 0.1, matches=(uv1, uv2))
    assert exc.value.reason == "few_matches"


def test_blank_images_have_too_few_corners():
    img = np.full((CAM.height, CAM.width), 128, np.uint8)
    with pytest.raises(InitError) as exc:
        initialise_two_view(CAM, img, img, 0.1)
    assert exc.value.reason == "few_corners"


def _axis_scales(res, uv1, X1):
    """Per-axis least-squares slope of the initial map's points against the true ones
    (camera 1 frame: x lateral, y vertical, z depth), about their centroids."""
    index = {tuple(np.round(p, 6)): i for i, p in enumerate(uv1)}
    true = X1[[index[tuple(np.round(p, 6))] for p in res.uv1]]
    a, r = true - true.mean(axis=0), res.points_xyz - res.points_xyz.mean(axis=0)
    return np.sum(a * r, axis=0) / np.sum(a * a, axis=0)


def test_initial_map_shape_at_the_shipped_parallax():
    """What a small-parallax init does to the map's shape (docs/scale.md): a 10 cm
    sideways move over 2.5-6 m (median 1.2 deg, what the tracker's auto-init accepts)
    leaves the depth axis free to stretch against the lateral ones (bas-relief
    ambiguity), but the two image-plane axes (lateral, vertical) keep their ratio:
    the init cannot make the vertical scale 10-20 % off the horizontal one."""
    rng = np.random.default_rng(21)
    ratios = []
    for seed in range(20):
        T21 = np.eye(4)
        T21[:3, :3] = so3_exp(np.radians(rng.normal(0.0, 0.5, 3)))
        T21[:3, 3] = -T21[:3, :3] @ np.array([0.1, 0.0, 0.0])
        uv1, uv2, X1 = _synthetic_matches(T21, seed=100 + seed)
        prior = so3_exp(np.radians(rng.normal(0.0, 0.2, 3))) @ T21[:3, :3]     # the EKF's attitude, 0.2 deg
        res = initialise_two_view(CAM, None, None, 0.1, matches=(uv1, uv2), R21_prior=prior)
        s = _axis_scales(res, uv1, X1)
        ratios.append((s[1] / s[0], s[2] / s[0], res.median_parallax_deg))
    vertical, depth, parallax = (np.array(c) for c in zip(*ratios))
    lo, hi = np.percentile(depth, [10, 90])
    print(f"median parallax {np.median(parallax):.2f} deg; vertical/lateral 10-90 % "
          f"{np.percentile(vertical, 10):.3f}-{np.percentile(vertical, 90):.3f}, depth/lateral {lo:.3f}-{hi:.3f}")
    assert 1.0 < np.median(parallax) < 1.5
    assert np.all(np.abs(vertical - 1.0) < 0.03)
    assert 0.85 < lo < 1.0 < hi < 1.15          # depth does stretch, by several %

"""Map initialisation at the small baselines of the reference thesis (Škoda 2014): the triangulation angle of two
views (`twoview.views_parallax_deg`), the initialisation's pose at 10 cm over a deep
scene, and the tracker's second init keyframe by angle in the far facade."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from dronehold import config, geometry
from dronehold.camera import camera_from_settings_or_file
from dronehold.geometry import rot_x, rot_y
from dronehold.vision.twoview import InitError, initialise_two_view, views_parallax_deg
from dronehold.messages import Frame, Keyframe, OperatorRequest
from dronehold.tracker.stage import AUTO_INIT_PARALLAX_PX, INIT_REQUEST_MIN_DEG, TrackerStage


@pytest.fixture(scope="module")
def cam():
    return camera_from_settings_or_file(config.Settings())


def _views(cam, depth_m, baseline_m, yaw_deg, seed, noise_px=0.2, n=300):
    """Pixels of n random points (depths in depth_m) seen from the origin and from a camera
    moved baseline_m to the right and turned yaw_deg; and the true median angle."""
    rng = np.random.default_rng(seed)
    X = np.c_[rng.uniform(-3, 3, n), rng.uniform(-1.5, 1.5, n), rng.uniform(*depth_m, n)]
    X[:, :2] *= X[:, 2:3] / 9.0                     # inside the field of view at every depth
    R = rot_y(math.radians(yaw_deg)) @ rot_x(math.radians(yaw_deg / 3))
    uv1 = cam.project(X) + rng.normal(0, noise_px, (n, 2))
    uv2 = cam.project((X - [baseline_m, 0, 0]) @ R.T) + rng.normal(0, noise_px, (n, 2))
    true_deg = float(np.degrees(np.median(np.arctan2(baseline_m, X[:, 2]))))
    return uv1, uv2, true_deg


@pytest.mark.parametrize("depth_m,baseline_m,yaw_deg,min_good", [((8, 10), 0.15, 0.0, 18), ((2, 4), 0.1, -1.0, 19),
                                                                  ((2, 10), 0.15, 3.0, 16), ((8, 10), 0.2, 1.0, 14)])
def test_views_parallax_matches_the_true_angle(cam, depth_m, baseline_m, yaw_deg, min_good):
    """Over 20 random scenes the angle is within 20 % of the truth in (nearly) all: with the
    5-point solution alone (then refined), 13 of 20 far-facade pairs (15 cm at 8-10 m) read
    below 80 % of it, most near 0.05 deg (the move taken for a rotation)."""
    ratios = []
    for seed in range(20):
        uv1, uv2, true_deg = _views(cam, depth_m, baseline_m, yaw_deg, seed=seed)
        ratios.append(views_parallax_deg(cam, uv1, uv2) / true_deg)
    ratios = np.array(ratios)
    assert np.count_nonzero(np.abs(ratios - 1.0) < 0.2) >= min_good, ratios.round(2)
    assert abs(float(np.median(ratios)) - 1.0) < 0.1


def test_views_parallax_is_zero_without_motion_or_matches(cam):
    uv1, _, _ = _views(cam, (2, 10), 0.1, 0.0, seed=1)
    assert views_parallax_deg(cam, uv1, uv1 + 0.1) == 0.0             # the same view
    assert views_parallax_deg(cam, uv1[:10], uv1[:10] + 5.0) == 0.0   # too few matches
    assert views_parallax_deg(cam, uv1, uv1[:-1]) == 0.0              # mismatched arrays


def test_fifteen_centimetres_at_the_facade_initialise(cam):
    """The 5-point solution alone read this pair (15 cm at 8-10 m, true median 0.96 deg) as
    0.06 deg and refused it: it traded the sideways move for a rotation."""
    uv1, uv2, true_deg = _views(cam, (8, 10), 0.15, 0.0, seed=0)
    res = initialise_two_view(cam, None, None, 0.1, matches=(uv1, uv2))
    assert res.median_parallax_deg == pytest.approx(true_deg, rel=0.2)
    t_dir = -res.T_cam2_from_cam1[:3, :3].T @ res.T_cam2_from_cam1[:3, 3] / 0.1   # camera 2's centre
    assert t_dir[0] > 0.98                                                          # to the right
    # a much smaller move still fails with the reason
    uv1, uv2, _ = _views(cam, (8, 10), 0.03, 0.0, seed=0)
    with pytest.raises(InitError) as exc:
        initialise_two_view(cam, None, None, 0.1, matches=(uv1, uv2))
    assert exc.value.reason == "low_parallax"


def test_a_requested_second_init_keyframe_waits_for_parallax_in_the_far_facade(cam):
    """10 m away a 2 cm move gives ~0.1 deg: the request made then is held until the camera
    has moved far enough for twice the mapper's minimum angle, and goes then."""
    from dronehold.sim.render import Renderer
    from dronehold.sim.scene import Scene

    settings = config.Settings()
    scene = Scene.load(config.SCENES_DIR / "facade.toml")
    renderer = Renderer(scene, cam)
    st = TrackerStage(settings, cam)
    st.handle(OperatorRequest(t=0.0, action="init_map"))
    sent_at_m = None
    for i in range(0, 91):
        x = 0.004 * i                                              # 0.36 m over 3 s
        if i == 5:
            st.handle(OperatorRequest(t=i / 30, action="keyframe"))  # pressed after 2 cm
        T = geometry.T_world_from_cam(np.array([x, 0.0, 0.85]), 0.0, 0.0, 0.0, 0.2)
        img = renderer.render(T, noise_seed=i)
        out = st.handle(Frame(t=i / 30, frame_number=i, width=img.shape[1], height=img.shape[0], image=img.tobytes()))
        if i > 0 and [m for m in out if isinstance(m, Keyframe) and m.reason == "init"]:
            sent_at_m = x
            break
    assert sent_at_m is not None, st.info()
    assert st.init_parallax_px < AUTO_INIT_PARALLAX_PX           # not the pixel rule
    assert st.init_parallax_deg >= INIT_REQUEST_MIN_DEG
    # 1.2 deg at the facade's 8-10 m (the ground is nearer) is roughly 12-25 cm
    assert 0.1 < sent_at_m < 0.3, sent_at_m


def test_a_requested_second_init_keyframe_goes_at_once_with_parallax_enough(cam):
    """The room at ~3 m: the thesis's 10 cm gives well over the angle, the request is not delayed."""
    from dronehold.sim.render import Renderer
    from dronehold.sim.scene import Scene

    settings = config.Settings().replace(mapper={"auto_init": False})
    renderer = Renderer(Scene.load(config.SCENES_DIR / "room.toml"), cam)
    st = TrackerStage(settings, cam)
    st.handle(OperatorRequest(t=0.0, action="init_map"))
    sent = []
    for i in range(0, 12):
        T = geometry.T_world_from_cam(np.array([0.01 * i, 0.0, 0.85]), 0.0, 0.0, 0.0, 0.2)
        img = renderer.render(T, noise_seed=i)
        if i == 10:
            st.handle(OperatorRequest(t=i / 30, action="keyframe"))
        out = st.handle(Frame(t=i / 30, frame_number=i, width=img.shape[1], height=img.shape[0], image=img.tobytes()))
        sent += [i for m in out if isinstance(m, Keyframe) and m.reason == "init" and i > 0]
    assert sent == [10], st.info()


@pytest.mark.parametrize("ekf_move_m,expected_baseline_m", [(0.2, 0.2), (0.08, 0.08), (1.0, 0.1), (None, 0.1)])
def test_map_scale_from_the_ekf_displacement_between_the_init_keyframes(cam, ekf_move_m, expected_baseline_m):
    """The map's two keyframes are as far apart (map units = metres) as the EKF says the camera
    moved; an implausible EKF figure (10 x the assumed 10 cm) or none gives the assumed 10 cm."""
    from dronehold.mapper.stage import MapperStage
    from dronehold.messages import MapUpdate, State
    from dronehold.sim.render import Renderer
    from dronehold.sim.scene import Scene

    settings = config.Settings()
    renderer = Renderer(Scene.load(config.SCENES_DIR / "room.toml"), cam)
    st = MapperStage(settings, cam)
    true_move_m = 0.15
    for i in range(21):                                  # EKF states 0..2 s, moving ekf_move_m over 1..2 s
        x = 0.0 if ekf_move_m is None else ekf_move_m * min(max(i / 10 - 1.0, 0.0), 1.0)
        st.handle(State(t=i / 10, x=x, z=1.0, flying=True))
    out = []
    for t, x in ((1.0, 0.0), (2.0, true_move_m)):
        img = renderer.render(geometry.T_world_from_cam(np.array([x, 0.0, 1.0]), 0.0, 0.0, 0.0, 0.2), noise_seed=int(t))
        out += st.handle(Keyframe(t=t, frame_number=int(t * 30), reason="init", width=img.shape[1], height=img.shape[0],
                                  image=img.tobytes()))
    assert [m for m in out if isinstance(m, MapUpdate) and m.reset], out
    kfs = st.maker.map.keyframes
    centres = [kfs[k].centre for k in sorted(kfs)]
    assert float(np.linalg.norm(centres[1] - centres[0])) == pytest.approx(expected_baseline_m, rel=1e-6)


def test_auto_init_waits_for_parallax_when_the_drone_only_sways(cam):
    """Wind sway turns the camera: the corners move well past the pixel rule with no baseline.
    The auto rule must not send a second keyframe the mapper will refuse (measured in the room
    with wind: 0.25 deg sent, refused, and the flight lost 23 s re-initialising); once the
    camera also translates, it goes."""
    from dronehold.sim.render import Renderer
    from dronehold.sim.scene import Scene

    renderer = Renderer(Scene.load(config.SCENES_DIR / "room.toml"), cam)
    st = TrackerStage(config.Settings(), cam)
    st.handle(OperatorRequest(t=0.0, action="init_map"))
    sent_at = None
    for i in range(0, 60):
        swayed = i < 30
        yaw = math.radians(min(i, 30) * 0.25)                       # turns 7.5 deg over 1 s, then holds
        x = 0.0 if swayed else 0.006 * (i - 30)                       # then slides sideways
        T = geometry.T_world_from_cam(np.array([x, 0.0, 0.85]), 0.0, 0.0, yaw, 0.2)
        img = renderer.render(T, noise_seed=i)
        out = st.handle(Frame(t=i / 30, frame_number=i, width=img.shape[1], height=img.shape[0], image=img.tobytes()))
        if i > 0 and [m for m in out if isinstance(m, Keyframe) and m.reason == "init"]:
            sent_at = i
            break
        if i == 29:
            assert st.init_parallax_px >= AUTO_INIT_PARALLAX_PX, st.info()   # the pixel rule has fired ...
            assert st.init_phase == "following"                              # ... and is held back
    assert sent_at is not None and sent_at > 30, (sent_at, st.info())
    assert st.init_parallax_deg >= INIT_REQUEST_MIN_DEG


def _gusty_room_pair():
    import json

    import cv2

    folder = Path(__file__).parent / "data" / "init_gusty_room"
    meta = json.loads((folder / "poses.json").read_text())
    ims = [cv2.imread(str(folder / f"kf{i}.png"), cv2.IMREAD_GRAYSCALE) for i in (1, 2)]
    T1, T2 = (np.array(meta[k]) for k in ("T_world_from_cam1_true", "T_world_from_cam2_true"))
    R21_true = T2[:3, :3].T @ T1[:3, :3]
    t21_true = T2[:3, :3].T @ (T1[:3, 3] - T2[:3, 3])
    return ims, R21_true, t21_true / np.linalg.norm(t21_true), np.array(meta["R_cam2_from_cam1_ekf"])


def _angle_deg(R):
    return math.degrees(float(np.linalg.norm(geometry.so3_log(R))))


def test_the_attitude_prior_picks_the_true_motion_of_a_gusty_init_pair(cam):
    """Two real pipeline keyframes (H.264, wind sway): 13.8 cm sideways + 1.0 deg. On the
    mapper's FAST corners, forward motion + 2.1 deg reprojects as well (0.107 vs 0.115 px) and
    won: 0.25 deg parallax, refused. With the EKF's relative rotation (0.3 deg off the truth)
    the true motion is kept; with a prior that is clearly wrong the image's answer stands."""
    from dronehold.mapper.mapper import MapMaker, spread_corners

    (im1, im2), R21_true, t_dir_true, R21_ekf = _gusty_room_pair()
    settings = config.Settings()
    maker = MapMaker(cam, settings)
    corners = spread_corners(maker._new_map().add_keyframe(im1, np.eye(4), 0.0, 0), maker.twoview_params.max_corners)
    res = initialise_two_view(cam, im1, im2, 0.1, maker.twoview_params, corners1=corners, R21_prior=R21_ekf)
    t = res.T_cam2_from_cam1[:3, 3] / np.linalg.norm(res.T_cam2_from_cam1[:3, 3])
    assert math.degrees(math.acos(float(np.clip(t @ t_dir_true, -1, 1)))) < 12.0, (t, t_dir_true)
    assert _angle_deg(res.T_cam2_from_cam1[:3, :3].T @ R21_true) < 0.7
    assert res.median_parallax_deg > 1.0
    # a prior 5 deg off agrees with no candidate: the image's own best pose is kept (whatever it is)
    wrong = rot_y(math.radians(5.0)) @ R21_ekf
    with_wrong = None
    try:
        with_wrong = initialise_two_view(cam, im1, im2, 0.1, maker.twoview_params, corners1=corners, R21_prior=wrong)
    except InitError:
        pass
    try:
        without = initialise_two_view(cam, im1, im2, 0.1, maker.twoview_params, corners1=corners)
    except InitError:
        without = None
    assert (with_wrong is None) == (without is None)
    if without is not None:
        assert np.allclose(with_wrong.T_cam2_from_cam1, without.T_cam2_from_cam1)


def test_the_init_gate_judges_the_motion_with_the_same_attitude_prior(cam):
    """views_parallax_deg (the tracker's gate) takes the same prior: on the gusty pair's FAST-corner
    matches the look-alike reads ~0.3 deg, the prior's motion > 1 deg (the mapper's own answer)."""
    from dronehold.mapper.mapper import MapMaker, spread_corners
    from dronehold.vision.twoview import klt_matches

    (im1, im2), _, _, R21_ekf = _gusty_room_pair()
    maker = MapMaker(cam, config.Settings())
    corners = spread_corners(maker._new_map().add_keyframe(im1, np.eye(4), 0.0, 0), maker.twoview_params.max_corners)
    uv1, uv2 = klt_matches(im1, im2, maker.twoview_params, corners)
    assert views_parallax_deg(cam, uv1, uv2) < 0.6
    assert views_parallax_deg(cam, uv1, uv2, None, R21_ekf) > 1.0

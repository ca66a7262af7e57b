"""TrackerStage: the init handshake, keyframe requests and rules, the EKF prior, bad input."""

import math

import numpy as np
import pytest

from dronehold import config, geometry
from dronehold.camera import camera_from_settings_or_file
from dronehold.errors import DroneholdError, MessageError
from dronehold.frames import WorldFromMap
from dronehold.geometry import body_from_camera_pose, invert, rot_z
from dronehold.messages import Event, Frame, Keyframe, MapUpdate, OperatorRequest, State, VisualPose
from dronehold.bench.known_map import map_update_from_views, scene_depth_fn
from dronehold.tracker.stage import TrackerStage


@pytest.fixture(scope="module")
def world():
    from dronehold.sim.render import Renderer
    from dronehold.sim.scene import Scene

    settings = config.Settings()
    cam = camera_from_settings_or_file(settings)
    scene = Scene.load(config.DEFAULT_CONFIG.parent / "scenes" / "room.toml")
    return settings, cam, scene, Renderer(scene, cam)


def pose(x, y=0.0, z=1.0, yaw_deg=0.0):
    return geometry.T_world_from_cam(np.array([x, y, z]), 0.0, 0.0, math.radians(yaw_deg), 0.2)


def frame(renderer, T, i, t=None):
    img = renderer.render(T, noise_seed=i)
    return Frame(t=i / 30 if t is None else t, frame_number=i, width=img.shape[1], height=img.shape[0], image=img.tobytes())


def known_map(world, anchor=None):
    settings, cam, scene, renderer = world
    poses = [pose(0.0), pose(0.1)]
    upd = map_update_from_views([renderer.render(T, noise_seed=50 + i) for i, T in enumerate(poses)], poses,
                                scene_depth_fn(scene, cam))
    if anchor is not None:
        # the same scene expressed in a map frame anchored by `anchor` (p_world = anchor(p_map))
        xyz = anchor.point_to_map(np.array(upd.point_xyz).reshape(-1, 3))
        kfs = [dict(k, T_map_from_cam=anchor.map_from_world_pose(np.array(k["T_map_from_cam"]).reshape(4, 4)).reshape(-1).tolist())
               for k in upd.keyframes]
        upd = upd.replace(point_xyz=xyz.reshape(-1).tolist(), keyframes=kfs, world_from_map=anchor.to_list())
    return upd


def of(out, cls):
    return [m for m in out if isinstance(m, cls)]


def test_init_flow_auto_parallax_then_mapper_failure(world):
    settings, cam, scene, renderer = world
    st = TrackerStage(settings, cam)
    out = st.handle(frame(renderer, pose(0.0), 0))
    assert of(out, VisualPose)[0].quality == "lost" and not of(out, Keyframe)
    assert of(out, VisualPose)[0].corners_per_level[0] > 100
    st.handle(OperatorRequest(t=0.05, action="init_map"))
    out = st.handle(frame(renderer, pose(0.0), 1))
    (kf,) = of(out, Keyframe)
    assert kf.reason == "init" and kf.T_map_from_cam == [] and kf.image and kf.width == cam.width
    second = None
    for i in range(2, 60):                     # move right 1 cm per frame
        out = st.handle(frame(renderer, pose(0.01 * (i - 1)), i))
        if of(out, Keyframe):
            second = (i, of(out, Keyframe)[0])
            break
    assert second is not None and second[1].reason == "init"
    assert 3 <= second[0] <= 40                # needs some parallax, but not a long flight
    assert st.init_phase == "waiting"
    out = st.handle(Event(t=2.0, source="mapper", kind="error", name="init_failed", text="too little parallax"))
    assert st.init_phase == "idle" and of(out, Event)[0].name == "init_restart"


def test_init_second_keyframe_on_request_without_auto(world):
    settings, cam, scene, renderer = world
    s = settings.replace(mapper={"auto_init": False})
    st = TrackerStage(s, cam)
    st.handle(OperatorRequest(action="init_map"))
    assert of(st.handle(frame(renderer, pose(0.0), 0)), Keyframe)
    for i in range(1, 12):
        assert not of(st.handle(frame(renderer, pose(0.01 * i), i)), Keyframe)
    st.handle(OperatorRequest(action="keyframe"))
    (kf,) = of(st.handle(frame(renderer, pose(0.12), 12)), Keyframe)
    assert kf.reason == "init"
    # the mapper's first map ends the handshake
    st.handle(known_map(world))
    assert st.init_phase == "idle"
    vp = of(st.handle(frame(renderer, pose(0.05), 13)), VisualPose)[0]
    assert vp.quality == "good" and vp.map_points > 500 and vp.keyframes == 2


def test_user_and_auto_keyframes(world):
    settings, cam, scene, renderer = world
    st = TrackerStage(settings, cam)
    st.handle(known_map(world))
    out = st.handle(frame(renderer, pose(0.05), 0))
    assert not of(out, Keyframe)               # close to both keyframes: no auto keyframe
    st.handle(OperatorRequest(action="keyframe"))
    (kf,) = of(st.handle(frame(renderer, pose(0.05), 1)), Keyframe)
    assert kf.reason == "user" and kf.quality == "good"
    T = np.array(kf.T_map_from_cam).reshape(4, 4)
    assert np.linalg.norm(T[:3, 3] - pose(0.05)[:3, 3]) < 0.02
    # fly 40 cm right (scene ~3 m away: ratio > 0.075): one auto keyframe, not one per frame
    sent = []
    for i in range(2, 60):
        x = min(0.05 + 0.02 * (i - 1), 0.45)
        out = st.handle(frame(renderer, pose(x), i))
        assert of(out, VisualPose)[0].quality != "lost"
        sent += [(i, k) for k in of(out, Keyframe)]
    assert sent and all(k.reason == "auto" for _, k in sent)
    times = [i / 30 for i, _ in sent]
    assert all(b - a >= settings.mapper.keyframe_min_interval_s for a, b in zip(times, times[1:]))
    assert len(sent) <= 3


def test_a_camera_turning_off_the_map_sends_coverage_keyframes(world):
    """Turning on the spot (no translation: the distance rule never fires) until the view
    holds under 70 % of the map points the first view saw: a "coverage" keyframe,
    at most one per COVERAGE_MIN_INTERVAL_S; none while the view stays on the map."""
    from dronehold.tracker.stage import COVERAGE_MIN_INTERVAL_S, KEYFRAME_COVERAGE_FRACTION

    settings, cam, scene, renderer = world
    st = TrackerStage(settings, cam)
    st.handle(known_map(world))
    results = []
    track = st.tracker.track
    st.tracker.track = lambda *a, **k: results.append(track(*a, **k)) or results[-1]
    sent, in_view = [], []
    for i in range(24):
        yaw = min(1.0 * i, 18.0)
        out = st.handle(frame(renderer, pose(0.05, yaw_deg=yaw), i))
        assert of(out, VisualPose)[0].quality != "lost"
        in_view.append(results[-1].n_in_view)
        sent += [(i, k) for k in of(out, Keyframe)]
    assert sent and all(k.reason == "coverage" for _, k in sent)
    first = sent[0][0]
    assert in_view[first] < KEYFRAME_COVERAGE_FRACTION * in_view[0] <= min(in_view[:first])
    times = [i / 30 for i, _ in sent]
    assert all(b - a >= COVERAGE_MIN_INTERVAL_S - 1e-9 for a, b in zip(times, times[1:]))


def test_ekf_prior_is_the_state_pose_in_the_map_frame(world):
    settings, cam, scene, renderer = world
    anchor = WorldFromMap(1.0, rot_z(0.3), np.array([0.4, -0.2, 0.1]))
    st = TrackerStage(settings, cam)
    st.handle(known_map(world, anchor))
    T_map_from_cam = anchor.map_from_world_pose(pose(0.05, 0.02, 1.03, 2.0))
    scale = 1.0

    def state_at(t, T_mc, **kw):
        p, roll, pitch, yaw = body_from_camera_pose(anchor.world_from_map_pose(T_mc, scale), settings.camera.offset_m)
        return State(t=t, x=p[0], y=p[1], z=p[2], roll_deg=math.degrees(roll), pitch_deg=math.degrees(pitch),
                     yaw_deg=math.degrees(yaw), scale=scale, **kw)

    st.handle(state_at(1.0, T_map_from_cam))
    st.handle(state_at(1.1, T_map_from_cam))
    assert np.allclose(st._ekf_prior(1.05), invert(T_map_from_cam), atol=1e-9)
    assert st._ekf_prior(3.0) is None          # no state near that time
    # interpolation between two states
    T2 = T_map_from_cam.copy()
    T2[:3, 3] += anchor.R.T @ np.array([0.1, 0.0, 0.0])
    st.handle(state_at(1.2, T2))
    mid = invert(st._ekf_prior(1.15))
    assert np.allclose(mid[:3, 3], 0.5 * (T_map_from_cam[:3, 3] + T2[:3, 3]), atol=1e-9)
    # tracking uses it
    out = st.handle(frame(renderer, anchor.world_from_map_pose(T2), 0, t=1.2))
    vp = of(out, VisualPose)[0]
    assert vp.quality == "good" and st.counts["ekf_priors"] >= 1
    assert np.linalg.norm(np.array(vp.T_map_from_cam).reshape(4, 4)[:3, 3] - T2[:3, 3]) < 0.02


def test_bad_input_raises_project_errors(world):
    settings, cam, scene, renderer = world
    st = TrackerStage(settings, cam)
    with pytest.raises(DroneholdError):
        st.handle(Frame(width=640, height=360, image=b"\0" * 100))
    with pytest.raises(DroneholdError):
        st.handle(Frame(width=320, height=180, image=b"\0" * (320 * 180)))
    with pytest.raises(MessageError):
        st.handle(MapUpdate(map_id=1, reset=True, point_ids=[1], point_xyz=[0.0]))
    # still works afterwards
    assert of(st.handle(frame(renderer, pose(0.0), 0)), VisualPose)
    assert st.info()["frames"] == 1


@pytest.mark.slow
def test_with_the_mapper_stage_init_by_parallax_then_tracking(world):
    """The handshake with the real MapperStage: init_map, slide right, auto second keyframe,
    the mapper's first map, then good tracking whose motion follows the true motion
    (in map units: the mapper assumes the init baseline was init_baseline_m), and whose
    trajectory matches the true one after Sim(3) alignment."""
    from dronehold.mapper.align import ate_rmse
    from dronehold.mapper.stage import MapperStage
    from dronehold.messages import decode, encode

    settings, cam, scene, renderer = world
    tracker, mapper = TrackerStage(settings, cam), MapperStage(settings, cam)

    def route(msgs):
        queue = list(msgs)
        while queue:
            m = decode(encode(queue.pop(0)))          # across the wire, as between processes
            if isinstance(m, Keyframe):
                queue += mapper.handle(m)
            elif isinstance(m, (MapUpdate, Event)) and (not isinstance(m, Event) or m.source == "mapper"):
                queue += tracker.handle(m)

    req = OperatorRequest(t=0.0, action="init_map")
    tracker.handle(req)
    mapper.handle(req)
    second_init_x = None
    track, est_xyz, true_xyz = [], [], []
    for i in range(100):
        x = min(0.004 * i, 0.3)
        T_true = pose(x, 0.0, 1.0 + 0.03 * math.sin(i / 8))
        out = tracker.handle(frame(renderer, T_true, i))
        if i > 0 and any(isinstance(m, Keyframe) and m.reason == "init" for m in out):
            second_init_x = x
        route(out)
        route(mapper.tick(i / 30))
        vp = of(out, VisualPose)[0]
        if vp.map_points:
            assert vp.quality == "good"
            T_est = np.array(vp.T_map_from_cam).reshape(4, 4)
            track.append((x, T_est[0, 3]))
            est_xyz.append(T_est[:3, 3])
            true_xyz.append(T_true[:3, 3])
    assert second_init_x is not None and len(track) > 40
    ate_m = ate_rmse(np.array(est_xyz), np.array(true_xyz))
    print(f"ATE after Sim(3) alignment: {ate_m * 100:.2f} cm over {len(est_xyz)} frames")
    assert ate_m < 0.015, f"ATE after Sim(3) alignment {ate_m * 100:.2f} cm"
    # map units per metre from the init baseline: the tracked x follows x_true * that
    units_per_m = settings.mapper.init_baseline_m / second_init_x
    xs = np.array(track)
    pred = xs[:, 0] * units_per_m
    assert np.max(np.abs(xs[:, 1] - pred)) < 0.3 * np.ptp(pred) + 0.01

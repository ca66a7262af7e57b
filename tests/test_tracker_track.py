"""The tracker on rendered sequences with known poses, through an occlusion, and on
the real AR.Drone 2 capture."""

import math

import numpy as np
import pytest

from dronehold import config, geometry
from dronehold.camera import camera_from_settings_or_file
from dronehold.geometry import invert, so3_log
from dronehold.messages import Event, Frame, VisualPose, decode, encode
from dronehold.bench.known_map import map_update_from_views, plane_depth_fn, scene_depth_fn
from dronehold.tracker.relocaliser import Relocaliser
from dronehold.tracker.replica import MapReplica
from dronehold.tracker.stage import TrackerStage
from dronehold.tracker.tracker import Tracker

FPS = 30


@pytest.fixture(scope="module")
def room():
    from dronehold.sim.render import Renderer
    from dronehold.sim.scene import Scene

    settings = config.Settings()
    cam = camera_from_settings_or_file(settings)
    scene = Scene.load(config.DEFAULT_CONFIG.parent / "scenes" / "room.toml")
    renderer = Renderer(scene, cam)
    kf_poses = [pose(0.0, 0.0, 1.0), pose(0.1, 0.0, 1.0)]
    images = [renderer.render(T, noise_seed=900 + i) for i, T in enumerate(kf_poses)]
    update = map_update_from_views(images, kf_poses, scene_depth_fn(scene, cam))
    return settings, cam, scene, renderer, update


def pose(x, y, z, yaw_deg=0.0, roll_deg=0.0, pitch_deg=0.0):
    return geometry.T_world_from_cam(np.array([x, y, z]), math.radians(roll_deg), math.radians(pitch_deg),
                                     math.radians(yaw_deg), 0.2)


def errors(T_est_map_from_cam, T_true):
    d = invert(T_true) @ T_est_map_from_cam
    return float(np.linalg.norm(T_est_map_from_cam[:3, 3] - T_true[:3, 3])), math.degrees(np.linalg.norm(so3_log(d[:3, :3])))


def test_tracks_a_rendered_flight_with_small_pose_error(room):
    settings, cam, scene, renderer, update = room
    replica = MapReplica(cam, settings.tracker.levels, settings.tracker.fast_thresholds)
    replica.apply(update)
    tracker = Tracker(cam, replica, settings.tracker)
    pos_err, rot_err = [], []
    for i in range(75):
        t = i / FPS
        # sideways sweep of 20 cm with height, yaw, roll and pitch wobble (a drone moving about its hold point)
        T = pose(0.2 * math.sin(0.8 * t), 0.08 * math.sin(0.6 * t), 1.0 + 0.05 * math.sin(1.3 * t),
                 6 * math.sin(0.9 * t), 3 * math.sin(1.7 * t), 3 * math.sin(1.1 * t))
        res = tracker.track(renderer.render(T, noise_seed=i))
        assert res.quality != "lost", f"lost at frame {i} ({res.n_found}/{res.n_searched})"
        e_p, e_r = errors(res.T_map_from_cam, T)
        pos_err.append(e_p)
        rot_err.append(e_r)
        assert res.covariance.shape == (6, 6) and np.all(np.linalg.eigvalsh(res.covariance) > 0)
        assert len(res.corners_per_level) == 4 and all(c > 0 for c in res.corners_per_level)
    # the map is in world metres here, so no alignment is needed
    assert np.median(pos_err) < 0.01 and max(pos_err) < 0.03
    assert np.median(rot_err) < 0.3 and max(rot_err) < 1.0


@pytest.mark.parametrize("cover", ["hand", "black"])
def test_occlusion_is_lost_then_relocalised_within_a_second(room, cover):
    """2 s with the lens covered (the renderer's dark blurred "hand", or constant black
    frames), the drone drifting meanwhile; the view returns at t = 3 s."""
    settings, cam, scene, renderer, update = room
    stage = TrackerStage(settings, cam)
    stage.handle(update)
    qualities, events, recovered_at = [], [], None
    for i in range(int(4.5 * FPS)):
        t = i / FPS
        occluded = 1.0 <= t < 3.0
        # while the lens is covered the drone drifts 12 cm right, 5 cm up and turns 6 degrees
        a = min(max((t - 1.0) / 2.0, 0.0), 1.0)
        T = pose(0.12 * a, 0.0, 1.0 + 0.05 * a, 6.0 * a)
        if occluded and cover == "black":
            img = np.zeros((cam.height, cam.width), np.uint8)
        else:
            img = renderer.render(T, noise_seed=i, occluded=occluded)
        out = stage.handle(Frame(t=t, frame_number=i, width=cam.width, height=cam.height, image=img.tobytes()))
        vp = next(m for m in out if isinstance(m, VisualPose))
        events += [m.name for m in out if isinstance(m, Event)]
        qualities.append(vp.quality)
        if occluded and t > 1.1:
            assert vp.quality == "lost" and vp.T_map_from_cam == []
        if t >= 3.0 and vp.quality != "lost" and recovered_at is None:
            recovered_at = t
            e_p, _ = errors(np.array(vp.T_map_from_cam).reshape(4, 4), T)
            assert e_p < 0.03
        if not occluded and t < 1.0:
            assert vp.quality == "good"
    assert recovered_at is not None and recovered_at - 3.0 <= 1.0
    assert "tracking_lost" in events and "tracking_recovered" in events
    # good from the recovery to the end
    assert all(q == "good" for q in qualities[int(recovered_at * FPS):])


def test_relocaliser_turns_a_thumbnail_motion_into_the_right_rotation(room):
    settings, cam, scene, renderer, update = room
    replica = MapReplica(cam, settings.tracker.levels, settings.tracker.fast_thresholds)
    reloc = Relocaliser(cam)
    replica.thumbnail_fn = reloc.thumbnail
    replica.apply(update)
    # keyframe 0's place, turned 3 deg right and 1.5 deg down; then rolled 15 deg (a shift-only
    # alignment cannot explain an in-plane rotation)
    for T_true in (pose(0.0, 0.0, 1.0, 3.0, 0.0, 1.5), pose(0.0, 0.0, 1.0, 2.0, 15.0, 0.0)):
        cands = reloc.candidates(renderer.render(T_true, noise_seed=5), replica.keyframes)
        # every candidate goes to the tracker's coarse screening: the one of keyframe 0 must be right
        assert {c[0] for c in cands} == {0, 1}
        T_guess = next(T for kf_id, T, _ in cands if kf_id == 0)
        _, rot_guess = errors(T_guess, T_true)
        _, rot_kf = errors(replica.keyframes[0].T_map_from_cam, T_true)
        assert rot_guess < min(0.5, 0.2 * rot_kf)
    assert reloc.candidates(np.full((cam.height, cam.width), 20, np.uint8), replica.keyframes) == []


def _decode_capture(path):
    import av

    from dronehold.protocol.pave import PaveFramer

    codec = av.CodecContext.create("h264", "r")
    frames = []
    for _header, payload in PaveFramer().feed(path.read_bytes()):
        try:
            for packet in codec.parse(payload):
                frames += [f.to_ndarray(format="gray") for f in codec.decode(packet)]
        except av.error.InvalidDataError:
            continue          # P frames before the first IDR
    try:
        frames += [f.to_ndarray(format="gray") for f in codec.decode(None)]
    except av.error.EOFError:
        pass
    return [np.ascontiguousarray(f[:360, :640]) for f in frames]


def test_real_capture_tracks_a_plane_initialisation(ardrone_data, capsys):
    settings = config.Settings()
    cam = camera_from_settings_or_file(settings)
    frames = _decode_capture(ardrone_data / "video-pave64.bin")
    assert len(frames) >= 16 and frames[0].shape == (360, 640)
    # a map from frame 0 with every corner assumed on a wall 2 m ahead (no ground truth)
    update = map_update_from_views([frames[0]], [np.eye(4)], plane_depth_fn(cam, 2.0))
    stage = TrackerStage(settings, cam)
    stage.handle(update)
    rows = []
    for i, img in enumerate(frames[1:], start=1):
        out = stage.handle(Frame(t=i / 15, frame_number=i, width=640, height=360, image=img.tobytes()))
        vp = next(m for m in out if isinstance(m, VisualPose))
        assert decode(encode(vp)) == vp
        assert len(vp.corners_per_level) == 4 and vp.corners_per_level[0] > 50
        rows.append((i, vp.quality, vp.n_found, vp.n_searched, vp.corners_per_level))
    with capsys.disabled():
        print("\nreal capture: frame quality found/searched corners_per_level")
        for r in rows:
            print(f"  {r[0]:2d} {r[1]:<5} {r[2]:4d}/{r[3]:<4d} {r[4]}")
    # the drone barely moves in this excerpt: the plane map must hold on most frames
    assert sum(1 for r in rows if r[1] != "lost") >= 0.8 * len(rows)


def hover(t, extra_yaw_deg=0.0):
    return pose(0.03 * math.sin(0.9 * t), 0.02 * math.sin(0.7 * t), 1.0 + 0.02 * math.sin(1.1 * t),
                2 * math.sin(0.5 * t) + extra_yaw_deg, 1 * math.sin(1.3 * t), 1 * math.sin(1.7 * t))


def test_adaptive_fine_radius_shrinks_in_a_hover_and_widens_again_on_a_jump(room):
    """In a hover the fine search radius shrinks to the prior's recent error (same
    accuracy as the fixed 10 px radius); a sudden 6 px jump of the view, which the
    motion model cannot predict, is searched with the full radius again and tracked."""
    settings, cam, scene, renderer, update = room
    runs = {}
    for adaptive in (True, False):
        replica = MapReplica(cam, settings.tracker.levels, settings.tracker.fast_thresholds)
        replica.apply(update)
        tracker = Tracker(cam, replica, settings.replace(tracker={"adaptive_fine_radius": adaptive}).tracker)
        pos_err, radii = [], []
        for i in range(30):
            T = hover(i / FPS)
            res = tracker.track(renderer.render(T, noise_seed=i))
            assert res.quality == "good"
            pos_err.append(errors(res.T_map_from_cam, T)[0])
            radii.append(tracker.last_fine_radius_px)
        runs[adaptive] = (tracker, T, pos_err, radii)
    tracker, _, pos_err, radii = runs[True]
    full = settings.tracker.fine_radius_px
    assert radii[1] == radii[2] == full            # no history yet: the full radius (frame 0 ran the coarse stage)
    assert max(radii[10:]) < 0.8 * full             # hover: the prior is off by a pixel or two
    assert tracker.adaptive_retries == 0
    fixed_err = runs[False][2]
    assert np.median(pos_err) < 0.01 and np.median(pos_err) < 1.5 * np.median(fixed_err) + 1e-3
    assert max(pos_err) < 0.03
    # a jump: the camera yaws ~6 px between two frames (a gust) and the prior (in flight the
    # EKF's; here the constant-velocity one passed as such, so the thumbnails' rotation
    # estimate does not step in) predicts no such thing
    radius_before = tracker.last_fine_radius_px
    T_jump = hover(29 / FPS, extra_yaw_deg=0.6)
    res = tracker.track(renderer.render(T_jump, noise_seed=99), tracker.motion_prior())
    assert res.quality == "good"
    assert tracker.adaptive_retries == 1 and tracker.last_fine_radius_px == full > radius_before
    e_p, e_r = errors(res.T_map_from_cam, T_jump)
    assert e_p < 0.03 and e_r < 1.0


def _yaw_flick(i: int) -> float:
    """Yaw (deg) of a fast turn: still for 5 frames, 16 deg right at 4 deg per frame
    (120 deg/s at 30 fps: ~40 px of image motion per frame), still, and back."""
    steps = [0.0] * 5 + [4.0] * 4 + [0.0] * 5 + [-4.0] * 4 + [0.0] * 4
    return float(sum(steps[: i + 1]))


def test_fast_yaw_turn_is_tracked_through_with_the_thumbnail_rotation_prior(room):
    """A hand-held-like flick of 120 deg/s starts and stops within a frame; the constant-velocity
    prior is 4 deg (~40 px) off at each start and stop. The tracker's second try from the
    small blurry images' rotation tracks every frame; without it ([tracker]
    rotation_prior = false) frames are lost."""
    settings, cam, scene, renderer, update = room
    frames = [(pose(0.0, 0.0, 1.0, _yaw_flick(i)), i) for i in range(22)]
    images = [renderer.render(T, noise_seed=300 + i) for T, i in frames]
    lost = {}
    for with_sbi in (True, False):
        replica = MapReplica(cam, settings.tracker.levels, settings.tracker.fast_thresholds)
        replica.apply(update)
        tracker = Tracker(cam, replica, settings.replace(tracker={"rotation_prior": with_sbi}).tracker)
        qualities, worst = [], (0.0, 0.0)
        for (T, _), img in zip(frames, images):
            res = tracker.track(img)
            qualities.append(res.quality)
            if res.quality != "lost":
                e = errors(res.T_map_from_cam, T)
                worst = (max(worst[0], e[0]), max(worst[1], e[1]))
        lost[with_sbi] = qualities.count("lost")
        if with_sbi:
            assert qualities.count("good") == len(frames), qualities
            assert worst[0] < 0.03 and worst[1] < 0.5
            assert tracker.sbi_priors >= 2              # at least where the turn starts and stops
    assert lost[False] > 0

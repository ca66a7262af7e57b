"""Scoring the tracker's trajectory against the simulator's truth (`bench hold`'s
vision figures): the per-frame truth is the pose of the image the link decodes
under that PaVE frame number, and the ATE figures behave as defined. The flights
themselves (one per scene, ATE <= 1 % of the path) are in tests/test_hold_flight.py,
which asserts these figures on the same flights it scores the hold on."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from dronehold.config import SCENES_DIR, Settings
from dronehold.geometry import R_world_from_body, T_world_from_cam
from dronehold.link.core import LinkCore
from dronehold.messages import Frame
from dronehold.bench.hold import Trace, vision_figures, vision_pairs
from dronehold.sim.core import FRAME_TRUTH_KEEP, SimDrone


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    """Correlation of the images' fine detail (high-pass: the texture, not the exposure)."""
    a, b = (x.astype(np.float32) - cv2.GaussianBlur(x.astype(np.float32), (0, 0), 3.0) for x in (a, b))
    a, b = a.ravel().astype(float), b.ravel().astype(float)
    return float(a @ b / math.sqrt((a @ a) * (b @ b)))


def test_frame_truth_is_the_pose_of_the_decoded_frame_with_that_number():
    settings = Settings()
    drone = SimDrone.from_scene_file(SCENES_DIR / "room.toml", settings, seed=3)
    link = LinkCore(settings)
    drone.receive_navdata_init(0.0)
    frames: dict[int, np.ndarray] = {}
    dt = 0.005
    for k in range(1, 130):           # 0.65 s, 1.5 m: inside the room
        t = k * dt
        drone.body.position_m[0] = 2.4 * t          # slide sideways 8 cm per frame: every view differs
        for out in drone.take_outgoing(t):
            if out.channel == "video":
                for msg in link.on_video(out.data, out.t_deliver):
                    if isinstance(msg, Frame):
                        frames[msg.frame_number] = np.frombuffer(msg.image, np.uint8).reshape(msg.height, msg.width)
    for out in drone.take_outgoing(t + 0.5):           # the last records still in flight
        if out.channel == "video":
            for msg in link.on_video(out.data, out.t_deliver):
                if isinstance(msg, Frame):
                    frames[msg.frame_number] = np.frombuffer(msg.image, np.uint8).reshape(msg.height, msg.width)
    renderer = drone._renderer
    checked = 0
    for n in sorted(frames)[2:-2]:
        if not all(m in drone.frame_truth for m in (n - 1, n, n + 1)):
            continue
        c = [drone.frame_truth[m][:3, 3] for m in (n - 1, n, n + 1)]
        if min(np.linalg.norm(c[1] - c[0]), np.linalg.norm(c[2] - c[1])) < 0.01:
            continue                                    # the slide is over: neighbouring views are the same
        same = _corr(frames[n], renderer.render_geometry(drone.frame_truth[n]))
        before = _corr(frames[n], renderer.render_geometry(drone.frame_truth[n - 1]))
        after = _corr(frames[n], renderer.render_geometry(drone.frame_truth[n + 1]))
        assert same > max(before, after) + 0.02, (n, same, before, after)
        checked += 1
    assert checked >= 10


def test_frame_truth_is_bounded():
    drone = SimDrone.from_scene_file(SCENES_DIR / "room.toml", Settings(), seed=1, video_fps=30)
    drone._renderer.render = lambda *a, **k: np.zeros((drone.camera.height, drone.camera.width), np.uint8)
    drone.advance((FRAME_TRUTH_KEEP + 100) / 30.0)
    assert len(drone.frame_truth) == FRAME_TRUTH_KEEP
    assert max(drone.frame_truth) >= FRAME_TRUTH_KEEP + 90


def _synthetic_trace(noise_m: float = 0.0, seed: int = 0) -> tuple[Trace, np.ndarray]:
    """A 1 m sideways path and back, seen by a 'tracker' whose map is the truth under
    a known similarity (scale 0.1 map units per metre, rotated, shifted)."""
    rng = np.random.default_rng(seed)
    tr = Trace("dronehold", t_hold=5.0, t_push=8.0)
    n = 300
    R = R_world_from_body(0.1, -0.2, 0.7)
    s_map_per_m, t_map = 0.1, np.array([3.0, -1.0, 2.0])
    for i in range(n):
        x = 0.5 - 0.5 * math.cos(2 * math.pi * i / n)
        T_true = T_world_from_cam(np.array([x, 0.2 * math.sin(4 * math.pi * i / n), 1.0]), 0.0, 0.0, 0.0, 0.2)
        tr.frame_truth[i] = T_true
        T_est = np.eye(4)
        T_est[:3, 3] = s_map_per_m * R @ (T_true[:3, 3] + noise_m * rng.standard_normal(3)) + t_map
        t = i / 30.0
        lost = i in (200, 201)              # lost while held (t >= 5 s): counted, not scored
        tr.poses.append((t, i, 2, "lost" if lost else "good", 2))
        tr.pose_T.append(None if lost else T_est)
    # an earlier map's poses (map_id 1) are not scored
    tr.poses.insert(0, (-1.0, 0, 1, "good", 2))
    tr.pose_T.insert(0, np.eye(4) * 5.0)
    return tr, R


def test_vision_figures_recover_the_similarity_and_score_only_the_last_map():
    tr, _ = _synthetic_trace()
    f = vision_figures(tr)
    assert f["vision_frames"] == 298
    assert f["vision_lost_frames"] == 2
    assert f["vision_ate_m"] == pytest.approx(0.0, abs=1e-9)
    assert f["vision_scale"] == pytest.approx(10.0, rel=1e-9)          # metres per map unit
    t, est, true = vision_pairs(tr)
    assert len(t) == len(est) == len(true) == 298
    # path: the true camera path of the scored frames
    assert f["vision_path_m"] == pytest.approx(float(np.sum(np.linalg.norm(np.diff(true, axis=0), axis=1))))
    assert f["vision_ate_pct"] == pytest.approx(0.0, abs=1e-6)


def test_vision_ate_reflects_noise_and_a_wrong_pairing():
    tr, _ = _synthetic_trace(noise_m=0.005, seed=4)
    f = vision_figures(tr)
    # 5 mm per axis: the residual after alignment is close to sqrt(3) x 5 mm
    assert 0.007 < f["vision_ate_m"] < 0.010
    off = vision_figures(tr, frame_offset=3)
    assert off["vision_ate_m"] > 2.0 * f["vision_ate_m"]
    assert off["vision_frames"] == f["vision_frames"] - 3


def test_vision_figures_without_poses_are_empty():
    f = vision_figures(Trace("firmware"))
    assert f["vision_ate_m"] is None and f["vision_frames"] == 0 and f["vision_lost_frames"] is None

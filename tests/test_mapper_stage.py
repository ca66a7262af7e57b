"""MapperStage: init handshake, anchoring, keyframe deltas, sliced global BA, map file."""

from pathlib import Path

import numpy as np
import pytest

from dronehold import messages
from dronehold.camera import Camera
from dronehold.config import Settings
from dronehold.errors import DroneholdError
from dronehold.frames import WorldFromMap
from dronehold.geometry import invert
from dronehold.mapper.stage import MapperStage
from dronehold.bench.synthetic_map import hover_pose
from dronehold.messages import Event, Keyframe, MapUpdate, OperatorRequest, State

from mapper_helpers import keyframe_message

REPO = Path(__file__).resolve().parent.parent
SETTINGS = Settings()
CAM = Camera.from_settings(SETTINGS.camera)
LEVELS = (SETTINGS.tracker.levels, SETTINGS.tracker.fast_thresholds)


def _of(out, cls):
    return [m for m in out if isinstance(m, cls)]


def _roundtrip(msg):
    return messages.decode(messages.encode(msg))


def test_initialise_add_keyframes_and_global_ba(room_renderer, tmp_path):
    from dronehold.tracker.replica import MapReplica

    st = MapperStage(SETTINGS.replace(mapper={"map_file": str(tmp_path / "map.npz")}), CAM)
    replica = MapReplica(CAM, SETTINGS.tracker.levels, SETTINGS.tracker.fast_thresholds)

    def feed(out):
        for msg in out:
            if isinstance(msg, MapUpdate):
                replica.apply(_roundtrip(msg))
        return out

    T_w_c1 = hover_pose(0.0)
    out = feed(st.handle(keyframe_message(room_renderer.render(T_w_c1, noise_seed=1), 1.0, "init", n=30)))
    assert _of(out, Event) and not _of(out, MapUpdate)
    out = feed(st.handle(keyframe_message(room_renderer.render(hover_pose(0.1), noise_seed=2), 2.0, "init", n=60)))
    (upd,) = _of(out, MapUpdate)
    upd = _roundtrip(upd)
    assert upd.reset and upd.map_id == 1 and len(upd.keyframes) == 2
    assert len(upd.point_ids) > 300 and len(upd.point_xyz) == 3 * len(upd.point_ids)
    assert len(upd.keyframes[0]["image"]) == CAM.width * CAM.height
    assert set(upd.point_level) >= {0, 1, 2}
    assert WorldFromMap.from_list(upd.world_from_map).s == 1.0     # no State: identity anchor
    (ev,) = _of(out, Event)
    assert "initialised" in ev.text
    T2 = np.array(upd.keyframes[1]["T_map_from_cam"]).reshape(4, 4)
    assert np.linalg.norm(T2[:3, 3] - [0.1, 0.0, 0.0]) < 0.01

    # keyframes along the true path (the tracker's poses; map units = metres here)
    for i, x in enumerate([0.2, 0.3]):
        T_map = invert(T_w_c1) @ hover_pose(x)
        out = feed(st.handle(keyframe_message(room_renderer.render(hover_pose(x), noise_seed=3 + i), 3.0 + i, "user", T_map, 90 + 30 * i)))
        (upd,) = _of(out, MapUpdate)
        upd = _roundtrip(upd)
        assert not upd.reset and len(upd.keyframes) == 1 and upd.keyframes[0]["id"] == 3 + i
        assert len(upd.point_ids) > 100
        assert _of(out, Event)[0].kind == "keyframe"
    # an auto keyframe closer to a keyframe than keyframe_distance_ratio x scene depth
    # (0.075 x ~2.5 m) is skipped quietly
    T_map = invert(T_w_c1) @ hover_pose(0.35)
    assert st.handle(keyframe_message(room_renderer.render(hover_pose(0.35)), 6.0, "auto", T_map)) == []
    assert st.counts["keyframes_rejected"] == 1
    # idle: global BA in slices, then one delta with the moved keyframes
    updates = []
    for k in range(200):
        updates += _of(feed(st.tick(10.0 + k * 0.05)), MapUpdate)
        if updates:
            break
    assert len(updates) == 1 and not st.maker.global_ba_running
    assert {p["id"] for p in updates[0].keyframe_poses} <= {2, 3, 4}
    m = st.maker.map
    for kid, x in [(2, 0.1), (3, 0.2), (4, 0.3)]:
        assert np.linalg.norm(m.keyframes[kid].centre - [x, 0, 0]) < 0.02
    n_points = len(m.points)

    # the tracker's replica, fed every update in order, holds exactly the mapper's map
    assert set(replica.slot_of) == set(m.points)
    for pid in list(m.points)[:50]:
        np.testing.assert_allclose(replica.xyz[replica.slot_of[pid]], m.points[pid].xyz)
    for kid, kf in m.keyframes.items():
        np.testing.assert_allclose(replica.keyframes[kid].T_map_from_cam, kf.T_map_from_cam)

    # idle refinement: older keyframes gain observations of newer points, each pair tried once
    # (at most REFINE_MAX_POINTS searched per call: a few calls per keyframe)
    n_obs = m.n_observations()
    added = sum(st.maker.refine_step() for _ in range(10 * len(m.keyframes)))
    assert added > 20 and m.n_observations() == n_obs + added
    assert sum(st.maker.refine_step() for _ in range(len(m.keyframes))) == 0
    st.maker.global_dirty = False

    # a keyframe arriving during global BA abandons it (and a new one starts later)
    T_map = invert(T_w_c1) @ hover_pose(0.0, z_m=1.25)
    st.maker.global_dirty = True
    st.tick(20.0)                                       # starts it; the slices run on the next ticks
    assert st.maker.global_ba_running
    feed(st.handle(keyframe_message(room_renderer.render(hover_pose(0.0, z_m=1.25), noise_seed=9), 21.0, "user", T_map, 400)))
    assert not st.maker.global_ba_running and st.maker.global_dirty
    n_points = len(m.points)

    # the map survives a restart through map_file
    st.close()
    st2 = MapperStage(SETTINGS.replace(mapper={"map_file": str(tmp_path / "map.npz")}), CAM)
    (upd,) = _of(st2.tick(0.0), MapUpdate)
    assert upd.reset and len(upd.keyframes) == 5 and len(upd.point_ids) == n_points


def test_init_failure_reports_the_reason(room_renderer):
    st = MapperStage(SETTINGS, CAM)
    img = room_renderer.render(hover_pose(0.0), noise_seed=1)
    st.handle(keyframe_message(img, 1.0, "init"))
    out = st.handle(keyframe_message(room_renderer.render(hover_pose(0.0), noise_seed=2), 2.0, "init"))
    (ev,) = out
    assert ev.kind == "error" and ev.name == "init_failed" and "parallax" in ev.text
    assert not st.maker.initialised and st.pending_init is None
    # the tracker abandoning an init (first view lost) makes the next init keyframe a first one
    st.handle(keyframe_message(img, 2.5, "init"))
    assert st.pending_init is not None
    st.handle(Event(t=2.6, source="tracker", kind="info", name="init_lost"))
    assert st.pending_init is None
    # a non-init keyframe without a map is refused with a message
    (ev,) = st.handle(keyframe_message(img, 3.0, "user", np.eye(4)))
    assert ev.name == "keyframe_ignored"


def test_anchor_from_ekf_state_and_reset(room_renderer):
    st = MapperStage(SETTINGS, CAM)
    for k in range(20):
        st.handle(State(t=0.5 + 0.05 * k, x=0.3, y=-0.2, z=1.1, yaw_deg=10.0, roll_deg=1.0, pitch_deg=-2.0))
    st.handle(keyframe_message(room_renderer.render(hover_pose(0.0), noise_seed=1), 1.0, "init"))
    (upd, _) = st.handle(keyframe_message(room_renderer.render(hover_pose(0.1), noise_seed=2), 2.0, "init"))
    a = WorldFromMap.from_list(upd.world_from_map)
    from dronehold.geometry import T_world_from_cam
    T = T_world_from_cam(np.array([0.3, -0.2, 1.1]), np.radians(1.0), np.radians(-2.0), np.radians(10.0), 0.2)
    np.testing.assert_allclose(a.R, T[:3, :3], atol=1e-9)
    np.testing.assert_allclose(a.t, T[:3, 3], atol=1e-9)
    # init_map right after the map was made (the request behind keyframe 2) keeps it...
    assert st.handle(OperatorRequest(t=2.2, action="init_map")) == []
    assert st.maker.initialised
    # ...a later one drops it
    (ev,) = st.handle(OperatorRequest(t=9.0, action="init_map"))
    assert ev.name == "map_reset" and not st.maker.initialised


def test_bad_keyframes_are_clear_errors():
    st = MapperStage(SETTINGS, CAM)
    small = np.zeros((100, 200), np.uint8)
    with pytest.raises(DroneholdError, match="calibration"):
        st.handle(keyframe_message(small, 1.0, "init"))
    with pytest.raises(DroneholdError):
        st.handle(Keyframe(t=1.0, reason="init", width=640, height=360, image=b"\x00" * 10))


def test_map_file_errors(tmp_path):
    from dronehold.mapper.mapfile import load_map

    with pytest.raises(DroneholdError, match="not found"):
        load_map(tmp_path / "none.npz", CAM, *LEVELS)
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(DroneholdError, match="not a dronehold map"):
        load_map(tmp_path / "bad.npz", CAM, *LEVELS)
    np.savez(tmp_path / "partial.npz", format_version=np.array(1), map_id=np.array(1), camera_size=np.array([640, 360]))
    with pytest.raises(DroneholdError, match="lacks"):
        load_map(tmp_path / "partial.npz", CAM, *LEVELS)
    np.savez(tmp_path / "size.npz", format_version=np.array(1), map_id=np.array(1), camera_size=np.array([320, 240]))
    with pytest.raises(DroneholdError, match="320x240"):
        load_map(tmp_path / "size.npz", CAM, *LEVELS)

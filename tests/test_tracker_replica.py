"""MapReplica: applying MapUpdate deltas, rejecting malformed ones, the visible-set index."""

import numpy as np
import pytest

from dronehold.camera import Camera
from dronehold.config import TrackerSettings
from dronehold.errors import MessageError
from dronehold.frames import WorldFromMap
from dronehold.geometry import rot_y
from dronehold.messages import MapUpdate
from dronehold.tracker.replica import MapReplica

CAM = Camera(640, 360, 500.0, 500.0, 320.0, 180.0)
TRACKER = TrackerSettings()


def kf_record(kid, T, seed=0):
    img = np.random.default_rng(seed).integers(0, 255, (360, 640), dtype=np.uint8)
    return {"id": kid, "T_map_from_cam": T.reshape(-1).tolist(), "width": 640, "height": 360, "image": img.tobytes()}


def pose_looking(yaw_rad, x=0.0):
    T = np.eye(4)
    T[:3, :3] = rot_y(yaw_rad)
    T[0, 3] = x
    return T


def points_in_front(T, n, first_id, kid, rng):
    uv = np.column_stack([rng.uniform(20, 620, n), rng.uniform(20, 340, n)])
    X_cam = CAM.unproject(uv) * rng.uniform(2, 4, (n, 1))
    X = X_cam @ T[:3, :3].T + T[:3, 3]
    return dict(point_ids=list(range(first_id, first_id + n)), point_xyz=X.reshape(-1).tolist(),
                point_keyframe=[kid] * n, point_level=rng.integers(0, 4, n).tolist(), point_uv=uv.reshape(-1).tolist())


def base_map(rng):
    T0, T1 = pose_looking(0.0), pose_looking(np.pi)             # one looks forward, one backward
    p0 = points_in_front(T0, 50, 0, 0, rng)
    p1 = points_in_front(T1, 30, 100, 1, rng)
    merged = {k: p0[k] + p1[k] for k in p0}
    anchor = WorldFromMap(1.0, rot_y(0.1), np.array([1.0, 2.0, 0.5]))
    return MapUpdate(map_id=3, version=1, reset=True, keyframes=[kf_record(0, T0), kf_record(1, T1, 1)],
                     world_from_map=anchor.to_list(), **merged), T0, T1


def test_reset_deltas_and_visible_sets():
    rng = np.random.default_rng(0)
    rep = MapReplica(CAM, TRACKER.levels, TRACKER.fast_thresholds)
    upd, T0, T1 = base_map(rng)
    rep.apply(upd)
    assert rep.map_id == 3 and len(rep.keyframes) == 2 and rep.n_points == 80
    assert np.allclose(rep.world_from_map.t, [1.0, 2.0, 0.5])
    assert len(rep.keyframes[0].pyramid) == 4
    # looking forward: only the forward keyframe's points are candidates
    rep.near_keyframes = 1
    cand = rep.candidates(T0)
    assert set(rep.point_id[cand]) == set(range(50))
    assert set(rep.point_id[rep.candidates(T1)]) == set(range(100, 130))
    # delta: remove some points, add new ones to keyframe 0, move keyframe 1
    new = points_in_front(T0, 10, 200, 0, rng)
    T1b = pose_looking(np.pi, x=0.3)
    rep.apply(MapUpdate(map_id=3, version=2, removed_point_ids=[0, 1, 2, 999], keyframe_poses=[
        {"id": 1, "T_map_from_cam": T1b.reshape(-1).tolist()}], **new))
    assert rep.n_points == 80 - 3 + 10 and rep.version == 2
    ids = set(rep.point_id[rep.candidates(T0)])
    assert {0, 1, 2}.isdisjoint(ids) and set(range(200, 210)) <= ids
    assert np.allclose(rep.keyframes[1].T_map_from_cam, T1b)
    # re-sending a point id replaces it
    moved = points_in_front(T0, 1, 5, 0, rng)
    rep.apply(MapUpdate(map_id=3, version=3, **moved))
    assert rep.n_points == 87
    assert np.allclose(rep.xyz[rep.slot_of[5]], moved["point_xyz"])
    # a new map replaces everything
    rep.apply(MapUpdate(map_id=4, version=1, reset=True, keyframes=[kf_record(7, T0)],
                        **points_in_front(T0, 5, 0, 7, rng)))
    assert rep.map_id == 4 and list(rep.keyframes) == [7] and rep.n_points == 5 and rep.world_from_map is None


def test_patch_plane_steps_are_precomputed_per_point():
    rng = np.random.default_rng(1)
    rep = MapReplica(CAM, TRACKER.levels, TRACKER.fast_thresholds)
    upd, T0, _ = base_map(rng)
    rep.apply(upd)
    s = rep.slot_of[4]
    depth = rep.xyz[s][2]
    # a source pixel at depth z covers about z / f map units on the patch plane
    assert np.linalg.norm(rep.dX_du[s]) == pytest.approx(depth / 500.0, rel=0.1)


@pytest.mark.parametrize("bad", [
    dict(point_ids=[1, 2], point_xyz=[0.0] * 3, point_keyframe=[0, 0], point_level=[0, 0], point_uv=[0.0] * 4),
    dict(point_ids=[1], point_xyz=[0.0, 0.0, 1.0], point_keyframe=[42], point_level=[0], point_uv=[1.0, 1.0]),
    dict(point_ids=[1], point_xyz=[0.0, 0.0, 1.0], point_keyframe=[0], point_level=[9], point_uv=[1.0, 1.0]),
    dict(keyframes=[{"id": 5, "T_map_from_cam": [0.0] * 16, "width": 640, "height": 360, "image": b"\0" * 640 * 360}]),
    dict(keyframes=[{"id": 5, "T_map_from_cam": np.eye(4).reshape(-1).tolist(), "width": 640, "height": 360, "image": b"x"}]),
    dict(keyframes=[{"id": 5}]),
    dict(keyframe_poses=[{"id": 77, "T_map_from_cam": np.eye(4).reshape(-1).tolist()}]),
    dict(world_from_map=[1.0, 2.0]),
])
def test_malformed_updates_raise_and_change_nothing(bad):
    rng = np.random.default_rng(2)
    rep = MapReplica(CAM, TRACKER.levels, TRACKER.fast_thresholds)
    upd, _, _ = base_map(rng)
    rep.apply(upd)
    before = (rep.n_points, sorted(rep.keyframes), rep.version)
    with pytest.raises(MessageError):
        rep.apply(MapUpdate(map_id=3, version=9, **bad))
    assert (rep.n_points, sorted(rep.keyframes), rep.version) == before
    with pytest.raises(MessageError):
        rep.apply(MapUpdate(map_id=8, version=1, point_ids=[]))    # a delta for another map

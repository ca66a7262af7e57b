"""The map summary the daemon sends the TUI (dronehold.mapview): bounded in
points and rate, deltas only when the map changed, a full summary for late
clients, and a client (MapScene) that rebuilds exactly the shown points in the
world frame — also through the API stage and the msgpack wire."""

from __future__ import annotations

import numpy as np

from dronehold import config, messages
from dronehold.api.stage import ApiStage
from dronehold.mapview import MapScene, MapSummarizer
from dronehold.messages import MapUpdate, MapView, State
from dronehold.tui.fake import sample_map_update


def _points(n0: int, n: int) -> dict:
    ids = list(range(n0, n0 + n))
    xyz = [float(v) for i in ids for v in (i * 0.01, 1.0, 2.0)]
    return {"point_ids": ids, "point_xyz": xyz}


def test_full_then_deltas_only_when_changed_and_rate_bounded():
    s = MapSummarizer(max_points=2000, hz=2.0, full_period_s=5.0)
    assert s.summary(0.0) is None                       # no map yet
    s.apply(MapUpdate(map_id=1, reset=True, **_points(0, 100), world_from_map=[1, 0, 0, 0, 1, 0, 0, 0]))
    v1 = s.summary(0.0)
    assert v1.full and v1.number == 1 and len(v1.point_ids) == 100 and len(v1.point_xyz) == 1200
    assert s.summary(0.2) is None                       # nothing changed
    s.apply(MapUpdate(map_id=1, **_points(100, 10), removed_point_ids=[3, 4]))
    assert s.summary(0.3) is None                       # changed, but 2 Hz at most
    v2 = s.summary(0.5)
    assert not v2.full and v2.number == 2
    assert sorted(v2.point_ids) == list(range(100, 110)) and sorted(v2.removed_point_ids) == [3, 4]
    assert s.summary(1.0) is None
    v3 = s.summary(5.0)                                 # the periodic full one, for clients joining late
    assert v3.full and len(v3.point_ids) == 108


def test_small_scale_changes_are_not_worth_a_summary():
    s = MapSummarizer(hz=2.0)
    s.apply(MapUpdate(map_id=1, reset=True, **_points(0, 10)))
    s.summary(0.0)
    s.set_scale(1.005)
    assert s.summary(1.0) is None
    s.set_scale(1.1)
    v = s.summary(1.5)
    assert v is not None and v.scale == 1.1 and not v.point_ids


def test_over_the_bound_a_stable_spread_subset():
    s = MapSummarizer(max_points=500)
    s.apply(MapUpdate(map_id=1, reset=True, **_points(0, 5000)))
    first = set(s.shown_ids())
    assert len(first) == 500
    ids = np.array(sorted(first))
    assert ids.min() < 500 and ids.max() > 4500         # spread over the whole map, not its oldest points
    s.apply(MapUpdate(map_id=1, **_points(5000, 100)))
    second = set(s.shown_ids())
    assert len(second) == 500 and len(first & second) >= 480   # few points change as the map grows


def test_scene_rebuilds_the_shown_points_in_the_world_frame_and_waits_after_a_gap():
    s = MapSummarizer(hz=10.0)
    anchor = [2.0, 0.0, 0.0, 0.7071067811865476, 0.7071067811865476, 1.0, 0.0, 0.5]   # s=2, 90 deg about z
    s.apply(MapUpdate(map_id=1, reset=True, point_ids=[1, 2], point_xyz=[1.0, 0, 0, 0, 1.0, 0],
                      world_from_map=anchor))
    s.set_scale(1.5)
    scene = MapScene()
    assert scene.apply(messages.decode(messages.encode(s.summary(0.0))))
    pts = scene.world_points()
    # p_world = scale * s * R p_map + t: x -> 3 * y axis, y -> 3 * -x axis
    np.testing.assert_allclose(sorted(pts.tolist()), sorted([[1.0, 3.0, 0.5], [-2.0, 0.0, 0.5]]), atol=1e-5)
    s.apply(MapUpdate(map_id=1, point_ids=[3], point_xyz=[0, 0, 1.0]))
    lost = s.summary(0.2)                               # this delta never reaches the client
    s.apply(MapUpdate(map_id=1, removed_point_ids=[1]))
    after_gap = s.summary(0.4)
    assert lost is not None and not scene.apply(after_gap) and not scene.in_sync
    assert scene.n_points == 2                          # the old picture stays until a full summary
    assert scene.apply(s.summary(6.0)) and scene.in_sync and scene.n_points == 2   # points 2 and 3


def test_api_stage_emits_bounded_map_views_from_the_mappers_updates():
    settings = config.Settings()
    api = ApiStage(settings)
    api.handle(sample_map_update(3000))
    api.handle(State(t=0.0, scale=1.0))
    views = []
    for k in range(50):                                 # 5 s at the 10 Hz telemetry tick
        views += [m for m in api.tick(k * 0.1) if isinstance(m, MapView)]
    assert views[0].full and len(views[0].point_ids) == settings.runtime.map_view_points
    assert views[0].points_total == 3000 and len(views[0].keyframe_ids) == 6
    assert len(views) == 1                              # the map did not change: nothing more until the full refresh
    scene = MapScene()
    assert scene.apply(views[0]) and len(scene.keyframe_poses_world()) == 6


def test_rate_zero_sends_nothing():
    s = MapSummarizer(hz=0.0)
    s.apply(MapUpdate(map_id=1, reset=True, **_points(0, 10)))
    assert all(s.summary(t) is None for t in (0.0, 10.0, 100.0))

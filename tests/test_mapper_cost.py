"""Bounded mapper work: global BA in slices of counted work units gives the whole run's
result, no slice exceeds its bound, a keyframe interrupts a running global BA, idle
refinement is capped per call, and the fast window search equals a brute-force one."""

from pathlib import Path

import numpy as np
import pytest

from dronehold.camera import Camera
from dronehold.config import Settings
from dronehold.errors import DroneholdError
from dronehold.geometry import invert
from dronehold.mapper import mapper as mapper_module
from dronehold.mapper.associate import _window_search
from dronehold.vision.ba import SOLVE_FLOPS_PER_UNIT, BundleAdjuster
from dronehold.mapper.stage import MapperStage
from dronehold.bench.synthetic_map import ba_problem, hover_pose

from mapper_helpers import keyframe_message

REPO = Path(__file__).resolve().parent.parent
SETTINGS = Settings()
CAM = Camera.from_settings(SETTINGS.camera)


def _sliced(problem, slice_units, max_iterations=10):
    ba = BundleAdjuster(problem, max_iterations, rel_tol=1e-3, slice_units=slice_units)
    units = []
    while ba.work_slice():
        units.append(ba.last_slice_units)
    units.append(ba.last_slice_units)
    return ba, units


def test_sliced_global_ba_matches_the_whole_run():
    syn = ba_problem(n_cams=12, n_points=600, noise_px=0.3, seed=11)
    whole = BundleAdjuster(syn.problem, 10, rel_tol=1e-3, slice_units=3000)
    whole.run()
    # slices of the same chunks, only paused in between -> the same numbers
    ba, units = _sliced(syn.problem, slice_units=3000)
    assert len(units) > 5 * ba.result.iterations          # really sliced
    np.testing.assert_array_equal(ba.X, whole.X)
    np.testing.assert_array_equal(ba.T, whole.T)
    assert ba.result.iterations == whole.result.iterations
    assert ba.result.final_cost == whole.result.final_cost
    # and a different chunking (one chunk per phase) agrees to rounding
    big = BundleAdjuster(syn.problem, 10, rel_tol=1e-3, slice_units=10 ** 9)
    big.run()
    np.testing.assert_allclose(big.X, whole.X, atol=1e-9)
    np.testing.assert_allclose(big.T, whole.T, atol=1e-9)
    assert whole.result.final_rms_px < 0.5 < whole.result.initial_rms_px


def test_no_slice_exceeds_the_work_bound():
    syn = ba_problem(n_cams=10, n_points=500, seed=12)
    for bound in (2000, 7000, 40000):
        ba, units = _sliced(syn.problem, slice_units=bound)
        assert max(units) <= bound and ba.max_slice_units <= bound
        assert sum(units) == ba.units_total
        # slices are filled: on average more than half the bound, except the last
        if len(units) > 2:
            assert np.mean(units[:-1]) > 0.5 * bound


def test_a_dense_solve_over_the_bound_runs_alone_in_its_slice():
    syn = ba_problem(n_cams=30, n_points=300, seed=13)
    solve_units = int((6 * 29) ** 3 / 3 / SOLVE_FLOPS_PER_UNIT)
    bound = solve_units // 2
    ba, units = _sliced(syn.problem, slice_units=bound, max_iterations=2)
    over = [u for u in units if u > bound]
    assert over and all(u == solve_units for u in over)


def test_bad_slice_bound_is_a_clear_error():
    syn = ba_problem(n_cams=3, n_points=20, seed=5)
    with pytest.raises(DroneholdError, match="slice_units"):
        BundleAdjuster(syn.problem, slice_units=0)


def _four_keyframe_stage(room_renderer, bound):
    st = MapperStage(SETTINGS.replace(mapper={"ba_slice_units": bound}), CAM)
    T_w_c1 = hover_pose(0.0)
    st.handle(keyframe_message(room_renderer.render(T_w_c1, noise_seed=1), 1.0, "init"))
    st.handle(keyframe_message(room_renderer.render(hover_pose(0.1), noise_seed=2), 2.0, "init"))
    for i, x in enumerate([0.2, 0.3]):
        T_map = invert(T_w_c1) @ hover_pose(x)
        st.handle(keyframe_message(room_renderer.render(hover_pose(x), noise_seed=3 + i), 3.0 + i, "user", T_map))
    return st, T_w_c1


def test_keyframe_interrupts_sliced_global_ba_and_it_restarts(room_renderer):
    bound = 5000
    st, T_w_c1 = _four_keyframe_stage(room_renderer, bound)
    m = st.maker.map
    assert st.maker.global_dirty
    st.tick(10.0)                                   # starts the global BA: its set-up runs on the next ticks
    assert st.maker.global_ba_running and st.maker._global is None
    setup_ticks = 0
    while st.maker._global is None and setup_ticks < 50:
        st.tick(10.05 + 0.05 * setup_ticks)
        setup_ticks += 1
        assert st.maker.global_ba_running
    # (the set-up gathers GLOBAL_SETUP_POINTS points per tick, then sets up the adjuster)
    n_points = len(m.points)
    assert setup_ticks == -(-n_points // mapper_module.GLOBAL_SETUP_POINTS) + 1
    for k in range(3):                              # a few slices, each within the bound
        st.tick(11.0 + 0.05 * k)
        assert st.maker.global_ba_running
        assert 0 < st.maker.last_global_slice_units <= bound
    runs = st.counts["global_ba_runs"]
    interrupted = st.maker._global[0]
    # a keyframe between ticks: added at once, the running global BA dropped unapplied
    T_map = invert(T_w_c1) @ hover_pose(0.4)
    out = st.handle(keyframe_message(room_renderer.render(hover_pose(0.4), noise_seed=7), 11.0, "user", T_map))
    assert any(getattr(msg, "name", "") == "keyframe_added" for msg in out)
    assert len(m.keyframes) == 5 and not st.maker.global_ba_running and st.maker.global_dirty
    assert not interrupted.done and st.counts["global_ba_runs"] == runs
    # later ticks start a new one over the 5 keyframes and finish it, slice by slice
    ticks = 0
    started = False
    while st.counts["global_ba_runs"] == runs and ticks < 2000:
        st.tick(12.0 + 0.05 * ticks)
        ticks += 1
        started |= st.maker.global_ba_running
        if st.maker.global_ba_running:
            assert st.maker.last_global_slice_units <= bound
    assert started and st.counts["global_ba_runs"] == runs + 1 and ticks > 10
    assert st.maker._global is None and len(m.keyframes) == 5


def test_a_finished_global_ba_is_applied_before_a_new_keyframe(room_renderer, monkeypatch):
    st, T_w_c1 = _four_keyframe_stage(room_renderer, 20000)
    st.tick(10.0)
    ticks = 0
    while (st.maker._global is None or not st.maker._global[0].done) and ticks < 500:   # the apply is the next tick's
        st.tick(10.05 + 0.05 * ticks)
        ticks += 1
    finished = st.maker._global[0]
    assert finished.done and st.maker.global_ba_running
    applied = []
    real = st.maker._apply
    monkeypatch.setattr(st.maker, "_apply", lambda ba, kf_ids, point_ids: applied.append(ba) or real(ba, kf_ids, point_ids))
    T_map = invert(T_w_c1) @ hover_pose(0.4)
    st.handle(keyframe_message(room_renderer.render(hover_pose(0.4), noise_seed=7), 11.0, "user", T_map))
    assert applied[0] is finished and not st.maker.global_ba_running
    assert len(st.maker.map.keyframes) == 5 and st.maker.global_dirty


def test_refinement_searches_at_most_its_cap_per_call(room_renderer, monkeypatch):
    st = MapperStage(SETTINGS, CAM)
    T_w_c1 = hover_pose(0.0)
    st.handle(keyframe_message(room_renderer.render(T_w_c1, noise_seed=1), 1.0, "init"))
    st.handle(keyframe_message(room_renderer.render(hover_pose(0.1), noise_seed=2), 2.0, "init"))
    for i, (x, z) in enumerate([(0.25, 1.0), (0.0, 1.2), (0.25, 1.2)]):
        T_map = invert(T_w_c1) @ hover_pose(x, z_m=z)
        st.handle(keyframe_message(room_renderer.render(hover_pose(x, z_m=z), noise_seed=3 + i), 3.0 + i, "user", T_map))
    searched = []
    real = mapper_module.find_points

    def counting(camera, m, kf, point_ids, params=None):
        searched.append(len(point_ids))
        return real(camera, m, kf, point_ids, params)

    monkeypatch.setattr(mapper_module, "find_points", counting)
    added = sum(st.maker.refine_step() for _ in range(40))
    assert searched and max(searched) <= mapper_module.REFINE_MAX_POINTS
    assert max(searched) == mapper_module.REFINE_MAX_POINTS      # the cap was needed here
    assert added > 0


def _brute_force(img, templates, pred, radius_px):
    S = templates.shape[-1]
    half = S // 2
    h, w = img.shape
    r = int(np.ceil(radius_px))
    best, pos = [], []
    for t, p in zip(templates.astype(np.float64), pred):
        c = np.round(p).astype(int)
        t0 = t - t.mean()
        scores = {}
        for dy in range(-r, r + 1):
            for dx in range(-r, r + 1):
                x, y = c[0] + dx, c[1] + dy
                if dx * dx + dy * dy > radius_px ** 2 or x - half < 0 or y - half < 0 or x + half > w or y + half > h:
                    continue
                patch = img[y - half:y + half, x - half:x + half].astype(np.float64)
                scores[(x, y)] = float(((patch - patch.mean() - t0) ** 2).sum())
        k = min(scores, key=scores.get)
        best.append(scores[k])
        pos.append(k)
    return np.array(best), np.array(pos, float)


def test_window_search_equals_brute_force_zmssd():
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (60, 80)).astype(np.uint8)
    # templates cut from the image (with noise) at known places, predictions off by a few px,
    # some close to the border (the window is clipped there)
    true = np.array([[20, 20], [40, 30], [70, 50], [10, 52], [7, 7], [74, 9]])
    templates = np.array([img[y - 4:y + 4, x - 4:x + 4] for x, y in true], np.float32)
    templates += rng.normal(0, 3, templates.shape).astype(np.float32)
    pred = true + rng.uniform(-2.5, 2.5, true.shape)
    best, pos = _window_search(img, templates, pred, 4.0)
    best_ref, pos_ref = _brute_force(img, templates, pred, 4.0)
    np.testing.assert_allclose(best, best_ref, rtol=1e-9, atol=1e-6)
    np.testing.assert_array_equal(pos, pos_ref)
    inner = np.all((true >= 9) & (true <= np.array([80, 60]) - 9), axis=1)
    np.testing.assert_array_equal(pos[inner], true[inner])


def test_vectorised_cull_drops_exactly_the_bad_points():
    from dronehold.mapper.map import Map
    from dronehold.mapper.mapper import MAX_MISSES, MapMaker

    rng = np.random.default_rng(4)
    img = rng.integers(0, 256, (CAM.height, CAM.width)).astype(np.uint8)
    maker = MapMaker(CAM, SETTINGS)
    m = maker.map = Map(CAM, 1, SETTINGS.tracker.levels, SETTINGS.tracker.fast_thresholds)
    k1 = m.add_keyframe(img, np.eye(4)).id
    T_side = np.eye(4)
    T_side[0, 3] = -0.1
    k2 = m.add_keyframe(img, T_side.copy()).id
    T_side[0, 3] = 0.1
    k3 = m.add_keyframe(img, T_side).id
    uv = np.array([320.0, 180.0])

    def point(xyz, kfs, source):
        p = m.add_point(np.array(xyz, float), source, 0, uv)
        for k in kfs:
            m.add_observation(p.id, k, uv, 0)
        return p

    good = point([0.0, 0.0, 3.0], [k1, k3], k1)
    lonely = point([0.0, 0.0, 3.0], [k1], k1)                          # one observation
    orphan = point([0.0, 0.0, 3.0], [k3, k2], k1)                      # its source keyframe lost it
    behind = point([0.0, 0.0, -3.0], [k1, k3], k1)                     # behind the cameras
    missed = point([0.0, 0.0, 3.0], [k1, k3], k1)
    missed.n_missed, missed.n_found = MAX_MISSES, 1
    kept_missed = point([0.0, 0.0, 3.0], [k1, k3], k1)
    kept_missed.n_missed, kept_missed.n_found = MAX_MISSES, MAX_MISSES
    maker._cull([good.id, lonely.id, orphan.id, behind.id, missed.id, kept_missed.id, 999])
    assert set(m.points) == {good.id, kept_missed.id}
    assert maker.delta.removed_points == {lonely.id, orphan.id, behind.id, missed.id}
    assert all(p not in m.keyframes[k].points for k in (k1, k2, k3) for p in maker.delta.removed_points)

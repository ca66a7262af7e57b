"""Bundle adjustment: reduces reprojection error, recovers structure up to gauge, rejects outliers, stops on request."""

import numpy as np
import pytest

from dronehold.errors import DroneholdError
from dronehold.mapper.align import umeyama_sim3
from dronehold.vision.ba import BAProblem, BundleAdjuster
from dronehold.bench.synthetic_map import ba_problem


def _structure_error(X_est, X_true):
    s, R, t = umeyama_sim3(X_est, X_true)
    return float(np.sqrt(np.mean(np.sum((s * X_est @ R.T + t - X_true) ** 2, axis=1))))


def test_ba_reduces_error_and_recovers_structure():
    syn = ba_problem(n_cams=8, n_points=300, noise_px=0.2, seed=1)
    ba = BundleAdjuster(syn.problem, max_iterations=20)
    before = ba.residual_rms_px()
    err_before = _structure_error(syn.problem.points_xyz, syn.points_true)
    res = ba.run()
    after = ba.residual_rms_px()
    assert before > 5.0
    # residual down to the noise level (0.2 px per axis -> ~0.28 px norm, minus the fitted dof)
    assert after < 0.3
    assert res.final_cost < res.initial_cost
    err_after = _structure_error(ba.X, syn.points_true)
    # depth uncertainty of points 3-6 m away seen over a 0.7 m baseline at 0.2 px is ~2 cm
    assert err_after < 0.4 * err_before
    assert err_after < 0.03
    # the fixed camera did not move
    np.testing.assert_allclose(ba.T[0], syn.problem.T_cam_from_map[0])


def test_ba_marks_outliers():
    # a start as close as the mapper's (points from triangulation, poses from the tracker)
    syn = ba_problem(n_cams=6, n_points=200, outlier_fraction=0.05, seed=2, pose_noise=0.01, point_noise=0.02)
    res = BundleAdjuster(syn.problem).run()
    flagged = res.outliers
    # most planted outliers flagged, few good observations lost
    assert flagged[syn.outlier_mask].mean() > 0.9
    assert flagged[~syn.outlier_mask].mean() < 0.02
    assert res.final_rms_px < 0.8


def test_ba_stops_when_asked():
    syn = ba_problem(n_cams=6, n_points=150, seed=3)
    calls = []
    res = BundleAdjuster(syn.problem, max_iterations=20).run(should_stop=lambda: calls.append(1) or len(calls) >= 2)
    assert res.aborted and res.iterations == 2


def test_ba_step_slices_match_run():
    syn = ba_problem(n_cams=5, n_points=100, seed=4)
    a = BundleAdjuster(syn.problem, max_iterations=5)
    while a.step():
        pass
    b = BundleAdjuster(syn.problem, max_iterations=5)
    b.run()
    np.testing.assert_allclose(a.X, b.X)
    assert a.result.iterations == b.result.iterations <= 5


def test_ba_rejects_inconsistent_problem():
    syn = ba_problem(n_cams=3, n_points=20, seed=5)
    p = syn.problem
    bad = BAProblem(p.T_cam_from_map, p.points_xyz, p.obs_cam, p.obs_point + 100, p.obs_xy, p.fixed_cams)
    with pytest.raises(DroneholdError):
        BundleAdjuster(bad)

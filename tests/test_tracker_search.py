"""The tracker's vectorised search pieces against plain versions: the (prediction,
corner) pairing of `_pairs_within` against brute force, and the pose optimiser's
early stop against running it to full convergence (same optimum within its noise)."""

import numpy as np
import pytest

from dronehold.camera import Camera
from dronehold.config import Settings
from dronehold.geometry import se3_exp
from dronehold.tracker.pose import optimise_pose
from dronehold.tracker.tracker import _corner_table, _pairs_within
from dronehold.vision.pyramid import build_pyramid


@pytest.fixture(scope="module")
def table():
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (360, 640)).astype(np.uint8)
    img = (img // 64 * 64).astype(np.uint8)         # blocky: plenty of FAST corners on every level
    return _corner_table(build_pyramid(img, 4, (10, 15, 15, 10)))


def _brute_pairs(pred, pred_level, table, radius_L):
    out = set()
    for i, (p, L) in enumerate(zip(pred.astype(float), pred_level)):
        on = np.flatnonzero(table.level == L)
        d2 = ((table.xy[on].astype(float) - p) ** 2).sum(axis=1)
        out |= {(i, int(c)) for c in on[d2 <= float(radius_L[L]) ** 2 + 1e-6]}
    return out


@pytest.mark.parametrize("seed", range(6))
def test_pairs_within_finds_exactly_the_brute_force_pairs(table, seed):
    rng = np.random.default_rng(seed)
    assert min(np.bincount(table.level, minlength=4)) > 20
    n = 400
    level = np.sort(rng.choice(4, n, p=[0.55, 0.25, 0.12, 0.08]))
    w, h = table.width[level], table.height[level]
    # some predictions outside the image, some exactly on corners (distance 0)
    pred = np.column_stack([rng.uniform(-4, w + 4), rng.uniform(-4, h + 4)]).astype(np.float32)
    on = rng.choice(len(table.xy), 60)
    pred = np.concatenate([pred, table.xy[on]])
    level = np.concatenate([level, table.level[on]])
    o = np.argsort(level, kind="stable")
    pred, level = pred[o], level[o]
    radius_L = np.maximum(rng.uniform(3.0, 20.0) / 2.0 ** np.arange(4), 2.0)
    pi, ci = _pairs_within(pred, level, table, radius_L)
    assert np.all(np.diff(pi) >= 0), "pairs must come sorted by prediction"
    got = set(zip(pi.tolist(), ci.tolist()))
    assert len(got) == len(pi), "no pair twice"
    assert got == _brute_pairs(pred, level, table, radius_L)


def test_pairs_within_empty_inputs(table):
    radius_L = np.array([5.0, 2.5, 2.0, 2.0])
    pi, ci = _pairs_within(np.zeros((0, 2), np.float32), np.zeros(0, np.int64), table, radius_L)
    assert len(pi) == len(ci) == 0
    far = np.array([[-100.0, -100.0]], np.float32)
    pi, ci = _pairs_within(far, np.zeros(1, np.int64), table, radius_L)
    assert len(pi) == 0


def test_pose_early_stop_lands_within_noise_of_the_converged_optimum():
    rng = np.random.default_rng(7)
    cam = Camera.from_settings(Settings().camera)
    X = np.column_stack([rng.uniform(-2, 2, 500), rng.uniform(-1, 1, 500), rng.uniform(2, 5, 500)])
    T_true = se3_exp(np.array([0.02, -0.01, 0.03, 0.01, -0.02, 0.005]))
    uv = cam.project(X @ T_true[:3, :3].T + T_true[:3, 3]) + rng.normal(0, 0.5, (500, 2))
    uv[:60] += rng.uniform(-20, 20, (60, 2))                      # outliers
    T0 = se3_exp(np.array([0.01, 0.01, -0.02, 0.003, 0.004, -0.002])) @ T_true
    fast = optimise_pose(cam, T0, X, uv, iterations=10)
    full = optimise_pose(cam, fast.T_cam_from_map, X, uv, iterations=60)
    d = np.linalg.inv(fast.T_cam_from_map)[:3, 3] - np.linalg.inv(full.T_cam_from_map)[:3, 3]
    sigma_dist = float(np.sqrt(d @ np.linalg.solve(full.covariance_map[:3, :3], d)))
    assert fast.iterations < 10
    assert sigma_dist < 0.5, sigma_dist
    assert (fast.weights[:60] == 0).mean() > 0.8                  # the outliers are rejected

"""Bundle-adjustment timings on synthetic maps (figures, never assertions).

`local_ba_timings(sizes)` is what `dronehold bench tracker` prints as the local
BA cost: for a map of N keyframes (a sideways path, ~1000 points in view of each
keyframe, each point seen by ~6 neighbouring keyframes, 0.5 px noise, slightly
perturbed start), the time of one local bundle adjustment as the mapper runs it
after a keyframe (the newest keyframe and its 4 nearest free, every other
keyframe that sees their points fixed, up to `[mapper] ba_iterations`).
`python -m dronehold.mapper.bench` also prints global BA times.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

from dronehold.geometry import invert, se3_exp
from dronehold.mapper.ba import BAProblem, BundleAdjuster


def _map_problem(n_kf: int, free_last: int | None, seed: int = 0, points_per_kf: int = 170,
                 iterations_noise: float = 0.01) -> BAProblem:
    rng = np.random.default_rng(seed)
    spacing = 0.2
    T = np.array([invert(se3_exp(np.r_[spacing * i, 0.0, 0.0, rng.normal(0, 0.01, 3)])) for i in range(n_kf)])
    # points spread along the path at 2-5 m, each seen from the keyframes within ~0.6 m
    n_pts = points_per_kf * n_kf
    x = rng.uniform(-1.5, spacing * (n_kf - 1) + 1.5, n_pts)
    X = np.column_stack([x, rng.uniform(-1.0, 1.0, n_pts), rng.uniform(2.0, 5.0, n_pts)])
    cam, pt, xy = [], [], []
    for c in range(n_kf):
        P = X @ T[c, :3, :3].T + T[c, :3, 3]
        uv = P[:, :2] / P[:, 2:3]
        seen = np.flatnonzero((np.abs(uv[:, 0]) < 0.55) & (np.abs(uv[:, 1]) < 0.32))
        cam.append(np.full(len(seen), c))
        pt.append(seen)
        xy.append(uv[seen] + rng.normal(0, 0.5 / 570.0, (len(seen), 2)))
    cam_a, pt_a, xy_a = np.concatenate(cam), np.concatenate(pt), np.concatenate(xy)
    fixed = np.ones(n_kf, bool) if free_last else np.zeros(n_kf, bool)
    if free_last:
        fixed[-free_last:] = False
        # the local problem: only the points the free keyframes see, and their observers
        keep_pts = np.unique(pt_a[~fixed[cam_a]])
    else:
        fixed[0] = True
        keep_pts = np.unique(pt_a)
    sel = np.isin(pt_a, keep_pts)
    cams_used = np.unique(cam_a[sel])
    cam_map = -np.ones(n_kf, np.int64)
    cam_map[cams_used] = np.arange(len(cams_used))
    pt_map = -np.ones(n_pts, np.int64)
    pt_map[keep_pts] = np.arange(len(keep_pts))
    T_start = T[cams_used].copy()
    fx = fixed[cams_used]
    for i in np.flatnonzero(~fx):
        T_start[i] = se3_exp(rng.normal(0, iterations_noise, 6)) @ T_start[i]
    X_start = X[keep_pts] + rng.normal(0, 0.02, (len(keep_pts), 3))
    return BAProblem(T_start, X_start, cam_map[cam_a[sel]], pt_map[pt_a[sel]], xy_a[sel], fx, 570.0)


def _time_ba(prob: BAProblem, iterations: int, repeats: int) -> tuple[float, int, int]:
    times = []
    its = 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        res = BundleAdjuster(prob, iterations).run()
        times.append((time.perf_counter() - t0) * 1e3)
        its = res.iterations
    return float(np.median(times)), its, len(prob.obs_cam)


def local_ba_timings(sizes=(5, 10, 20), iterations: int = 20, repeats: int = 3) -> dict:
    """{N keyframes: ms} for one local BA (5 free keyframes) on an N-keyframe synthetic map."""
    return {int(n): round(_time_ba(_map_problem(int(n), min(5, int(n))), iterations, repeats)[0], 1) for n in sizes}


def global_ba_timings(sizes=(5, 10, 20, 40), iterations: int = 20, repeats: int = 1) -> dict:
    return {int(n): round(_time_ba(_map_problem(int(n), None), iterations, repeats)[0], 1) for n in sizes}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dronehold.mapper.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    out = {"local_ba_ms": local_ba_timings(), "global_ba_ms": global_ba_timings()}
    if args.json:
        print(json.dumps(out))
    else:
        for key, table in out.items():
            print(key + ": " + ", ".join(f"{n} keyframes {ms:.0f} ms" for n, ms in table.items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

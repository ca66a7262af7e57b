"""`dronehold bench mapper`: what the mapper costs, in CPU time (figures, never assertions).

Room maps (the simulator's rendered room, `etc/scenes/room.toml`): the two-view
initialisation (10 cm slide), then "user" keyframes at the true poses along a
lawnmower path (rows of 9 positions 20 cm apart, rows 20-40 cm apart in height,
a few degrees of yaw), as many as the largest size asked for. At each size N:

- keyframe insertion: the next 3 keyframes of the path added to a copy of the
  N-keyframe map, CPU ms by step (`MapMaker.add_keyframe`'s laps: pyramid,
  refind, epipolar, local_ba, cull), median over the 3, and local BA iterations;
- global BA: one whole Levenberg-Marquardt iteration (what one tick used to do),
  then the global BA as `MapperStage` runs it, one step per `tick()` — ticks
  needed, the longest tick (CPU ms; work units of the largest slice, `[mapper]
  ba_slice_units`), the set-up ticks (gathering the problem) and the last one
  (apply, cull, MapUpdate), the total —
  and the map's quality before and after: reprojection RMS and the keyframes'
  RMS distance from their true positions; then idle refinement ticks (the
  longest).

`local_ba_timings(sizes)` (synthetic maps, also printed by `dronehold bench
tracker`): one local bundle adjustment as the mapper runs it after a keyframe
(5 free keyframes, ~1000 points in view of each, ~6 observations per point, the
rest fixed). CPU times are process time: other flights share this machine.
"""

from __future__ import annotations

import argparse
import copy
import json
import time

import numpy as np

from dronehold.geometry import invert, se3_exp
from dronehold.vision.ba import BAProblem, BundleAdjuster

NEXT_KEYFRAMES = 3            # insertions measured per map size
REFINE_TICKS_PER_KEYFRAME = 2
MAX_SIZE = 60                 # the lawnmower path's 63 positions, minus the measured insertions


def _cpu_ms(t0: float) -> float:
    return (time.process_time() - t0) * 1e3


# ----------------------------------------------------------------------------- room maps
def lawnmower_path(n: int) -> list[tuple[float, float, float]]:
    """(x m, height m, yaw deg) of n keyframe positions in front of the room's far wall."""
    out = []
    xs = np.arange(-0.8, 0.81, 0.2)
    for j, z in enumerate([1.0, 1.2, 0.8, 1.4, 0.7, 1.1, 0.9]):
        for x in (xs if j % 2 == 0 else xs[::-1]):
            out.append((float(x), z, 4.0 * float(np.sin(3 * x))))
    if n > len(out):
        raise ValueError(f"the lawnmower path has {len(out)} positions, {n} asked for")
    return out[:n]


def _map_rms_px(maker) -> float:
    m = maker.map
    prob, _, _ = maker._problem(sorted(m.keyframes), point_ids=sorted(m.points))
    return BundleAdjuster(prob).residual_rms_px()


def room_costs(sizes=(5, 10, 20), seed: int = 0) -> dict:
    """{"insertion": {N: {...}}, "global_ba": {N: {...}}} on the room (see the module docstring)."""
    from dronehold.camera import Camera
    from dronehold.config import SCENES_DIR, Settings
    from dronehold.mapper.mapper import MapMaker
    from dronehold.mapper.stage import MapperStage
    from dronehold.bench.synthetic_map import hover_pose
    from dronehold.sim.render import Renderer
    from dronehold.sim.scene import Scene

    settings = Settings()
    cam = Camera.from_settings(settings.camera)
    renderer = Renderer(Scene.load(SCENES_DIR / "room.toml"), cam)
    sizes = sorted({int(n) for n in sizes})
    path = lawnmower_path(max(sizes) + NEXT_KEYFRAMES)
    T_w_c1 = hover_pose(0.0)

    def view(k: int) -> tuple[np.ndarray, np.ndarray]:
        x, z, yaw = path[k]
        P = hover_pose(x, 0.0, z, yaw)
        return renderer.render(P, noise_seed=seed * 1000 + 10 + k), invert(T_w_c1) @ P

    maker = MapMaker(cam, settings)
    maker.initialise(renderer.render(T_w_c1, noise_seed=seed * 1000 + 1),
                     renderer.render(hover_pose(0.1), noise_seed=seed * 1000 + 2), 0.0, 0.1)
    # true keyframe poses in the map frame (keyframe 1's camera; the init baseline is the true 10 cm)
    truth = {1: np.eye(4), 2: invert(T_w_c1) @ hover_pose(0.1)}
    out: dict = {"insertion": {}, "global_ba": {}}
    k = 1                                     # path[0] is the first init view
    while True:
        n = len(maker.map.keyframes)
        if n in sizes:
            out["insertion"][n] = _insertion(copy.deepcopy(maker), [view(j) for j in range(k, k + NEXT_KEYFRAMES)])
            out["global_ba"][n] = _global(copy.deepcopy(maker), MapperStage, settings, cam, truth)
        if n >= max(sizes):
            break
        img, T = view(k)
        truth[maker.add_keyframe(img, T, 1.0 + k, k).kf_id] = T
        k += 1
    return out


def _keyframe_error_mm(maker, truth: dict) -> float:
    """RMS distance of the keyframe centres from the truth (no alignment: the map's
    gauge is keyframe 1 and its scale the true init baseline)."""
    m = maker.map
    d = [np.linalg.norm(kf.centre - truth[k][:3, 3]) for k, kf in m.keyframes.items() if k in truth]
    return float(np.sqrt(np.mean(np.square(d)))) * 1e3


def _insertion(maker, views) -> dict:
    laps, totals, its = [], [], []
    for j, (img, T) in enumerate(views):
        t0 = time.process_time()
        rep = maker.add_keyframe(img, T, 100.0 + j, 10_000 + j)
        totals.append(_cpu_ms(t0))
        laps.append(rep.timings_ms)
        its.append(rep.ba.iterations if rep.ba is not None else 0)
    res = {"total_ms": round(float(np.median(totals)), 1)}
    for step in laps[0]:
        res[step + "_ms"] = round(float(np.median([lap[step] for lap in laps])), 1)
    res["local_ba_iterations"] = int(np.median(its))
    return res


def _global(maker, stage_cls, settings, cam, truth: dict) -> dict:
    m = maker.map
    ids = sorted(m.keyframes)
    prob, _, _ = maker._problem(ids[1:], point_ids=sorted(m.points), fixed_extra=[ids[0]])
    t0 = time.process_time()
    BundleAdjuster(prob).step()
    one_iteration = _cpu_ms(t0)
    rms_before = _map_rms_px(maker)
    err_before = _keyframe_error_mm(maker, truth)
    st = stage_cls(settings, cam)
    st.maker = maker
    maker.global_dirty = True
    ticks, units, setup = [], [], []
    runs = st.counts["global_ba_runs"]
    while st.counts["global_ba_runs"] == runs and len(ticks) < 100_000:
        in_setup = maker._global is None          # the start and the problem's set-up
        t0 = time.process_time()
        st.tick(0.05 * len(ticks))
        ticks.append(_cpu_ms(t0))
        units.append(maker.last_global_slice_units)
        if in_setup:
            setup.append(ticks[-1])
    rms_after = _map_rms_px(maker)
    err_after = _keyframe_error_mm(maker, truth)
    refine = []
    for j in range(REFINE_TICKS_PER_KEYFRAME * len(m.keyframes)):
        t0 = time.process_time()
        st.tick(1000.0 + 0.05 * j)
        refine.append(_cpu_ms(t0))
    return {"one_iteration_ms": round(one_iteration, 1), "ticks": len(ticks), "longest_tick_ms": round(max(ticks), 1),
            "setup_ticks": len(setup), "longest_setup_tick_ms": round(max(setup), 1), "last_tick_ms": round(ticks[-1], 1),
            "total_ms": round(sum(ticks), 1),
            "largest_slice_units": int(max(units)), "slice_units": int(settings.mapper.ba_slice_units),
            "observations": int(len(prob.obs_cam)), "points": int(len(prob.points_xyz)),
            "rms_before_px": round(rms_before, 3), "rms_after_px": round(rms_after, 3),
            "keyframe_error_before_mm": round(err_before, 2), "keyframe_error_after_mm": round(err_after, 2),
            "longest_refine_tick_ms": round(max(refine), 1) if refine else 0.0}


# ----------------------------------------------------------------------------- synthetic local BA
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
    from dronehold.mapper.mapper import BA_REL_TOL

    times = []
    its = 0
    for _ in range(repeats):
        t0 = time.process_time()
        res = BundleAdjuster(prob, iterations, rel_tol=BA_REL_TOL).run()
        times.append(_cpu_ms(t0))
        its = res.iterations
    return float(np.median(times)), its, len(prob.obs_cam)


def local_ba_timings(sizes=(5, 10, 20), iterations: int = 20, repeats: int = 3) -> dict:
    """{N keyframes: CPU ms} for one local BA (5 free keyframes) on an N-keyframe synthetic map,
    with the mapper's convergence rule."""
    return {int(n): round(_time_ba(_map_problem(int(n), min(5, int(n))), iterations, repeats)[0], 1) for n in sizes}


# ----------------------------------------------------------------------------- CLI
def _sizes(text: str) -> list[int]:
    try:
        sizes = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--sizes takes comma-separated keyframe counts, not {text!r}") from None
    if not sizes or min(sizes) < 3 or max(sizes) > MAX_SIZE:
        raise argparse.ArgumentTypeError(f"--sizes must be between 3 (global BA needs 3 keyframes) and {MAX_SIZE}")
    return sizes


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="dronehold bench mapper", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    ap.add_argument("--sizes", type=_sizes, default=[5, 10, 20], help="map sizes in keyframes (default 5,10,20)")
    args = ap.parse_args(argv)
    out = room_costs(args.sizes)
    out["local_ba_synthetic_ms"] = local_ba_timings(args.sizes)
    if args.json:
        print(json.dumps(out))
        return 0
    print("keyframe insertion, room (CPU ms, median of 3 insertions):")
    for n, r in out["insertion"].items():
        steps = "  ".join(f"{k[:-3]} {v:.0f}" for k, v in r.items() if k.endswith("_ms") and k != "total_ms")
        print(f"  {n:3d} keyframes: {r['total_ms']:5.0f} ms  ({steps}; local BA {r['local_ba_iterations']} iterations)")
    print("global BA, room, one slice per mapper tick (CPU ms):")
    for n, r in out["global_ba"].items():
        print(f"  {n:3d} keyframes ({r['observations']} observations): one LM iteration {r['one_iteration_ms']:.0f} ms; "
              f"sliced: {r['ticks']} ticks, longest {r['longest_tick_ms']:.0f} ms (set-up {r['setup_ticks']} ticks, longest "
              f"{r['longest_setup_tick_ms']:.0f}; apply {r['last_tick_ms']:.0f}), {r['largest_slice_units']}/{r['slice_units']} "
              f"units, total {r['total_ms']:.0f} ms; "
              f"RMS {r['rms_before_px']:.3f} -> {r['rms_after_px']:.3f} px, keyframes off by "
              f"{r['keyframe_error_before_mm']:.1f} -> {r['keyframe_error_after_mm']:.1f} mm; longest refinement tick {r['longest_refine_tick_ms']:.0f} ms")
    print("local BA, synthetic (5 free keyframes): " + ", ".join(
        f"{n} keyframes {ms:.0f} ms" for n, ms in out["local_ba_synthetic_ms"].items()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

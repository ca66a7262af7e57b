"""`dronehold bench tracker [--json] [--frames N]`: what one tracked frame costs, by step.

Renders a hover sequence (640x360, the simulator's `room` scene, small random
motion like a holding drone) and tracks it against maps built from the known
geometry (`bench.known_map`): ~1000 points in view, then the same view with
5k and 20k map points in total (extra keyframes looking elsewhere in the room)
to show the visible-set index keeps the cost flat, plus the 20k map with the
index switched off (every point projected) for contrast, the 1k map with the
fixed full fine radius (adaptive_fine_radius off), and the 1k map with
fine_points = 500 (half the fine-stage search) for the cost/accuracy trade. Figures: median and
p95 CPU ms per frame (thread CPU time, so other load on the machine does
not inflate it; the wall-clock median is printed beside it), split into pyramid+FAST, projection, patch search and pose (median and p95 each);
found/searched; position error against the true poses; median fine search
radius. Single-threaded (OpenCV
threads off). Local bundle-adjustment time for 5/10/20 keyframes comes from the
mapper's `dronehold.bench.mapper.local_ba_timings(sizes)` when it exists.
Prints figures; asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from dronehold import config, geometry  # noqa: E402
from dronehold.camera import camera_from_settings_or_file  # noqa: E402
from dronehold.bench.known_map import map_update_from_views, scene_depth_fn  # noqa: E402
from dronehold.tracker.replica import MapReplica  # noqa: E402
from dronehold.tracker.tracker import Tracker  # noqa: E402

STEPS = ("pyramid", "projection", "search", "pose")
SCENE = config.SCENES_DIR / "room.toml"


def hover_poses(n: int, seed: int = 0, altitude_m: float = 1.0) -> list[np.ndarray]:
    """Camera poses of a drone holding position: a few cm and degrees of slow wander."""
    rng = np.random.default_rng(seed)
    ph = rng.uniform(0, 2 * math.pi, 6)
    out = []
    for i in range(n):
        t = i / 30.0
        x = 0.05 * math.sin(0.9 * t + ph[0])
        y = 0.04 * math.sin(0.7 * t + ph[1])
        z = altitude_m + 0.03 * math.sin(1.1 * t + ph[2])
        yaw = math.radians(4.0 * math.sin(0.5 * t + ph[3]))
        roll = math.radians(2.0 * math.sin(1.3 * t + ph[4]))
        pitch = math.radians(2.0 * math.sin(1.7 * t + ph[5]))
        out.append(geometry.T_world_from_cam(np.array([x, y, z]), roll, pitch, yaw, 0.2))
    return out


def build_map(renderer, scene, camera, total_points: int, seed: int = 0):
    """Two keyframes in view (~1000 points kept), plus keyframes looking elsewhere in
    the room until the map holds `total_points`."""
    poses = [geometry.T_world_from_cam(np.array([0.0, 0.0, 1.0]), 0, 0, 0, 0.2),
             geometry.T_world_from_cam(np.array([0.1, 0.0, 1.0]), 0, 0, 0, 0.2)]
    images = [renderer.render(T, noise_seed=1000 + i) for i, T in enumerate(poses)]
    depth = scene_depth_fn(scene, camera)
    update = map_update_from_views(images, poses, depth, points_per_level=(500, 150, 80, 20))
    rng = np.random.default_rng(seed)
    k = 0
    while len(update.point_ids) < total_points:
        # keyframes looking sideways or back (yaw 90..270 deg), anywhere in the room
        yaw = math.radians(rng.uniform(90.0, 270.0))
        pos = np.array([rng.uniform(-1.0, 1.0), rng.uniform(-0.5, 1.5), rng.uniform(0.6, 1.6)])
        T = geometry.T_world_from_cam(pos, 0, 0, yaw, 0.2)
        img = renderer.render(T, noise_seed=2000 + k)
        extra = map_update_from_views([img], [T], depth, points_per_level=(700, 300, 100, 40),
                                      first_point_id=10 ** 6 + 10 ** 4 * k)
        kid = len(update.keyframes)
        update = update.replace(keyframes=update.keyframes + [dict(extra.keyframes[0], id=kid)],
                                point_ids=update.point_ids + extra.point_ids,
                                point_xyz=update.point_xyz + extra.point_xyz,
                                point_keyframe=update.point_keyframe + [kid] * len(extra.point_ids),
                                point_level=update.point_level + extra.point_level,
                                point_uv=update.point_uv + extra.point_uv)
        k += 1
    if len(update.point_ids) > total_points:
        keep = total_points
        update = update.replace(point_ids=update.point_ids[:keep], point_xyz=update.point_xyz[:3 * keep],
                                point_keyframe=update.point_keyframe[:keep], point_level=update.point_level[:keep],
                                point_uv=update.point_uv[:2 * keep])
    return update


def run_case(camera, settings, update, images, poses, use_index: bool = True) -> dict:
    replica = MapReplica(camera, settings.tracker.levels, settings.tracker.fast_thresholds)
    tracker = Tracker(camera, replica, settings.tracker)
    replica.apply(update)
    replica.use_index = use_index
    per_step = {k: [] for k in STEPS}
    total, wall, found, searched, err, cand, radius = [], [], [], [], [], [], []
    for i, (img, T_true) in enumerate(zip(images, poses)):
        t0, c0 = time.perf_counter(), time.thread_time()
        res = tracker.track(img)
        dt = (time.thread_time() - c0) * 1e3
        wall.append((time.perf_counter() - t0) * 1e3)
        if i < 3:          # warm-up (template cache, first allocations)
            continue
        total.append(dt)
        for k in STEPS:
            per_step[k].append(res.timings_ms.get(k, 0.0))
        found.append(res.n_found)
        searched.append(res.n_searched)
        radius.append(tracker.last_fine_radius_px)
        cand.append(len(replica.candidates(T_true)))
        if res.T_map_from_cam is not None:
            err.append(float(np.linalg.norm(res.T_map_from_cam[:3, 3] - T_true[:3, 3])))
    med = lambda v: float(np.median(v)) if len(v) else float("nan")  # noqa: E731
    p95 = lambda v: float(np.percentile(v, 95)) if len(v) else float("nan")  # noqa: E731
    return {
        "map_points": replica.n_points, "keyframes": len(replica.keyframes),
        "projected_candidates": int(med(cand)),
        "ms_median": med(total), "ms_p95": p95(total), "wall_ms_median": med(wall[3:]),
        "steps_ms_median": {k: med(v) for k, v in per_step.items()},
        "steps_ms_p95": {k: p95(v) for k, v in per_step.items()},
        "found_median": int(med(found)), "searched_median": int(med(searched)),
        "position_error_cm_median": 100 * med(err), "position_error_cm_max": 100 * max(err) if err else float("nan"),
        "fine_radius_px_median": med(radius), "full_radius_retries": tracker.adaptive_retries,
        "lost_frames": int(sum(1 for f, s in zip(found, searched) if s == 0 or f / max(s, 1) < settings.tracker.quality_lost)),
    }


def local_ba() -> dict:
    try:
        from dronehold.bench import mapper as mapper_bench  # type: ignore[attr-defined]
    except ImportError as exc:
        return {"missing": f"dronehold.bench.mapper not importable ({exc})"}
    fn = getattr(mapper_bench, "local_ba_timings", None)
    if fn is None:
        return {"missing": "dronehold.bench.mapper.local_ba_timings(sizes) does not exist yet"}
    try:
        return {"ms": fn([5, 10, 20])}
    except Exception as exc:  # a benchmark of someone else's code: report, do not crash
        return {"missing": f"local_ba_timings failed: {type(exc).__name__}: {exc}"}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold bench tracker", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    ap.add_argument("--frames", type=int, default=90, help="frames per case (default 90 = 3 s at 30 fps)")
    args = ap.parse_args(argv)
    cv2.setNumThreads(1)
    from dronehold.sim.render import Renderer
    from dronehold.sim.scene import Scene

    settings = config.Settings()
    camera = camera_from_settings_or_file(settings)
    scene = Scene.load(SCENE)
    renderer = Renderer(scene, camera)
    poses = hover_poses(max(args.frames, 5))
    images = [renderer.render(T, noise_seed=i) for i, T in enumerate(poses)]
    cases = {}
    for total in (1000, 5000, 20000):
        update = build_map(renderer, scene, camera, total)
        cases[f"{total // 1000}k"] = run_case(camera, settings, update, images, poses)
        if total == 1000:
            # the fixed full fine radius (before the adaptive one), and the cost/accuracy
            # trade of half the fine-stage points
            cases["1k_fixed_radius"] = run_case(camera, settings.replace(tracker={"adaptive_fine_radius": False}),
                                                update, images, poses)
            cases["1k_fine500"] = run_case(camera, settings.replace(tracker={"fine_points": 500}), update, images, poses)
        if total == 20000:
            cases["20k_no_index"] = run_case(camera, settings, update, images, poses, use_index=False)
    result = {"image": f"{camera.width}x{camera.height}", "frames": len(images), "cases": cases, "local_ba": local_ba()}
    if args.json:
        print(json.dumps(result, indent=2))
        return 0
    print(f"tracker, {result['image']}, {len(images)} hover frames of the room scene, one core")
    print("CPU ms per frame (median, p95, wall-clock median), CPU ms by step (median/p95)")
    print(f"{'map':<13}{'points':>7}{'kfs':>5}{'proj':>6}{'median':>8}{'p95':>7}{'wall':>7}  "
          + "".join(f"{k:>11}" for k in STEPS) + f"{'found/srch':>12}{'err cm':>8}{'radius':>8}")
    for name, c in cases.items():
        print(f"{name:<13}{c['map_points']:>7}{c['keyframes']:>5}{c['projected_candidates']:>6}"
              f"{c['ms_median']:>8.1f}{c['ms_p95']:>7.1f}{c['wall_ms_median']:>7.1f}  "
              + "".join(f"{c['steps_ms_median'][k]:>6.2f}/{c['steps_ms_p95'][k]:<4.1f}" for k in STEPS)
              + f"{c['found_median']:>6}/{c['searched_median']:<5}{c['position_error_cm_median']:>8.2f}"
              f"{c['fine_radius_px_median']:>8.1f}")
    ba = result["local_ba"]
    if "ms" in ba:
        print("local BA ms:", ", ".join(f"{k} kf: {v:.0f}" for k, v in ba["ms"].items()))
    else:
        print("local BA: missing —", ba["missing"])
    return 0

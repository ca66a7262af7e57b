"""`dronehold bench ekf [--json]`: the EKF's figures against ground truth, and its cost.

Runs synthetic flights from `dronehold.bench.ekf_scenario` (truth independent of the
filter) through `EkfStage` and prints:

- position RMSE vs truth: raw visual (at capture time, true scale), the newest
  visual pose used as "now", navdata integration, the filter at now, the
  predicted state at command-effect time vs the current estimate used then;
- a 2 s vision blackout: error at its end, navdata-only drift, time to
  re-converge;
- the metric scale from 30 % off: time to within 5 % after the climb starts,
  final error;
- microseconds per predict step, per navdata update, per visual update, per
  delayed visual pose (its re-propagation), per navdata through the stage.

Figures are measured each run; nothing here asserts on timing.

`--real [DIR]`: instead, the EKF on a real AR.Drone 2 flight with motion capture
(`dronehold.bench.ekf_real`; DIR defaults to ../shared/data/ardrone2_flight beside
the repository).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

# small matrices: BLAS threads only add stalls (set before numpy loads, when it has not)
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

from dronehold.config import Settings  # noqa: E402
from dronehold.bench import ekf_scenario as sc  # noqa: E402
from dronehold.bench.ekf_real import DEFAULT_FLIGHT, print_result as print_real, run as run_real  # noqa: E402
from dronehold.ekf import sensors  # noqa: E402
from dronehold.ekf.delay import DelayedFusion, NavEntry, NoiseModel, VisionEntry  # noqa: E402
from dronehold.ekf.filter import Ekf  # noqa: E402
from dronehold.ekf.model import FlightModel  # noqa: E402


def _accuracy(args) -> dict:
    run = sc.run_stage(sc.generate(sc.Scenario(duration_s=args.duration, seed=args.seed, navdata_hz=args.navdata_hz)))
    fig = sc.figures(run, t_from=min(3.0, args.duration / 3))
    fig["navdata_us_median"] = run.stage.info()["navdata_us"]
    fig["vision_us_median"] = run.stage.info()["vision_us"]
    return fig


def _blackout(args) -> dict:
    """2 s without vision while the drone drifts; "back" = the error is within 2 cm of
    the same flight without the blackout (its own error is mostly scale error far
    from the anchor) for 0.5 s."""
    t0 = max(4.0, args.duration / 2)
    dur = t0 + 5.0
    # the pilot lets go and a steady wind pushes the drone while the camera is blind
    common = dict(duration_s=dur, seed=args.seed + 1, navdata_hz=args.navdata_hz,
                  hover_windows=[(t0 - 0.5, t0 + 2.0)], wind_mean_m_s2=(0.4, -0.3))
    run = sc.run_stage(sc.generate(sc.Scenario(blackouts=[(t0, t0 + 2.0)], **common)))
    twin = sc.run_stage(sc.generate(sc.Scenario(**common)))

    def errors(r):
        t = np.array([x.t for x in r.states])
        return t, np.linalg.norm(np.array([[x.x, x.y, x.z] for x in r.states]) - r.flight.truth.position_at(t), axis=1)

    t, err = errors(run)
    t_twin, err_twin = errors(twin)
    excess = err - np.interp(t, t_twin, err_twin)
    before = float(np.sqrt(np.mean(err[(t > t0 - 3.0) & (t < t0)] ** 2)))
    drift = float(np.linalg.norm(run.flight.truth.position_at(t0 + 2.0) - run.flight.truth.position_at(t0)))
    conv = None
    for i in np.flatnonzero(t >= t0 + 2.0):
        if np.all(excess[(t >= t[i]) & (t < t[i] + 0.5)] < 0.02):
            conv = float(t[i] - (t0 + 2.0))
            break
    return {"drone_drift_m": drift, "error_before_m": before, "error_at_end_m": sc.error_at(run, t0 + 2.0 - 1e-3),
            "error_1s_after_m": sc.error_at(run, t0 + 3.0),
            "error_without_blackout_1s_after_m": sc.error_at(twin, t0 + 3.0),
            "navdata_only_rmse_m": sc.figures(run, t_from=t0, t_to=t0 + 2.0)["navdata_integrated"],
            "converged_after_s": conv}


def _scale(args) -> dict:
    truth = 1.3
    climb_t = 3.0
    s = sc.Scenario(duration_s=max(12.0, args.duration), seed=args.seed + 2, navdata_hz=args.navdata_hz,
                    true_scale=truth, waypoints=[(0, 0, 1.0, 0), (0, 0, 2.0, 0), (0, 0, 1.0, 0), (0, 0, 1.0, 0)],
                    waypoint_period_s=climb_t)
    run = sc.run_stage(sc.generate(s))
    ok = np.array([abs(x.scale / truth - 1.0) <= 0.05 for x in run.states])
    conv = None
    for i in range(len(ok)):
        if ok[i:].all():
            conv = float(run.states[i].t - climb_t)
            break
    est = run.stage.scale_estimator.estimate
    return {"true": truth, "start": 1.0, "final": float(run.states[-1].scale),
            "final_error_pct": 100.0 * abs(run.states[-1].scale / truth - 1.0),
            "converged_after_s": conv, "confidence": float(run.states[-1].scale_confidence),
            "pairs": est.pairs, "outlier_pairs": est.rejected}


def _timing() -> dict:
    def per_call(fn, n):
        t0 = time.perf_counter()
        for i in range(n):
            fn(i)
        return (time.perf_counter() - t0) / n * 1e6

    e = Settings().ekf
    ekf = Ekf(FlightModel.from_settings(e))
    u = (0.1, -0.1, 0.05, 0.2)
    predict = per_call(lambda i: ekf.predict(0.005, u, True), 2000)
    nav = sensors.navdata_measurement(ekf.x, 0.1, 0.1, 1.0, 1.0, 0.0, 1.0, 0.4, 1.0, 2.0, 0.03)
    update_nav = per_call(lambda i: ekf.update(nav), 2000)
    vis = sensors.visual_measurement(ekf.x, np.zeros(3), 0.0, np.eye(3) * 0.03 ** 2, 3.0)
    update_vis = per_call(lambda i: ekf.update(vis), 2000)

    fusion = DelayedFusion(FlightModel.from_settings(e), NoiseModel.from_settings(e), e.predict_dt_s, e.history_s)
    t = 0.0
    for k in range(400):
        t = k * 0.005
        fusion.add_navdata(NavEntry(t, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, True, True))
    replays_before = fusion.counters.replayed_entries
    k0 = 400

    def late_pose(i: int) -> None:
        nonlocal k0
        # 6 new navdata (30 ms at 200 Hz) then one pose captured 125 ms ago
        for _ in range(6):
            fusion.add_navdata(NavEntry(k0 * 0.005, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, True, True))
            k0 += 1
        fusion.add_vision(VisionEntry(k0 * 0.005 - 0.125, np.array([0.0, 0.0, 1.0]), 0.0, np.eye(3) * 0.03 ** 2))

    n = 100
    t0 = time.perf_counter()
    for i in range(n):
        late_pose(i)
    total = (time.perf_counter() - t0) / n * 1e6
    replayed = (fusion.counters.replayed_entries - replays_before) / n
    # subtract the six in-order navdata, measured alone
    k1 = k0

    def six(i: int) -> None:
        nonlocal k1
        for _ in range(6):
            fusion.add_navdata(NavEntry(k1 * 0.005, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, True, True))
            k1 += 1
    in_order = per_call(six, n)
    stage = _stage_navdata_us()
    return {"predict": predict, "update_navdata": update_nav, "update_visual": update_vis,
            "replay_per_visual_pose": max(0.0, total - in_order), "replayed_measurements_per_pose": replayed,
            "stage_navdata_with_publish": stage}


def _stage_navdata_us() -> float:
    """Median µs of EkfStage.handle(Navdata) (fuse + State + PredictedState)."""
    from dronehold.ekf.stage import EkfStage
    from dronehold.messages import Navdata
    stage = EkfStage(Settings())
    samples = []
    for i in range(600):
        msg = Navdata(t=i * 0.005, drone_seq=i + 1, state=1, altitude_m=1.0)
        t0 = time.perf_counter()
        stage.handle(msg)
        samples.append((time.perf_counter() - t0) * 1e6)
    return float(np.median(samples[100:]))


def run(args) -> dict:
    return {"settings": {"duration_s": args.duration, "navdata_hz": args.navdata_hz, "seed": args.seed},
            "accuracy": _accuracy(args), "blackout": _blackout(args), "scale": _scale(args), "timing_us": _timing()}


def _print(r: dict) -> None:
    a, b, s, tm = r["accuracy"], r["blackout"], r["scale"], r["timing_us"]
    print(f"EKF bench ({r['settings']['duration_s']:.0f} s synthetic flight, navdata {r['settings']['navdata_hz']:.0f} Hz, "
          f"vision 30 Hz delayed 100-150 ms)\n")
    print("position RMSE vs truth                         m")
    for k, label in (("raw_visual", "raw visual pose (at capture time)"),
                     ("latest_visual_at_now", "newest visual pose used at now"),
                     ("navdata_integrated", "navdata integrated"),
                     ("filtered", "EKF State at now"),
                     ("current_at_effect", "EKF State used at command-effect time"),
                     ("predicted_at_effect", "EKF PredictedState at command-effect time")):
        print(f"  {label:<44} {a[k]:.4f}")
    conv = "never" if b["converged_after_s"] is None else f"{b['converged_after_s']:.2f} s"
    print(f"\nvision blackout 2 s, drone drifting {b['drone_drift_m']:.2f} m: error before {b['error_before_m']:.3f} m, "
          f"at the end {b['error_at_end_m']:.3f} m (navdata alone {b['navdata_only_rmse_m']:.3f} m RMSE); "
          f"1 s after vision returns {b['error_1s_after_m']:.3f} m (same flight without blackout "
          f"{b['error_without_blackout_1s_after_m']:.3f} m), within 2 cm of it after {conv}")
    sconv = "never" if s["converged_after_s"] is None else f"{s['converged_after_s']:.2f} s after the climb starts"
    print(f"metric scale from {s['start']} (true {s['true']}): within 5 % {sconv}; final {s['final']:.3f} "
          f"({s['final_error_pct']:.1f} % off, confidence {s['confidence']:.2f}, {s['pairs']} pairs, "
          f"{s['outlier_pairs']} outliers)")
    print("\ncost                                            µs")
    for k, label in (("predict", "predict step"), ("update_navdata", "navdata update (6 rows)"),
                     ("update_visual", "visual update (4 rows)"),
                     ("replay_per_visual_pose", "late visual pose incl. re-propagation"),
                     ("stage_navdata_with_publish", "EkfStage navdata -> State + PredictedState")):
        print(f"  {label:<44} {tm[k]:.1f}")
    print(f"  (re-propagated measurements per late pose: {tm['replayed_measurements_per_pose']:.1f})")


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="dronehold bench ekf", description=__doc__.split("\n")[0])
    p.add_argument("--json", action="store_true", help="print the figures as JSON")
    p.add_argument("--duration", type=float, default=20.0, help="length of the accuracy flight, s")
    p.add_argument("--navdata-hz", type=float, default=200.0, choices=(200.0, 100.0, 50.0, 40.0, 25.0, 20.0))
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--real", nargs="?", const=str(DEFAULT_FLIGHT), default=None, metavar="DIR",
                   help="the EKF on a real flight with motion capture (default: %(const)s)")
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    if args.real is not None:
        res = run_real(args.real)
        if args.json:
            print(json.dumps(res, indent=2))
        else:
            print_real(res)
        return 0
    if args.duration < 3.0:
        print("dronehold bench ekf: --duration must be at least 3 s", file=sys.stderr)
        return 2
    r = run(args)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        _print(r)
    return 0

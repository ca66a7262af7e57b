"""`dronehold bench scale`: is the metric scale right, and does GOTO go where it says?

Per shipped scene and profile (calm, wind) and seed, one lockstep flight: the hold
benchmark's take-off, map initialisation and HOLD (`dronehold.bench.hold`), hold
until 32 s after the map's initialisation, then from HOLD three GOTO legs: +1 m
right (x), +1 m forward (y), +0.5 m up (z), each commanded relative to the hold
point the controller had before it.

Measured against the simulator's truth:

  scale_error_pct_10s / _30s   |effective scale / true scale - 1| 10 s and 30 s after the
                               map's initialisation (the mapper's `map_initialised` event),
                               in %. Effective scale = what the EKF multiplies the map by
                               (State.scale: anchor x estimator, metres per map unit). True
                               scale = the Sim(3) (Umeyama) fit of the tracker's camera
                               centres of that map to the true camera centres from init to
                               the first GOTO (init move, fly-back, manoeuvre: >= 0.4 m of
                               true path), else over the whole flight with the GOTO legs
  confidence_10s               State.scale_confidence 10 s after init: the estimator's own
                               probability that its error is within 3 %
  goto_error_m                 the worst leg of the flight: |true displacement - commanded
                               displacement| (3-D), each end position the mean of the truth
                               over 2 s once settled (4 s after the controller reported the
                               waypoint reached, or at the leg's timeout)
  calibration                  over every second from 5 s after init to the first GOTO:
                               hit_rate_3pct (fraction with |error| <= 3 %) beside
                               mean_confidence (what the estimator claimed: calibrated when
                               they agree), and z_rms = RMS of error / sigma (1 = honest)

Figures per scene-profile are medians over the seeds, "worst" the largest over all
flights. Run: `dronehold bench scale [--seeds 1-5] [--manoeuvre on|off] [--json]`.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
from pathlib import Path
from typing import Any

from dronehold import config
from dronehold.bench import hold
from dronehold.errors import DroneholdError
from dronehold.messages import State

PROFILES = ("calm", "wind")
HOLD_AFTER_INIT_S = 32.0          # hold this long after the map's initialisation before the GOTO legs
LEGS = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 0.5))   # right, forward, up (world frame, m)
LEG_TIMEOUT_S = 12.0
SETTLE_S = 4.0                    # after "reached", before the truth is averaged
AVERAGE_S = 2.0
SAMPLE_S = 0.1
MIN_FIT_PATH_M = 0.4              # a Sim(3) scale fit needs this much true camera path
KEYS = ("scale_error_pct_10s", "scale_error_pct_30s", "confidence_10s", "goto_error_m")


class _ScaleLog:
    """Subscriber: the effective scale, its sigma and confidence of every State."""

    def __init__(self) -> None:
        self.rows: list[tuple[float, float, float, float]] = []   # t, scale, sigma, confidence

    def __call__(self, msg: Any) -> None:
        if type(msg) is State:
            self.rows.append((msg.t, msg.scale, msg.scale_sigma, msg.scale_confidence))

    def at(self, t: float) -> tuple[float, float, float, float] | None:
        """The newest row at or before t."""
        best = None
        for row in self.rows:
            if row[0] > t:
                break
            best = row
        return best


def _mean_truth(rt, seconds: float) -> tuple[float, float, float]:
    """Run `seconds` more and average the true position over them."""
    acc, n = [0.0, 0.0, 0.0], 0
    t_end = rt.now + seconds
    while rt.now < t_end - 1e-9:
        rt.run_until(min(t_end, rt.now + 0.02))
        p = rt.truth().position_m
        for i in range(3):
            acc[i] += float(p[i])
        n += 1
    return acc[0] / n, acc[1] / n, acc[2] / n


def _goto_legs(f: hold.HeldFlight) -> list[float]:
    """The three legs from HOLD; the error of each against the truth (m)."""
    rt = f.rt
    ctl = rt.stage("controller").core
    errors = []
    start = _mean_truth(rt, AVERAGE_S)
    for dx, dy, dz in LEGS:
        goal = ctl.mode.target()
        if goal is None:
            raise DroneholdError(f"bench scale: the controller is in {ctl.mode.name}, not holding a target")
        reply = rt.request("goto", x=goal.x + dx, y=goal.y + dy, z=goal.z + dz, yaw_deg=goal.yaw_deg)
        if not reply.ok:
            raise DroneholdError(f"bench scale: GOTO refused: {reply.error}")
        t0 = rt.now
        hold._run_until(rt, t0 + LEG_TIMEOUT_S, lambda: ctl.mode.name == "HOLD")
        hold._run_until(rt, min(rt.now + SETTLE_S, t0 + LEG_TIMEOUT_S + SETTLE_S))
        end = _mean_truth(rt, AVERAGE_S)
        moved = (end[0] - start[0], end[1] - start[1], end[2] - start[2])
        errors.append(math.dist(moved, (dx, dy, dz)))
        start = end
    return errors


def true_scale(trace: hold.Trace, t_from: float, t_to: float) -> float | None:
    """Metres per map unit of the flight's last map between t_from and t_to: the
    Sim(3) fit of its camera centres to the true ones (None: too little motion)."""
    from dronehold.mapper.align import path_length, umeyama_sim3

    t, est, true = hold.vision_pairs(trace)
    sel = (t >= t_from) & (t <= t_to)
    if int(sel.sum()) < 10 or path_length(true[sel]) < MIN_FIT_PATH_M:
        return None
    return float(umeyama_sim3(est[sel], true[sel])[0])


def fly(settings: config.Settings, scene_file: Path, profile: str, seed: int) -> dict[str, Any]:
    log = _ScaleLog()
    f = hold.take_off_and_hold(settings, scene_file, hold.PROFILES[profile], "dronehold", seed,
                               extra_subscriber=log)
    if f.t_map_init is None:
        raise DroneholdError(f"bench scale: no map in {scene_file.stem} {profile} seed {seed}")
    t_init = f.t_map_init
    hold._run_until(f.rt, max(f.rt.now, t_init + HOLD_AFTER_INIT_S))
    t_goto = f.rt.now
    legs = _goto_legs(f)
    t_end = f.rt.now
    f.rt.close()
    # the truth of the hold phase (init move, fly-back, manoeuvre, bobbing) when it has
    # motion enough to fit a scale, else with the GOTO legs (2.5 m of path)
    truth = true_scale(f.trace, t_init, t_goto) or true_scale(f.trace, t_init, t_end)
    truth_legs = true_scale(f.trace, t_goto, t_end)
    if truth is None:
        raise DroneholdError(f"bench scale: too few visual poses to fit the true scale ({scene_file.stem} {profile} seed {seed})")

    def error_pct(row) -> float:
        return 100.0 * abs(row[1] / truth - 1.0)

    r10, r30 = log.at(t_init + 10.0), log.at(t_init + 30.0)
    calib = [log.at(t) for t in _frange(t_init + 5.0, t_goto, 1.0)]
    calib = [r for r in calib if r is not None]
    return {
        "scale_error_pct_10s": error_pct(r10) if r10 else None,
        "scale_error_pct_30s": error_pct(r30) if r30 else None,
        "confidence_10s": r10[3] if r10 else None,
        "goto_error_m": max(legs),
        "goto_legs_m": legs,
        "true_scale": truth,
        "true_scale_goto_legs": truth_legs,
        "scale_10s": r10[1] if r10 else None,
        "sigma_10s": r10[2] if r10 else None,
        "events": f.watch.events[-30:],
        "calibration": {
            "hit_rate_3pct": sum(1 for r in calib if error_pct(r) <= 3.0) / len(calib) if calib else None,
            "mean_confidence": statistics.fmean(r[3] for r in calib) if calib else None,
            "z_rms": math.sqrt(statistics.fmean(((r[1] - truth) / max(r[2], 1e-9)) ** 2 for r in calib)) if calib else None,
        },
    }


def _frange(a: float, b: float, step: float):
    t = a
    while t <= b + 1e-9:
        yield t
        t += step


def parse_seeds(text: str) -> list[int]:
    """'1-5' or '1,3,4' -> [1, ...]."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                a, b = part.split("-", 1)
                seeds.extend(range(int(a), int(b) + 1))
            elif part.strip():
                seeds.append(int(part))
    except ValueError:
        raise DroneholdError(f"bench scale: --seeds must look like 1-5 or 1,3,4, got {text!r}") from None
    if not seeds:
        raise DroneholdError("bench scale: --seeds names no seed")
    return seeds


def summarise(per_scene: dict[str, list[dict[str, Any]]]) -> dict[str, Any]:
    """Medians over seeds per scene, and the worst single flight per key."""
    scenes: dict[str, Any] = {}
    worst: dict[str, Any] = {}
    for name, runs in per_scene.items():
        scenes[name] = {}
        for k in KEYS:
            vals = [r[k] for r in runs if r[k] is not None]
            scenes[name][k] = statistics.median(vals) if vals else None
            if vals:
                # the worst confidence is the lowest; the worst error the largest
                w = min(vals) if k == "confidence_10s" else max(vals)
                worst[k] = w if k not in worst else (min(worst[k], w) if k == "confidence_10s" else max(worst[k], w))
        cal = [r["calibration"] for r in runs]
        scenes[name]["calibration"] = {k: statistics.median([c[k] for c in cal if c[k] is not None])
                                       for k in ("hit_rate_3pct", "mean_confidence", "z_rms")
                                       if any(c[k] is not None for c in cal)}
        scenes[name]["seeds"] = runs
    return {"scenes": scenes, "worst": worst}


def format_table(result: dict[str, Any]) -> str:
    lines = [f"{'scene-profile':<18}{'err 10s %':>10}{'err 30s %':>10}{'conf 10s':>9}{'goto m':>8}"
             f"{'hit 3%':>8}{'conf':>6}{'z rms':>7}"]

    def cell(v, fmt):
        return "-" if v is None else format(v, fmt)

    for name, s in result["scenes"].items():
        c = s["calibration"]
        lines.append(f"{name:<18}{cell(s['scale_error_pct_10s'], '10.2f')}{cell(s['scale_error_pct_30s'], '10.2f')}"
                     f"{cell(s['confidence_10s'], '9.2f')}{cell(s['goto_error_m'], '8.3f')}"
                     f"{cell(c.get('hit_rate_3pct'), '8.2f')}{cell(c.get('mean_confidence'), '6.2f')}{cell(c.get('z_rms'), '7.2f')}")
    w = result["worst"]
    lines.append(f"{'worst':<18}{cell(w.get('scale_error_pct_10s'), '10.2f')}{cell(w.get('scale_error_pct_30s'), '10.2f')}"
                 f"{cell(w.get('confidence_10s'), '9.2f')}{cell(w.get('goto_error_m'), '8.3f')}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold bench scale", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", default="1-5", help="seeds, e.g. 1-5 or 1,3 (default 1-5)")
    ap.add_argument("--scenes", default="", help="comma-separated scene names (default: every shipped scene)")
    ap.add_argument("--profiles", default=",".join(PROFILES), help="comma-separated subset of " + ",".join(PROFILES))
    ap.add_argument("--config", default=None, help="settings file (default etc/dronehold.toml)")
    ap.add_argument("--manoeuvre", choices=("config", "on", "off"), default="config",
                    help="the scale manoeuvre at the first HOLD ([mapper] scale_manoeuvre; default: as configured)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    try:
        settings = config.load(args.config) if args.config else config.load(config.DEFAULT_CONFIG)
        if args.manoeuvre != "config":
            settings = settings.replace(mapper={"scale_manoeuvre": args.manoeuvre == "on"})
        seeds = parse_seeds(args.seeds)
        profiles = [p for p in args.profiles.split(",") if p]
        for p in profiles:
            if p not in PROFILES:
                raise DroneholdError(f"bench scale: unknown profile {p!r} (one of {', '.join(PROFILES)})")
        scene_files = sorted(config.SCENES_DIR.glob("*.toml"))
        if args.scenes:
            wanted = [s for s in args.scenes.split(",") if s]
            missing = [s for s in wanted if not (config.SCENES_DIR / f"{s}.toml").is_file()]
            if missing:
                raise DroneholdError(f"bench scale: no shipped scene {missing[0]!r} "
                                     f"(one of {', '.join(p.stem for p in scene_files)})")
            scene_files = [config.SCENES_DIR / f"{s}.toml" for s in wanted]
        per_scene: dict[str, list[dict[str, Any]]] = {}
        wall0 = time.perf_counter()
        for scene_file in scene_files:
            for prof in profiles:
                runs = []
                for seed in seeds:
                    r = fly(settings, scene_file, prof, seed)
                    r["seed"] = seed
                    runs.append(r)
                    if not args.json:
                        print(f"{scene_file.stem}-{prof} seed {seed}: scale error {_pct(r['scale_error_pct_10s'])} at 10 s, "
                              f"{_pct(r['scale_error_pct_30s'])} at 30 s (true {r['true_scale']:.3f} m/unit), "
                              f"confidence {r['confidence_10s']}, GOTO legs "
                              + ", ".join(f"{e * 100:.1f}" for e in r["goto_legs_m"]) + " cm", file=sys.stderr)
                per_scene[f"{scene_file.stem}-{prof}"] = runs
    except DroneholdError as exc:
        print(f"dronehold bench scale: {exc}", file=sys.stderr)
        return 1
    result = summarise(per_scene)
    result["wall_s"] = time.perf_counter() - wall0
    print(json.dumps(result, indent=2) if args.json else format_table(result))
    return 0


def _pct(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f} %"

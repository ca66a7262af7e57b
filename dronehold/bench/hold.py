"""`dronehold bench hold`: the experiment of the reference thesis (Škoda 2014, chapter 7) in lockstep, against
the simulator's ground truth, with two baselines flown from the same start.

One flight: take off, initialise the map the thesis's way (first keyframe, fly
~10 cm to the right with GOTO, second keyframe; the tracker's auto-init may take
it first; up to 3 such steps while there is no map), fly back to add keyframes,
hover, press HOLD (X), hold, push the
drone (`SimDrone.push`, 0.2 m to the right by default), keep holding. Measured
on the simulator's truth, relative to where the drone was when HOLD was pressed
(the thesis's plumb bob):

  dev_20s_m          horizontal deviation 20 s after the push (the thesis's figure)
  rms_hold_m/max_hold_m   while holding before the push (wind/occlusion included)
  peak_push_m        largest excursion after the push
  return_s           push -> back within 5 cm
  overshoot_m        how far past the hold point it swung back (against the push)
  occlusion_max_m    largest deviation from 2 s of camera occlusion until 3 s after it
  vision_lost_s      time the filter had no vision while holding
  vision_ate_m, vision_path_m, vision_ate_pct, vision_scale, vision_frames
                     the tracker's trajectory against the truth: every VisualPose that
                     is not "lost", of the last map (map_id), from that map's
                     initialisation to the end of the flight (init GOTO, fly back,
                     hover, hold, push, hold: the whole hover-and-push), its camera
                     centre paired by PaVE frame number with the true camera centre
                     of that frame's capture (`SimDrone.frame_truth`), Sim(3)-aligned
                     (Umeyama); ATE = RMS residual (m), path = length of the true
                     camera path over the same frames, scale = metres per map unit
  vision_lost_frames frames the tracker reported "lost" while holding
  cpu_s_per_sim_s, compute_ms_per_frame (per stage): lockstep latencies are
                     zero by construction, so the compute time is what is reported

Variants (same scene, seed, start and disturbances):
  dronehold  the configuration given (PID on the delay-compensated PredictedState)
  seed       the thesis's configuration: pid = [0.5 0 0.5] on x/y, acting on the
             latest State (no delay compensation, no disturbance observer)
  firmware   no HOLD at all: hover commands (PCMD flag 0), the drone's own
             optical-flow hover, which drifts (flown without the camera
             pipeline, which it does not use; vision figures do not apply)

Over seeds (`--seeds 1-5`): every seed is flown (each prints its table) and per scene x
profile the median and the worst of each figure follow, median [worst]; in --json one
object per scene x profile with "seeds" (the per-seed results), "seed_list", and
"median" / "worst" ({variant: {figure: value}}, the same keys as a per-seed variant).
A return that never happened counts as the worst possible (None in the JSON).

Profiles: calm (the scene's own air), wind (steady 0.4 m/s + gusts), occlusion
(camera covered for 2 s while holding). A scene file's own [[disturbance]]
timeline is replaced by the benchmark's.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dronehold import config
from dronehold.progress import Progress
from dronehold.errors import DroneholdError
from dronehold.messages import Command, PredictedState, State, VisualPose

VARIANTS = ("dronehold", "seed", "firmware")
RETURN_BAND_M = 0.05
SAMPLE_S = 0.02
PRE_PUSH_HOLD_S = 10.0          # hold this long before the push
OCCLUSION_AT_S = 4.0            # occlusion profile: covered from hold + 4 s ...
OCCLUSION_S = 2.0               # ... for 2 s
TAKEOFF_TIMEOUT_S = 10.0
INIT_STEP_M = 0.10              # the thesis's initial translation, to the right
INIT_STEPS = 3                  # ... repeated while there is no map (a far scene needs more than 10 cm)
INIT_ATTEMPTS = 3
NAVDATA_STAGES = ("dronehold.ekf.stage:EkfStage", "dronehold.controller.stage:ControllerStage",
                  "dronehold.api.stage:ApiStage")


@dataclass(frozen=True)
class Profile:
    name: str
    wind_mean_m_s: tuple[float, float] | None = None
    gust_sigma_m_s: float = 0.0
    occlusion: bool = False


PROFILES = {
    "calm": Profile("calm"),
    "wind": Profile("wind", wind_mean_m_s=(0.4, 0.15), gust_sigma_m_s=0.25),
    "occlusion": Profile("occlusion", occlusion=True),
}


@dataclass
class Trace:
    """What one flight leaves behind for the figures and the plot."""
    variant: str
    t: list[float] = field(default_factory=list)
    xy: list[tuple[float, float]] = field(default_factory=list)
    vision_lost: list[bool] = field(default_factory=list)
    est_err: list[float] = field(default_factory=list)    # |estimated xy - hold target xy| (what the controller sees)
    t_hold: float = 0.0
    t_push: float = 0.0
    ref_xy: tuple[float, float] = (0.0, 0.0)
    events: list[str] = field(default_factory=list)
    map_points: int = 0
    n_found: int = 0
    cpu_s: float = 0.0
    sim_s: float = 0.0
    compute: dict = field(default_factory=dict)
    init_ok: bool = False
    # vision vs truth: one row per VisualPose (t, frame_number, map_id, quality, keyframes) with its
    # T_map_from_cam (None when lost), and the true T_world_from_cam of every captured frame
    poses: list[tuple[float, int, int, str, int]] = field(default_factory=list)
    pose_T: list[Any] = field(default_factory=list)
    frame_truth: dict[int, Any] = field(default_factory=dict)


def variant_settings(settings: config.Settings, variant: str) -> config.Settings:
    if variant == "seed":
        return settings.replace(control={"pid": (0.5, 0.0, 0.5), "steer_on": "state", "disturbance_observer": False})
    if variant in ("dronehold", "firmware"):
        return settings
    raise DroneholdError(f"bench hold: unknown variant {variant!r} (one of {', '.join(VARIANTS)})")


def build_scene(scene_file: Path, profile: Profile):
    from dronehold.sim.scene import Scene, Wind

    scene = Scene.load(scene_file)
    scene.disturbances = []          # the benchmark owns the timeline
    if profile.wind_mean_m_s is not None:
        scene.wind = Wind(mean_m_s=profile.wind_mean_m_s, gust_sigma_m_s=profile.gust_sigma_m_s,
                          gust_tau_s=scene.wind.gust_tau_s)
    return scene


class _Watch:
    """Subscriber that keeps the newest predicted state, visual pose and events."""

    def __init__(self) -> None:
        self.predicted: PredictedState | None = None
        self.state: State | None = None
        self.target: list[float] = []
        self.pose: VisualPose | None = None
        self.events: list[str] = []
        self.commands = 0
        self.map_init_t: float | None = None    # the newest map's initialisation (the mapper's event)

    def __call__(self, msg: Any) -> None:
        if isinstance(msg, PredictedState):
            self.predicted = msg
        elif isinstance(msg, State):
            self.state = msg
        elif isinstance(msg, VisualPose):
            self.pose = msg
        elif isinstance(msg, Command):
            self.commands += 1
            self.target = msg.target
        elif msg.TYPE == "event" and msg.kind != "gains":
            if msg.name == "map_initialised":
                self.map_init_t = msg.t
            self.events.append(f"{msg.t:7.2f} {msg.source}:{msg.kind}:{msg.name}{'' if msg.active else ' off'} {msg.text}")


def _run_until(rt, t: float, cond=None, step_s: float = 0.1) -> bool:
    """Run to time t, or stop early once cond() holds (checked every step_s)."""
    while rt.now < t - 1e-9:
        rt.run_until(min(t, rt.now + step_s))
        if cond is not None and cond():
            return True
    return cond() if cond is not None else True


def _goto(rt, watch: _Watch, x: float, y: float, z: float, yaw_deg: float, tolerance_m: float = 0.02,
          timeout_s: float = 5.0) -> bool:
    """GOTO and wait until the estimate is within tolerance_m (tighter than the
    controller's goto_tolerance_m: the thesis's 10 cm step needs to be a real 10 cm)."""
    rt.request("goto", x=x, y=y, z=z, yaw_deg=yaw_deg)

    def there() -> bool:
        p = watch.predicted
        return p is not None and math.hypot(p.x - x, p.y - y) < tolerance_m and abs(p.vx) + abs(p.vy) < 0.05

    return _run_until(rt, rt.now + timeout_s, there)


@dataclass
class HeldFlight:
    """A lockstep flight brought up to HOLD by `take_off_and_hold`: what the
    experiments that go on from there (this one, `dronehold bench scale`) fly with."""
    rt: Any
    drone: Any
    watch: _Watch
    trace: Trace
    cpu0: float
    t_map_init: float | None = None    # when vision first became good (the map's initialisation)


def take_off_and_hold(settings: config.Settings, scene_file: Path, profile: Profile, variant: str, seed: int,
                      stages=None, extra_subscriber=None) -> HeldFlight:
    """Take off, initialise the map the seed's way, fly back, hover, press HOLD (X)."""
    from dronehold.runtime.lockstep import Lockstep
    from dronehold.sim.core import SimDrone

    vs = variant_settings(settings, variant)
    # the firmware's hover uses no camera: that flight runs without video, tracker
    # and mapper (the physics, wind and pushes draw from their own seeded streams,
    # so they are the same as in the other flights)
    camera = variant != "firmware"
    drone = SimDrone(build_scene(scene_file, profile), vs, seed, video=camera)
    if stages is None and not camera:
        stages = NAVDATA_STAGES
    rt = Lockstep(vs, drone, stages)
    watch = _Watch()
    rt.subscribe(watch)
    if extra_subscriber is not None:
        rt.subscribe(extra_subscriber)
    ctl = rt.stage("controller").core
    trace = Trace(variant)
    if camera:
        rt.subscribe(lambda msg: _note_pose(trace, drone, msg))
    cpu0 = time.process_time()

    def vision_ok() -> bool:
        return watch.predicted is not None and watch.predicted.vision == "good"

    # take off and settle
    rt.run_until(0.5)
    rt.request("takeoff")
    if not _run_until(rt, rt.now + TAKEOFF_TIMEOUT_S, lambda: ctl.flying):
        raise DroneholdError(f"bench hold ({variant}): the drone did not take off within {TAKEOFF_TIMEOUT_S} s")
    _run_until(rt, rt.now + 2.0)
    # the thesis's map initialisation: keyframe, ~10 cm sideways, keyframe. The tracker
    # holds a requested second keyframe until the view has parallax enough for the
    # mapper; while there is no map, another 10 cm step (a far scene needs more, and
    # before the map the estimate drifts with the wind). Retried from where the drone
    # is, alternating right and left, if the mapper refuses.
    flown_m = 0.0
    for attempt in range(INIT_ATTEMPTS if camera else 1):
        p = watch.predicted
        if p is None:
            raise DroneholdError(f"bench hold ({variant}): no state estimate after take-off")
        rt.request("init_map")
        step_m = INIT_STEP_M if attempt % 2 == 0 else -INIT_STEP_M
        flown_m = 0.0
        for _ in range(INIT_STEPS):
            p = watch.predicted
            _goto(rt, watch, p.x + step_m, p.y, p.z, p.yaw_deg)
            flown_m += step_m
            if not camera:
                break
            if not vision_ok():
                rt.request("keyframe")
            if _run_until(rt, rt.now + 1.5, vision_ok):
                break
        if not camera:
            break
        trace.init_ok = _run_until(rt, rt.now + 4.0, vision_ok)
        if trace.init_ok:
            break
    # fly back over the start to add keyframes, then hover without HOLD
    p = watch.predicted
    _goto(rt, watch, p.x - flown_m, p.y, p.z, p.yaw_deg)
    rt.request("hold", on=False)
    _run_until(rt, rt.now + 2.0)

    # X: hold here (the firmware baseline just keeps hovering)
    trace.t_hold = rt.now
    tr = rt.truth()
    trace.ref_xy = (float(tr.position_m[0]), float(tr.position_m[1]))
    if variant != "firmware":
        reply = rt.request("hold", on=True)
        if not reply.ok:
            raise DroneholdError(f"bench hold ({variant}): HOLD refused: {reply.error}")
    elif watch.state is not None:
        watch.target = [watch.state.x, watch.state.y]   # firmware: where the estimate was at "X"
    return HeldFlight(rt, drone, watch, trace, cpu0, watch.map_init_t)


def fly(settings: config.Settings, scene_file: Path, profile: Profile, variant: str, seed: int,
        push_m: float, push_dir_deg: float, duration_s: float, stages=None,
        pre_push_s: float = PRE_PUSH_HOLD_S) -> Trace:
    """One flight of the experiment for one variant."""
    f = take_off_and_hold(settings, scene_file, profile, variant, seed, stages)
    rt, drone, watch, trace = f.rt, f.drone, f.watch, f.trace
    hold_target = list(watch.target) if variant == "firmware" else []
    if profile.occlusion:
        drone.occlude(trace.t_hold + OCCLUSION_AT_S, trace.t_hold + OCCLUSION_AT_S + OCCLUSION_S)
    trace.t_push = trace.t_hold + pre_push_s
    pushed = False
    t_end = trace.t_push + duration_s
    while rt.now < t_end - 1e-9:
        if not pushed and rt.now >= trace.t_push - 1e-9:
            drone.push(push_m, push_dir_deg, rt.now)
            pushed = True
        rt.run_until(min(t_end, rt.now + SAMPLE_S))
        tr = rt.truth()
        trace.t.append(rt.now)
        trace.xy.append((float(tr.position_m[0]), float(tr.position_m[1])))
        trace.vision_lost.append(watch.predicted is None or watch.predicted.vision == "lost")
        st, tg = watch.state, (watch.target or hold_target)
        trace.est_err.append(math.hypot(st.x - tg[0], st.y - tg[1]) if st is not None and tg else float("nan"))
    trace.cpu_s = time.process_time() - f.cpu0
    trace.sim_s = rt.now
    trace.compute = rt.compute_stats()
    trace.events = watch.events
    if watch.pose is not None:
        trace.map_points, trace.n_found = watch.pose.map_points, watch.pose.n_found
    rt.close()
    return trace


def _note_pose(trace: Trace, drone, msg: Any) -> None:
    """Keep each VisualPose and copy the simulator's per-frame truth before it is trimmed
    (a pose arrives ~0.1-0.2 s after its capture, the simulator keeps ~20 s)."""
    if not isinstance(msg, VisualPose):
        return
    import numpy as np

    for n, T in drone.frame_truth.items():
        if n not in trace.frame_truth:
            trace.frame_truth[n] = T
    ok = msg.quality != "lost" and len(msg.T_map_from_cam) == 16
    trace.poses.append((msg.t, msg.frame_number, msg.map_id, msg.quality, msg.keyframes))
    trace.pose_T.append(np.array(msg.T_map_from_cam, float).reshape(4, 4) if ok else None)


def vision_pairs(trace: Trace, frame_offset: int = 0):
    """(t, estimated camera centres in map units, true camera centres in m) of the scored
    frames: not lost, the last map, truth known. frame_offset pairs a pose with the truth of
    frame n + offset (0 is right; tests use others to show the pairing matters)."""
    import numpy as np

    scored = [(row, T) for row, T in zip(trace.poses, trace.pose_T) if T is not None]
    if not scored:
        return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    last_map = scored[-1][0][2]
    rows = [(row[0], T[:3, 3], trace.frame_truth[row[1] + frame_offset][:3, 3]) for row, T in scored
            if row[2] == last_map and row[1] + frame_offset in trace.frame_truth]
    if not rows:
        return np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3))
    return (np.array([r[0] for r in rows]), np.array([r[1] for r in rows]), np.array([r[2] for r in rows]))


def vision_figures(trace: Trace, frame_offset: int = 0) -> dict[str, Any]:
    """ATE of the tracker's camera path after Sim(3) alignment to the truth (see the module doc)."""
    import numpy as np
    from dronehold.mapper.align import path_length, umeyama_sim3

    out: dict[str, Any] = {"vision_ate_m": None, "vision_path_m": None, "vision_ate_pct": None,
                           "vision_scale": None, "vision_frames": 0}
    if not trace.poses:                # the firmware baseline flies without the camera pipeline
        out["vision_lost_frames"] = None
        return out
    out["vision_lost_frames"] = sum(1 for row in trace.poses if row[0] >= trace.t_hold and row[3] == "lost")
    _, est, true = vision_pairs(trace, frame_offset)
    out["vision_frames"] = len(est)
    if len(est) < 3 or float(np.ptp(est, axis=0).max()) < 1e-9:
        return out
    s, R, t = umeyama_sim3(est, true)
    err = np.linalg.norm(s * est @ R.T + t - true, axis=1)
    ate = float(np.sqrt(np.mean(err ** 2)))
    path = path_length(true)
    out.update(vision_ate_m=ate, vision_path_m=path, vision_ate_pct=100.0 * ate / path if path > 0 else None,
               vision_scale=s)
    return out


def figures(trace: Trace, push_dir_deg: float) -> dict[str, Any]:
    """The experiment's figures from one trace (metres, seconds)."""
    rx, ry = trace.ref_xy
    dev = [math.hypot(x - rx, y - ry) for x, y in trace.xy]
    t = trace.t
    pre = [d for ti, d in zip(t, dev) if trace.t_hold + 1.0 <= ti < trace.t_push]
    occ = [d for ti, d in zip(t, dev) if trace.t_hold + OCCLUSION_AT_S <= ti < trace.t_hold + OCCLUSION_AT_S + OCCLUSION_S + 3.0]
    post = [(ti, d, xy) for ti, d, xy in zip(t, dev, trace.xy) if ti >= trace.t_push]
    out: dict[str, Any] = {}
    at20 = [d for ti, d, _ in post if ti >= trace.t_push + 20.0 - 1e-9]
    out["dev_20s_m"] = at20[0] if at20 else None
    out["rms_hold_m"] = math.sqrt(sum(d * d for d in pre) / len(pre)) if pre else None
    out["max_hold_m"] = max(pre) if pre else None
    out["peak_push_m"] = max(d for _, d, _ in post) if post else None
    # return: the first time after the peak that the drone is back within the band
    ret = None
    if post:
        i_peak = max(range(len(post)), key=lambda i: post[i][1])
        for ti, d, _ in post[i_peak:]:
            if d <= RETURN_BAND_M:
                ret = ti - trace.t_push
                break
    out["return_s"] = ret
    # overshoot: displacement past the hold point against the push direction
    ux, uy = math.sin(math.radians(push_dir_deg)), math.cos(math.radians(push_dir_deg))
    along = [(x - rx) * ux + (y - ry) * uy for _, _, (x, y) in post]
    out["overshoot_m"] = max(0.0, -min(along)) if along and ret is not None else None   # only for a return
    out["occlusion_max_m"] = max(occ) if occ else None
    # the same two figures as the controller sees them (EKF estimate vs its target):
    # the gap to the truth figures is estimation error (map drift, scale), not control
    est_pre = [e for ti, e in zip(t, trace.est_err) if trace.t_hold + 1.0 <= ti < trace.t_push and e == e]
    est_20 = [e for ti, e in zip(t, trace.est_err) if ti >= trace.t_push + 20.0 - 1e-9 and e == e]
    out["est_rms_hold_m"] = math.sqrt(sum(e * e for e in est_pre) / len(est_pre)) if est_pre else None
    out["est_dev_20s_m"] = est_20[0] if est_20 else None
    # relative to where it actually held before the push (mean of the last 2 s): the
    # push response alone, without the offset the map refinement put into the hold point
    last2 = [xy for ti, xy in zip(t, trace.xy) if trace.t_push - 2.0 <= ti < trace.t_push]
    if last2 and at20:
        mx, my = sum(x for x, _ in last2) / len(last2), sum(y for _, y in last2) / len(last2)
        x20, y20 = next(xy for ti, xy in zip(t, trace.xy) if ti >= trace.t_push + 20.0 - 1e-9)
        out["dev_20s_vs_prepush_m"] = math.hypot(x20 - mx, y20 - my)
    else:
        out["dev_20s_vs_prepush_m"] = None
    hold_mask = [ti >= trace.t_hold for ti in t]
    out["vision_lost_s"] = SAMPLE_S * sum(1 for m, lost in zip(hold_mask, trace.vision_lost) if m and lost)
    out["cpu_s_per_sim_s"] = trace.cpu_s / trace.sim_s if trace.sim_s else None
    out["compute_ms_per_frame"] = {k: round(v["ms_per_frame"], 3) for k, v in trace.compute.items()}
    out["compute_cpu_ms_per_frame"] = {k: round(v["cpu_ms_per_frame"], 3) for k, v in trace.compute.items()}
    out["map_points"] = trace.map_points
    out["n_found"] = trace.n_found
    out["init_ok"] = trace.init_ok
    out.update(vision_figures(trace))
    return out


def run_experiment(settings: config.Settings, scene_file: Path, profile: str = "calm", *, push_m: float = 0.2,
                   push_dir_deg: float = 90.0, duration_s: float = 25.0, seed: int = 1,
                   variants: tuple[str, ...] = VARIANTS, stages=None,
                   pre_push_s: float = PRE_PUSH_HOLD_S) -> tuple[dict, list[Trace]]:
    if profile not in PROFILES:
        raise DroneholdError(f"bench hold: unknown profile {profile!r} (one of {', '.join(PROFILES)})")
    if not scene_file.is_file():
        raise DroneholdError(f"bench hold: no scene file {scene_file}")
    if not 0.0 < push_m <= 2.0:
        raise DroneholdError(f"bench hold: --push must be in (0, 2] m, got {push_m}")
    if duration_s < 20.5:
        raise DroneholdError(f"bench hold: --duration must be at least 20.5 s (the figure is taken 20 s after the push), got {duration_s}")
    if profile == "occlusion" and pre_push_s < OCCLUSION_AT_S + OCCLUSION_S + 3.0:
        raise DroneholdError(f"bench hold: the occlusion profile needs >= {OCCLUSION_AT_S + OCCLUSION_S + 3.0} s before the push")
    traces = [fly(settings, scene_file, PROFILES[profile], v, seed, push_m, push_dir_deg, duration_s, stages, pre_push_s)
              for v in variants]
    result = {"scene": scene_file.stem, "scene_file": str(scene_file), "profile": profile, "seed": seed,
              "push_m": push_m, "push_direction_deg": push_dir_deg, "duration_s": duration_s,
              "variants": {tr.variant: figures(tr, push_dir_deg) for tr in traces},
              "events": {tr.variant: tr.events[-40:] for tr in traces}}
    return result, traces


# ------------------------------------------------------------------- over seeds

# Figures summarised over seeds (larger is worse for each). return_s None means "never
# back": that is the worst a seed can do, so it counts as +inf; for the others None means
# "does not apply" (no occlusion, no vision in the firmware flight) and is left out.
SEED_FIGURES = ("dev_20s_m", "rms_hold_m", "max_hold_m", "peak_push_m", "return_s", "overshoot_m",
                "occlusion_max_m", "vision_lost_s", "dev_20s_vs_prepush_m", "est_rms_hold_m", "est_dev_20s_m",
                "vision_ate_m", "vision_ate_pct", "vision_lost_frames")
NEVER_IS_WORST = ("return_s",)


def parse_seeds(text: str) -> list[int]:
    """'1-5' or '1,3,7' (or a mix, '1-3,9') -> the seeds in order, no repeats."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            part = part.strip()
            if not part:
                continue
            lo, _, hi = part.partition("-")
            a, b = int(lo), int(hi) if hi else int(lo)
            if b < a:
                raise ValueError
            seeds += [s for s in range(a, b + 1) if s not in seeds]
    except ValueError:
        raise DroneholdError(f"bench hold: --seeds takes '1-5' or '1,3,7', got {text!r}") from None
    if not seeds:
        raise DroneholdError(f"bench hold: --seeds names no seed: {text!r}")
    return seeds


def _median(values: list[float]) -> float:
    v = sorted(values)
    n = len(v)
    return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])


def summarise_seeds(per_seed: list[dict]) -> dict:
    """One scene x profile over seeds: the per-seed results under "seeds", and per variant the
    median and the worst (largest) of each of SEED_FIGURES under "median" / "worst"."""
    first = per_seed[0]
    out = {k: first[k] for k in ("scene", "scene_file", "profile", "push_m", "push_direction_deg", "duration_s")}
    out["seed_list"] = [r["seed"] for r in per_seed]
    out["median"], out["worst"] = {}, {}
    for variant in first["variants"]:
        med, worst = {}, {}
        for key in SEED_FIGURES:
            vals = [r["variants"][variant].get(key) for r in per_seed]
            if key in NEVER_IS_WORST:
                vals = [math.inf if v is None else v for v in vals]
            vals = [float(v) for v in vals if v is not None]
            if not vals:
                med[key] = worst[key] = None
                continue
            m, w = _median(vals), max(vals)
            med[key] = None if math.isinf(m) else m
            worst[key] = None if math.isinf(w) else w
        med["init_ok"] = worst["init_ok"] = all(r["variants"][variant]["init_ok"] for r in per_seed)
        out["median"][variant], out["worst"][variant] = med, worst
    out["seeds"] = per_seed
    return out


# ------------------------------------------------------------------------ output

ROWS = (("dev_20s_m", "deviation 20 s after push", "m"), ("rms_hold_m", "RMS while holding", "m"),
        ("max_hold_m", "max while holding", "m"), ("peak_push_m", "peak after push", "m"),
        ("return_s", "back within 5 cm after", "s"), ("overshoot_m", "overshoot", "m"),
        ("occlusion_max_m", "max around 2 s occlusion", "m"), ("vision_lost_s", "vision lost while holding", "s"),
        ("dev_20s_vs_prepush_m", "dev 20 s after vs before push", "m"), ("est_rms_hold_m", "RMS as estimated (EKF)", "m"),
        ("est_dev_20s_m", "dev 20 s after, as estimated", "m"),
        ("vision_ate_m", "vision ATE (Sim(3))", "m"), ("vision_path_m", "vision path length", "m"),
        ("vision_ate_pct", "vision ATE / path", "%"), ("vision_scale", "vision scale", "m/unit"),
        ("vision_frames", "vision frames scored", ""), ("vision_lost_frames", "vision lost frames, held", ""),
        ("cpu_s_per_sim_s", "CPU s per simulated s", ""), ("map_points", "map points", ""))


def _cell(v: Any) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    return f"{v:.3f}"


def format_table(result: dict) -> str:
    vs = list(result["variants"])
    lines = [f"scene {result['scene']}, profile {result['profile']}, seed {result['seed']}, "
             f"push {result['push_m']:.2f} m toward {result['push_direction_deg']:.0f} deg",
             f"{'figure':<30}" + "".join(f"{v:>12}" for v in vs)]
    for key, label, unit in ROWS:
        if key == "occlusion_max_m" and result["profile"] != "occlusion":
            continue
        lines.append(f"{(label + (' (' + unit + ')' if unit else '')):<30}" +
                     "".join(f"{_cell(result['variants'][v][key]):>12}" for v in vs))
    comp = result["variants"][vs[0]]["compute_ms_per_frame"]
    lines.append(f"compute ms per frame ({vs[0]}): " + ", ".join(f"{k} {v:.2f}" for k, v in comp.items()))
    return "\n".join(lines)


def format_seed_table(summary: dict) -> str:
    """Median [worst] over the seeds, per variant; "-" where a figure does not apply, and for
    return_s "never" when the median (or worst) seed never came back within the band."""
    vs = list(summary["median"])
    seeds = summary["seed_list"]
    lines = [f"scene {summary['scene']}, profile {summary['profile']}, seeds {','.join(map(str, seeds))}: "
             f"median [worst], push {summary['push_m']:.2f} m toward {summary['push_direction_deg']:.0f} deg",
             f"{'figure':<34}" + "".join(f"{v:>20}" for v in vs)]
    for key, label, unit in ROWS:
        if key not in SEED_FIGURES or (key == "occlusion_max_m" and summary["profile"] != "occlusion"):
            continue
        cells = []
        for v in vs:
            m, w = summary["median"][v][key], summary["worst"][v][key]
            if key in NEVER_IS_WORST:
                m = "never" if m is None else _cell(m)
                w = "never" if w is None else _cell(w)
            else:
                m, w = _cell(m), _cell(w)
            cells.append(f"{m} [{w}]")
        lines.append(f"{(label + (' (' + unit + ')' if unit else '')):<34}" + "".join(f"{c:>20}" for c in cells))
    lines.append("map initialised on every seed: " + ", ".join(
        f"{v} {_cell(summary['median'][v]['init_ok'])}" for v in vs))
    return "\n".join(lines)


def plot(traces: list[Trace], path: Path, push_dir_deg: float) -> None:
    """Top-down path (left) and deviation over time (right), one colour per variant,
    drawn by the flight report's panels (dronehold.recorder.plot)."""
    import numpy as np

    from dronehold.recorder.plot import Line, deviation_panel, figure, save, top_down_panel

    colours = {"dronehold": "tab:green", "seed": "tab:orange", "firmware": "tab:red"}
    fig, axes = figure((13.0, 5.6), 1, 2)
    paths, deviations = [], []
    for tr in traces:
        if not tr.xy:
            continue
        xy = np.asarray(tr.xy, float) - np.asarray(tr.ref_xy, float)
        style = {"color": colours.get(tr.variant, "black"), "lw": 1.0}
        paths.append(Line(tr.variant, xy[:, 0], xy[:, 1], style))
        # time relative to each flight's push, so the variants line up
        deviations.append(Line(tr.variant, np.asarray(tr.t) - tr.t_push, np.hypot(xy[:, 0], xy[:, 1]), style))
    top_down_panel(axes[0, 0], paths, [(0.0, 0.0, "hold point")],
                   title=f"top-down around the hold point, true path (push toward {push_dir_deg:.0f} deg)")
    holds = [(tr.t_hold - tr.t_push, tr.t[-1] - tr.t_push) for tr in traces if tr.t][:1]
    deviation_panel(axes[0, 1], deviations, holds, title="true deviation from the hold point (HOLD shaded)",
                    vlines=[(0.0, "push"), (20.0, "+20 s")], band_m=RETURN_BAND_M)
    save(fig, path)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold bench hold", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="room", help="scene file, or a shipped scene's name: room (default), facade, corridor")
    ap.add_argument("--profile", default="calm", choices=tuple(PROFILES), help="disturbance profile")
    ap.add_argument("--push", type=float, default=0.2, metavar="M", help="push distance, m (default 0.2)")
    ap.add_argument("--push-direction", type=float, default=90.0, metavar="DEG", help="world heading of the push (90 = +x, right)")
    ap.add_argument("--duration", type=float, default=25.0, metavar="S", help="seconds of holding after the push (>= 20.5)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--seeds", default=None, metavar="LIST",
                    help="fly every seed ('1-5' or '1,3,7') and report the median and worst of each figure")
    ap.add_argument("--config", default=None, help="settings file (default: the shipped configuration)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated subset of " + ",".join(VARIANTS))
    ap.add_argument("--all", action="store_true", help="every shipped scene x every profile")
    ap.add_argument("--json", action="store_true", help="print JSON instead of tables")
    ap.add_argument("--plot", default=None, metavar="PNG", help="top-down path + deviation over time")
    args = ap.parse_args(argv)
    settings = config.load(args.config) if args.config else config.load(config.DEFAULT_CONFIG)
    variants = tuple(v for v in args.variants.split(",") if v)
    for v in variants:
        variant_settings(settings, v)
    if args.all:
        runs = [(p, prof) for p in sorted(config.SCENES_DIR.glob("*.toml")) for prof in PROFILES]
    else:
        runs = [(config.scene_path(args.scene), args.profile)]
    seeds = parse_seeds(args.seeds) if args.seeds is not None else None
    if seeds is not None and args.plot:
        raise DroneholdError("bench hold: --plot draws one flight: use it with --seed, not --seeds")
    results = []
    flights = len(runs) * len(seeds or [args.seed])
    bar = Progress("bench hold")
    done = 0
    for scene_file, prof in runs:
        per_seed = []
        for seed in seeds or [args.seed]:
            bar.update(done / flights, f"{scene_file.stem} {prof} seed {seed} ({done + 1}/{flights})")
            wall0 = time.perf_counter()
            result, traces = run_experiment(settings, scene_file, prof, push_m=args.push, push_dir_deg=args.push_direction,
                                            duration_s=args.duration, seed=seed, variants=variants)
            result["wall_s"] = time.perf_counter() - wall0
            done += 1
            per_seed.append(result)
            if args.plot and not args.all:
                plot(traces, Path(args.plot), args.push_direction)
            if not args.json:
                print(format_table(result))
                print(f"(wall {result['wall_s']:.1f} s)\n")
                sys.stdout.flush()
        if seeds is None:
            results.append(per_seed[0])
            continue
        summary = summarise_seeds(per_seed)
        results.append(summary)
        if not args.json:
            print(format_seed_table(summary))
            print()
            sys.stdout.flush()
    bar.update(1.0, f"{flights} flights")
    bar.close()
    if args.json:
        print(json.dumps(results if args.all else results[0], indent=2))
    return 0

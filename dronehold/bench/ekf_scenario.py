"""Synthetic flights with ground truth, for the EKF's tests and `dronehold bench ekf`.

A small truth generator independent of the filter: a drone with its own "true"
dynamics (different constants from the filter's model, wind gusts), flown by a
simple PD pilot between waypoints, and the messages the pipeline would see —
`Navdata` at 200 Hz (or 15 Hz demo) with noise, biases, yaw drift and floor
steps, `VisualPose`s in map units (true metric scale, anchor, noise) captured at
30 Hz and delivered 100-150 ms late, `Command`s, and the `MapUpdate` with the
anchor. `run_stage` feeds them in arrival order through an `EkfStage` and
returns the filter's outputs beside the truth, so every figure is computed
against the generator's truth, never against the filter itself.

The simulator (`dronehold.sim`) is the full-fidelity version of this; this
module exists so the filter can be tested and benchmarked alone and fast.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from dronehold.config import Settings
from dronehold.frames import WorldFromMap
from dronehold.geometry import T_world_from_cam, body_from_camera_pose, rot_z, so3_exp, wrap_deg
from dronehold.messages import Command, MapUpdate, Message, Navdata, PredictedState, State, VisualPose

DEG = math.pi / 180.0


@dataclass
class Scenario:
    duration_s: float = 20.0
    seed: int = 1
    dt_s: float = 0.005                  # truth integration step = full-mode navdata period
    # true dynamics (deliberately not the filter's constants)
    tilt_per_unit_deg: float = 12.0      # euler_angle_max
    tilt_rate: float = 6.0               # 1/s
    drag: float = 0.45                   # 1/s
    accel_gain: float = 21.8             # drag * accel_gain ~ g
    yaw_rate_per_unit: float = 100.0
    yaw_rate_rate: float = 15.0
    vz_per_unit: float = 0.7
    vz_rate: float = 1.2
    wind_sigma_m_s2: float = 0.3
    wind_mean_m_s2: tuple[float, float] = (0.0, 0.0)   # steady push (world x, y)
    hover_windows: list[tuple[float, float]] = field(default_factory=list)   # pilot sends "hover": the drone drifts
    control_delay_s: float = 0.1
    # flight
    start_altitude_m: float = 1.0
    start_yaw_deg: float = 0.0
    waypoints: list[tuple[float, float, float, float]] = field(default_factory=lambda: [
        (0.8, 0.5, 1.0, 20.0), (-0.6, 1.0, 1.3, -30.0), (-0.5, -0.7, 0.9, 0.0), (0.6, -0.3, 1.1, 40.0)])
    waypoint_period_s: float = 3.0
    pilot_gain: float = 0.35
    pilot_damping: float = 0.4
    # navdata
    demo: bool = False                  # demo-mode packets at 15 Hz
    navdata_hz: float = 200.0           # full-mode rate (a divisor of 200)
    nav_delay_s: float = 0.03           # capture -> arrival (the link subtracts settings.delays.navdata_s)
    nav_velocity_sigma: float = 0.05
    nav_velocity_bias: tuple[float, float] = (0.03, -0.02)
    nav_flow_locked: bool = True        # False: textureless floor, the flow reads bias + noise whatever the motion
    nav_flow_lever_m: float = 0.0       # the flow measures this far ahead of the yaw axis (the real AR.Drone 2: -0.09, docs/real-drone.md)
    nav_attitude_sigma: float = 0.2
    nav_attitude_bias: tuple[float, float] = (0.3, -0.2)
    nav_yaw_drift_deg_s: float = 0.3
    nav_yaw_sigma: float = 0.2
    nav_altitude_sigma: float = 0.01
    floor_boxes: list[tuple[float, float, float, float, float]] = field(default_factory=list)  # x0 x1 y0 y1 height
    nav_gaps: list[tuple[float, float]] = field(default_factory=list)    # no navdata in [t0, t1)
    duplicate_every: int = 0            # every n-th navdata delivered twice
    swap_every: int = 0                 # every n-th pair of navdata delivered out of order
    # vision
    video_hz: float = 30.0
    vision_delay_s: tuple[float, float] = (0.10, 0.15)
    vision_sigma_m: float = 0.03
    vision_sigma_deg: float = 1.0
    vision_start_s: float = 0.5
    blackouts: list[tuple[float, float]] = field(default_factory=list)   # quality "lost" in [t0, t1)
    vision_outlier_every: int = 0       # every n-th pose is displaced by vision_outlier_m
    vision_outlier_m: float = 1.5
    relocalise_at_s: float | None = None   # from then on the map is displaced (a relocalisation into a shifted map)
    relocalise_shift_m: tuple[float, float, float] = (0.6, -0.4, 0.0)
    true_scale: float = 1.0             # metres per map unit of the generated map
    anchor_yaw_deg: float = 25.0        # rotation of the map frame against the world frame
    anchor_error_m: tuple[float, float, float] = (0.0, 0.0, 0.0)   # the MapUpdate's anchor is off by this (a wrong map)
    reanchor_at_s: float | None = None  # a second MapUpdate (same map) arrives then, its anchor off by reanchor_error_m
    reanchor_error_m: tuple[float, float, float] = (0.0, 0.0, 1.0)
    camera_offset_m: float = 0.2
    commands: bool = True               # send the pilot's commands to the filter


@dataclass
class Truth:
    t: np.ndarray           # (n,)
    position: np.ndarray    # (n, 3)
    velocity: np.ndarray
    roll_deg: np.ndarray
    pitch_deg: np.ndarray
    yaw_deg: np.ndarray

    def position_at(self, t: np.ndarray | float) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        return np.stack([np.interp(t, self.t, self.position[:, k]) for k in range(3)], axis=1)

    def yaw_at(self, t: np.ndarray | float) -> np.ndarray:
        unwrapped = np.degrees(np.unwrap(np.radians(self.yaw_deg)))
        return np.array([wrap_deg(v) for v in np.interp(np.atleast_1d(t), self.t, unwrapped)])


@dataclass
class Flight:
    scenario: Scenario
    truth: Truth
    deliveries: list[tuple[float, Message]]     # (arrival time, message), arrival order
    anchor: WorldFromMap
    visual_positions: list[tuple[float, float, np.ndarray]]   # (capture t, arrival, body position by true scale)


def _floor(s: Scenario, x: float, y: float) -> float:
    h = 0.0
    for x0, x1, y0, y1, height in s.floor_boxes:
        if x0 <= x < x1 and y0 <= y < y1:
            h = max(h, height)
    return h


def generate(s: Scenario) -> Flight:
    rng = np.random.default_rng(s.seed)
    n = int(round(s.duration_s / s.dt_s)) + 1
    dt = s.dt_s
    pos = np.array([0.0, 0.0, s.start_altitude_m])
    vel = np.zeros(3)
    roll = pitch = 0.0
    yaw, yaw_rate = s.start_yaw_deg, 0.0
    wind = np.zeros(2)
    T = np.zeros(n)
    P = np.zeros((n, 3))
    V = np.zeros((n, 3))
    R_ = np.zeros(n)
    Pi = np.zeros(n)
    Y = np.zeros(n)
    W = np.zeros(n)         # yaw rate, deg/s
    cmd_times: list[float] = []
    cmd_values: list[tuple[float, float, float, float]] = []
    deliveries: list[tuple[float, Message]] = []
    next_cmd_t = 0.0
    period_cmd = 0.03
    for i in range(n):
        t = i * dt
        # pilot (on truth): PD to the current waypoint, in the body frame; commands every 30 ms
        if t >= next_cmd_t - 1e-9:
            wp = s.waypoints[int(t // s.waypoint_period_s) % len(s.waypoints)] if s.waypoints else (0, 0, s.start_altitude_m, s.start_yaw_deg)
            err = np.array(wp[:3]) - pos
            psi = yaw * DEG
            fwd = np.array([math.sin(psi), math.cos(psi)])
            right = np.array([math.cos(psi), -math.sin(psi)])
            e_f, e_r = err[:2] @ fwd, err[:2] @ right
            v_f, v_r = vel[:2] @ fwd, vel[:2] @ right
            u_roll = float(np.clip(s.pilot_gain * e_r - s.pilot_damping * v_r, -0.5, 0.5))
            u_pitch = float(np.clip(-(s.pilot_gain * e_f - s.pilot_damping * v_f), -0.5, 0.5))
            u_gaz = float(np.clip(1.2 * err[2] - 0.3 * vel[2], -0.4, 0.8))
            u_yaw = float(np.clip(0.02 * wrap_deg(wp[3] - yaw), -0.5, 0.5))
            hover = any(a <= t < b for a, b in s.hover_windows)
            u = (0.0, 0.0, 0.0, 0.0) if hover else (u_roll, u_pitch, u_yaw, u_gaz)
            cmd_times.append(t)
            cmd_values.append(u)
            if s.commands:
                deliveries.append((t, Command(t=t, kind="hover") if hover else
                                   Command(t=t, kind="move", roll=u_roll, pitch=u_pitch, yaw=u_yaw, gaz=u_gaz)))
            next_cmd_t += period_cmd
        # the command acting now was sent control_delay_s ago
        k = np.searchsorted(cmd_times, t - s.control_delay_s, side="right") - 1
        u = cmd_values[k] if k >= 0 else (0.0, 0.0, 0.0, 0.0)
        T[i], P[i], V[i], R_[i], Pi[i], Y[i], W[i] = t, pos, vel, roll, pitch, yaw, yaw_rate
        # true dynamics
        roll += dt * s.tilt_rate * (s.tilt_per_unit_deg * u[0] - roll)
        pitch += dt * s.tilt_rate * (s.tilt_per_unit_deg * u[1] - pitch)
        yaw_rate += dt * s.yaw_rate_rate * (s.yaw_rate_per_unit * u[2] - yaw_rate)
        yaw = wrap_deg(yaw + dt * yaw_rate)
        ps, ts, ss = roll * DEG, pitch * DEG, yaw * DEG
        fx = math.cos(ss) * math.sin(ps) * math.cos(ts) - math.sin(ss) * math.sin(ts)
        fy = -math.sin(ss) * math.sin(ps) * math.cos(ts) - math.cos(ss) * math.sin(ts)
        wind += -dt * 0.5 * wind + math.sqrt(dt) * s.wind_sigma_m_s2 * rng.standard_normal(2)
        acc = np.array([s.drag * (s.accel_gain * fx - vel[0]) + wind[0] + s.wind_mean_m_s2[0],
                        s.drag * (s.accel_gain * fy - vel[1]) + wind[1] + s.wind_mean_m_s2[1],
                        s.vz_rate * (s.vz_per_unit * u[3] - vel[2])])
        new_vel = vel + dt * acc
        pos = pos + dt * 0.5 * (vel + new_vel)
        vel = new_vel
    truth = Truth(T, P, V, R_, Pi, Y)

    # ---- navdata
    nav_every = 13 if s.demo else max(1, int(round(1.0 / (s.navdata_hz * s.dt_s))))
    nav_items: list[tuple[float, Navdata]] = []
    bias_v = np.array(s.nav_velocity_bias)
    seq = 0
    for i in range(0, n, nav_every):
        t = T[i]
        if any(a <= t < b for a, b in s.nav_gaps):
            continue
        seq += 1
        psi = Y[i] * DEG
        v_body = np.array([V[i, 0] * math.sin(psi) + V[i, 1] * math.cos(psi),
                           V[i, 0] * math.cos(psi) - V[i, 1] * math.sin(psi) + s.nav_flow_lever_m * W[i] * DEG])
        v_body = (v_body if s.nav_flow_locked else 0.0) + bias_v + s.nav_velocity_sigma * rng.standard_normal(2)
        arrival = t + s.nav_delay_s + 0.003 * rng.random()
        nav = Navdata(t=arrival - s.nav_delay_s, t_arrival=arrival, seq=seq, drone_seq=seq, state=1,
                      ctrl_state=4 << 16, battery_pct=80,
                      roll_deg=float(R_[i] + s.nav_attitude_bias[0] + s.nav_attitude_sigma * rng.standard_normal()),
                      pitch_deg=float(Pi[i] + s.nav_attitude_bias[1] + s.nav_attitude_sigma * rng.standard_normal()),
                      yaw_deg=wrap_deg(float(Y[i] + s.nav_yaw_drift_deg_s * t + s.nav_yaw_sigma * rng.standard_normal())),
                      altitude_m=float(P[i, 2] - _floor(s, P[i, 0], P[i, 1]) + s.nav_altitude_sigma * rng.standard_normal()),
                      vx_m_s=float(v_body[0]), vy_m_s=float(v_body[1]),
                      vz_m_s=float(V[i, 2] + s.nav_velocity_sigma * rng.standard_normal()), demo=s.demo)
        nav_items.append((arrival, nav))
    if s.swap_every:
        for j in range(s.swap_every, len(nav_items) - 1, s.swap_every):
            (a1, n1), (a2, n2) = nav_items[j], nav_items[j + 1]
            nav_items[j], nav_items[j + 1] = (a1, n2), (a2, n1)    # n2 arrives first
    out_nav = []
    for j, item in enumerate(nav_items):
        out_nav.append(item)
        if s.duplicate_every and j % s.duplicate_every == 0:
            out_nav.append((item[0] + 0.001, item[1]))
    deliveries += out_nav

    # ---- vision
    anchor = WorldFromMap(1.0, rot_z(s.anchor_yaw_deg * DEG), np.array([0.0, s.camera_offset_m, s.start_altitude_m]))
    sent = WorldFromMap(anchor.s, anchor.R, anchor.t + np.array(s.anchor_error_m))
    deliveries.append((0.0, MapUpdate(t=0.0, map_id=1, version=1, reset=True, world_from_map=sent.to_list())))
    if s.reanchor_at_s is not None:
        moved = WorldFromMap(anchor.s, anchor.R, anchor.t + np.array(s.reanchor_error_m))
        deliveries.append((s.reanchor_at_s, MapUpdate(t=s.reanchor_at_s, map_id=1, version=2,
                                                      world_from_map=moved.to_list())))
    visual_positions = []
    frame = 0
    last_arrival = 0.0
    tv = s.vision_start_s
    while tv <= s.duration_s:
        i = int(round(tv / dt))
        frame += 1
        # the tracker handles frames in order: arrivals keep the capture order
        arrival = max(tv + rng.uniform(*s.vision_delay_s), last_arrival + 0.001)
        last_arrival = arrival
        if any(a <= tv < b for a, b in s.blackouts):
            deliveries.append((arrival, VisualPose(t=float(T[i]), t_arrival=float(T[i]), frame_number=frame,
                                                   quality="lost", map_id=1)))
        else:
            T_wc = T_world_from_cam(P[i], R_[i] * DEG, Pi[i] * DEG, Y[i] * DEG, s.camera_offset_m)
            T_wc[:3, :3] = T_wc[:3, :3] @ so3_exp(s.vision_sigma_deg * DEG * rng.standard_normal(3))
            T_wc[:3, 3] += s.vision_sigma_m * rng.standard_normal(3)
            if s.vision_outlier_every and frame % s.vision_outlier_every == 0:
                T_wc[:3, 3] += np.array([s.vision_outlier_m, -s.vision_outlier_m, 0.3])
            if s.relocalise_at_s is not None and tv >= s.relocalise_at_s:
                T_wc[:3, 3] += np.array(s.relocalise_shift_m)
            T_mc = anchor.map_from_world_pose(T_wc, s.true_scale)
            p_body = body_from_camera_pose(anchor.world_from_map_pose(T_mc, s.true_scale), s.camera_offset_m)[0]
            visual_positions.append((float(T[i]), arrival, p_body))
            deliveries.append((arrival, VisualPose(t=float(T[i]), t_arrival=float(T[i]), frame_number=frame,
                                                   quality="good", T_map_from_cam=T_mc.ravel().tolist(),
                                                   n_found=150, n_searched=200, map_id=1)))
        tv += 1.0 / s.video_hz
    deliveries.sort(key=lambda d: d[0])
    return Flight(s, truth, deliveries, anchor, visual_positions)


@dataclass
class Run:
    flight: Flight
    states: list[State]
    predicted: list[PredictedState]
    state_arrival: np.ndarray       # arrival time of the navdata behind each state
    stage: object


def run_stage(flight: Flight, settings: Settings | None = None, stage=None) -> Run:
    """Feed the flight's messages, in arrival order, through an EkfStage."""
    from dronehold.ekf.stage import EkfStage
    stage = stage or EkfStage(settings or Settings())
    states: list[State] = []
    predicted: list[PredictedState] = []
    arrivals: list[float] = []
    for arrival, msg in flight.deliveries:
        for out in stage.handle(msg):
            if isinstance(out, PredictedState):
                predicted.append(out)
            elif isinstance(out, State):
                states.append(out)
                arrivals.append(arrival)
    return Run(flight, states, predicted, np.array(arrivals), stage)


# ------------------------------------------------------------------ figures

def _rmse(err: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(err ** 2, axis=1)))) if len(err) else float("nan")


def figures(run: Run, t_from: float = 2.0, t_to: float | None = None) -> dict[str, float]:
    """Horizontal+vertical position RMSE (m) against truth over [t_from, t_to]:
    filtered (State at its t), predicted (PredictedState vs truth at its t =
    effect time), current-at-effect (State at t used at t + horizon), raw visual
    (at capture time, true scale), latest-visual-at-now, navdata-integrated."""
    tr = run.flight.truth
    t_to = tr.t[-1] - 0.2 if t_to is None else t_to
    st = np.array([s.t for s in run.states])
    sp = np.array([[s.x, s.y, s.z] for s in run.states])
    sel = (st >= t_from) & (st <= t_to)
    pt = np.array([p.t for p in run.predicted])
    pp = np.array([[p.x, p.y, p.z] for p in run.predicted])
    psel = (pt >= t_from) & (pt <= t_to)
    h = run.predicted[0].horizon_s if run.predicted else 0.0
    out = {
        "filtered": _rmse(sp[sel] - tr.position_at(st[sel])),
        "predicted_at_effect": _rmse(pp[psel] - tr.position_at(pt[psel])),
        "current_at_effect": _rmse(sp[sel] - tr.position_at(st[sel] + h)),
    }
    vis = [(t, p) for t, a, p in run.flight.visual_positions if t_from <= t <= t_to]
    if vis:
        vt = np.array([t for t, _ in vis])
        vp = np.array([p for _, p in vis])
        out["raw_visual"] = _rmse(vp - tr.position_at(vt))
        # the newest visual pose that had arrived when each state was published, used as "now"
        va = np.array([a for _, a, _ in run.flight.visual_positions])
        allp = np.array([p for _, _, p in run.flight.visual_positions])
        k = np.searchsorted(va, run.state_arrival[sel], side="right") - 1
        ok = k >= 0
        out["latest_visual_at_now"] = _rmse(allp[k[ok]] - tr.position_at(st[sel][ok]))
    out["navdata_integrated"] = _rmse(navdata_dead_reckoning(run.flight, st[sel]) - tr.position_at(st[sel]))
    return out


def navdata_dead_reckoning(flight: Flight, t_eval: np.ndarray) -> np.ndarray:
    """Position from navdata alone: body velocities rotated by navdata yaw,
    integrated from the true start; z from the ultrasonic altitude."""
    navs = sorted({id(m): m for _, m in flight.deliveries if isinstance(m, Navdata)}.values(), key=lambda m: m.t)
    t = np.array([m.t for m in navs])
    p = np.zeros((len(navs), 3))
    cur = flight.truth.position[0].copy()
    for j, m in enumerate(navs):
        if j:
            d = t[j] - t[j - 1]
            psi = math.radians(m.yaw_deg)
            cur[0] += d * (m.vx_m_s * math.sin(psi) + m.vy_m_s * math.cos(psi))
            cur[1] += d * (m.vx_m_s * math.cos(psi) - m.vy_m_s * math.sin(psi))
        cur[2] = m.altitude_m
        p[j] = cur
    return np.stack([np.interp(t_eval, t, p[:, k]) for k in range(3)], axis=1)


def error_at(run: Run, t: float) -> float:
    """Position error (m) of the newest State at or before t."""
    st = np.array([s.t for s in run.states])
    i = int(np.searchsorted(st, t, side="right")) - 1
    s = run.states[i]
    return float(np.linalg.norm(np.array([s.x, s.y, s.z]) - run.flight.truth.position_at(s.t)[0]))

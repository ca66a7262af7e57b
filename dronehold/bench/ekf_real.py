"""`dronehold bench ekf --real [DIR]`: the EKF on a real AR.Drone 2 flight against motion capture.

The flight (ardrone_autonomy CSVs + OptiTrack, `dronehold.recorder.flight_import`) is
written as a recording, its navdata datagrams go through the link's protocol core
(`LinkCore.on_navdata`, as on the PC that flew it) and the decoded Navdata through
an `EkfStage` alone: navdata only, no vision, no commands (the flight's commands
were not kept). Compared with the motion capture (the recording's Truth channel),
side by side:

- the EKF's State (position, velocity);
- plain dead reckoning: the navdata velocities rotated by the navdata yaw, integrated;
- ardrone_autonomy's own odometry (odometry.csv), turned into the EKF's world axes.

Position error is the horizontal drift since take-off: each estimate and the mocap
are compared by their displacement from the first airborne packet, so the few
centimetres any estimate collects on the ground do not count. Velocity error: the
horizontal world velocity against the mocap's (central difference over 50 ms),
over the airborne part, only where the rigid body was tracked.

Each comparison is made twice: against the mocap rigid body's pivot as recorded, and
against the drone's centre (its yaw axis). The pivot of this flight's marker set is
not on the yaw axis: while the drone yaws at w it moves sideways at w * MOCAP_PIVOT_AHEAD_M,
the centre does not (fitted in tools/real_flow_analysis.py on the first turn, checked on
the second; docs/real-drone.md section 2). The EKF estimates the centre.
"""

from __future__ import annotations

import dataclasses
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dronehold.bench.realism import windowed_rate
from dronehold.config import REPO_ROOT, Settings
from dronehold.ekf.stage import EkfStage
from dronehold.link.core import LinkCore
from dronehold.messages import Navdata, PredictedState, State, Truth
from dronehold.recorder import flight_import as fi
from dronehold.recorder.mcapfile import read_messages

DEFAULT_FLIGHT = REPO_ROOT.parent / "shared" / "data" / "ardrone2_flight"
DRIFT_AFTER_S = (5.0, 10.0, 15.0, 20.0)
# the shipped flight's mocap pivot, ahead of the drone's yaw axis along its nose (m)
MOCAP_PIVOT_AHEAD_M = 0.08


@dataclass
class Track:
    """One estimate: times and horizontal world positions/velocities (EKF world frame)."""
    name: str
    t: np.ndarray
    p: np.ndarray            # (n, 2)
    v: np.ndarray | None     # (n, 2) or None
    z: np.ndarray | None = None   # (n,) height, or None


def replay_navdata(path: str | Path, settings: Settings) -> tuple[list[Navdata], list[State], list[Truth]]:
    """The recording's navdata datagrams through LinkCore, the Navdata through an EkfStage."""
    core = LinkCore(settings)
    ekf = EkfStage(settings)
    navs: list[Navdata] = []
    states: list[State] = []
    truth: list[Truth] = []
    for msg in read_messages(path, topics=["link_bytes", "truth"]):
        if isinstance(msg, Truth):
            truth.append(msg)
            continue
        if msg.channel != "navdata":
            continue
        for out in core.on_navdata(msg.data, msg.t):
            if isinstance(out, Navdata):
                navs.append(out)
                states += [s for s in ekf.handle(out) if type(s) is State]
    return navs, states, truth


def centre_truth(truth: list[Truth], pivot_ahead_m: float) -> list[Truth]:
    """The truth moved from the mocap pivot to the drone's centre, pivot_ahead_m behind it
    along the body's forward axis (sin yaw, cos yaw); its velocity loses the pivot's turn
    about the centre, w * pivot_ahead_m along the body's right axis (cos yaw, -sin yaw)."""
    if not truth or pivot_ahead_m == 0.0:
        return list(truth)
    t = np.array([g.t for g in truth])
    yaw = np.unwrap(np.array([g.yaw for g in truth]))
    w = windowed_rate(t, yaw)
    out = []
    for g, psi, rate in zip(truth, yaw, w):
        fwd, right = np.array([math.sin(psi), math.cos(psi)]), np.array([math.cos(psi), -math.sin(psi)])
        p = np.array(g.position_m, float)
        v = np.array(g.velocity_m_s, float)
        p[:2] -= pivot_ahead_m * fwd
        v[:2] -= pivot_ahead_m * rate * right
        out.append(dataclasses.replace(g, position_m=p.tolist(), velocity_m_s=v.tolist()))
    return out


def odometry_track(flight: fi.RealFlight) -> Track:
    """ardrone_autonomy's odometry is in its ROS frame (x along navdata yaw 0, y left);
    the EKF world has y along yaw 0 and x to its right: (x, y)_ekf = (-y, x)_ros."""
    p = np.stack([-flight.odom_p[:, 1], flight.odom_p[:, 0]], axis=1)
    return Track("ardrone_autonomy odometry", flight.odom_t, p, None)


def _at(track: Track, t: np.ndarray, values: np.ndarray) -> np.ndarray:
    return np.stack([np.interp(t, track.t, values[:, k]) for k in range(values.shape[1])], axis=1)


def evaluate(flight: fi.RealFlight, tracks: list[Track], truth: list[Truth], t_offset: float = 0.0) -> dict:
    """Drift since take-off after DRIFT_AFTER_S, drift RMSE/max and velocity RMSE per track."""
    tt = np.array([g.t for g in truth]) + t_offset
    tp = np.array([g.position_m for g in truth])
    tv = np.array([g.velocity_m_s for g in truth])
    t_air, t_land = flight.t_airborne, flight.t_landed
    grid = flight.t[(flight.t >= t_air) & (flight.t <= t_land)]
    # evaluate only near a tracked mocap sample (tracking gaps are not interpolated over)
    i = np.clip(np.searchsorted(tt, grid), 1, len(tt) - 1)
    near = np.minimum(np.abs(grid - tt[i - 1]), np.abs(tt[i] - grid)) <= fi.MAX_MOCAP_GAP_S
    g_truth = np.stack([np.interp(grid, tt, tp[:, k]) for k in (0, 1)], axis=1)
    g_tv = np.stack([np.interp(grid, tt, tv[:, k]) for k in (0, 1)], axis=1)
    g_tz = np.interp(grid, tt, tp[:, 2])
    truth0 = np.array([np.interp(t_air, tt, tp[:, k]) for k in (0, 1)])
    out: dict = {"t_airborne_s": round(t_air, 3), "t_landed_s": round(t_land, 3),
                 "airborne_s": round(t_land - t_air, 2), "compared_samples": int(near.sum()), "tracks": {}}
    for tr in tracks:
        p0 = _at(tr, np.array([t_air]), tr.p)[0]
        drift = np.linalg.norm((_at(tr, grid, tr.p) - p0) - (g_truth - truth0), axis=1)
        r = {"drift_rmse_m": float(np.sqrt(np.mean(drift[near] ** 2))), "drift_max_m": float(np.max(drift[near]))}
        for s in DRIFT_AFTER_S:
            k = np.flatnonzero(near & (grid >= t_air + s))
            r[f"drift_after_{s:g}s_m"] = float(drift[k[0]]) if len(k) and t_air + s <= t_land else None
        if tr.v is not None:
            ev = np.linalg.norm(_at(tr, grid, tr.v) - g_tv, axis=1)[near]
            r["velocity_rmse_m_s"] = float(np.sqrt(np.mean(ev ** 2)))
            r["velocity_median_error_m_s"] = float(np.median(ev))
        if tr.z is not None:
            ez = (np.interp(grid, tr.t, tr.z) - g_tz)[near]
            r["height_rmse_m"] = float(np.sqrt(np.mean(ez ** 2)))
            r["height_mean_error_m"] = float(np.mean(ez))
        out["tracks"][tr.name] = r
    return out


def run(directory: str | Path = DEFAULT_FLIGHT, settings: Settings | None = None,
        t_from: float = 0.0, t_to: float = math.inf, pivot_ahead_m: float = MOCAP_PIVOT_AHEAD_M) -> dict:
    """The figures against the mocap pivot (top level) and against the drone's centre
    (`result["centre"]`, the pivot moved back by pivot_ahead_m: the shipped flight's by default)."""
    settings = settings or Settings()
    flight = fi.read_flight(directory)
    # the mocap's rotation onto the navdata world is the lab's, not the slice's: fitted on the whole flight
    alignment = fi.MocapAlignment.fit(flight)
    if t_from > 0.0 or math.isfinite(t_to):
        flight = flight.slice(t_from, t_to)
    with tempfile.TemporaryDirectory() as tmp:
        rec = Path(tmp) / "flight.mcap"
        summary = fi.write_recording(flight, rec, settings, alignment)
        navs, states, truth = replay_navdata(rec, settings)
    if not states:
        raise fi.FlightDataError(f"{directory}: no EKF state came out of the replay")
    st = np.array([s.t for s in states])
    ekf = Track("EKF (navdata only)", st, np.array([[s.x, s.y] for s in states]),
                np.array([[s.vx, s.vy] for s in states]), np.array([s.z for s in states]))
    # dead reckoning on the decoded packets: what the link handed the EKF, same times
    nt = np.array([n.t for n in navs])
    vx, vy, yaw = (np.array([getattr(n, k) for n in navs]) for k in ("vx_m_s", "vy_m_s", "yaw_deg"))
    dr = Track("dead reckoning", nt, fi.dead_reckoning(nt, vx, vy, yaw), fi.navdata_world_velocity(vx, vy, yaw),
               np.array([n.altitude_m for n in navs]))
    # States and Navdata are at capture time (PC arrival - delays.navdata_s); the mocap's
    # stamps are its arrival, a few ms after capture: both are compared as they are
    tracks = [ekf, dr, odometry_track(flight)]
    result = evaluate(flight, tracks, truth)
    result["recording"] = {k: v for k, v in summary.items() if k != "file"}
    result["centre"] = evaluate(flight, tracks, centre_truth(truth, pivot_ahead_m))
    result["centre"]["pivot_ahead_m"] = pivot_ahead_m
    for r in (result, result["centre"]):
        e, d = r["tracks"]["EKF (navdata only)"], r["tracks"]["dead reckoning"]
        if e.get("drift_after_10s_m") and d.get("drift_after_10s_m"):
            r["dead_reckoning_over_ekf_after_10s"] = d["drift_after_10s_m"] / max(e["drift_after_10s_m"], 1e-9)
    return result


def print_result(r: dict) -> None:
    rec = r["recording"]
    print(f"EKF on a real AR.Drone 2 flight ({rec['navdata_packets']} navdata packets over {rec['duration_s']:.1f} s, "
          f"airborne {r['t_airborne_s']:.1f}-{r['t_landed_s']:.1f} s), against OptiTrack "
          f"({r['compared_samples']} tracked samples; mocap rotated {rec['mocap_rotation_deg']:+.1f} deg)")
    print("\nagainst the mocap pivot (as recorded):")
    _print_table(r)
    c = r["centre"]
    print(f"\nagainst the drone's centre (the mocap pivot moved {c['pivot_ahead_m']:.3f} m back along the nose):")
    _print_table(c)


def _print_table(r: dict) -> None:
    cols = [f"after {s:g} s" for s in DRIFT_AFTER_S]
    print(f"  {'horizontal drift since take-off, m':<34}" + "".join(f"{c:>11}" for c in cols)
          + f"{'RMSE':>8}{'max':>8}   velocity RMSE / median, m/s   height RMSE (mean), m")
    for name, t in r["tracks"].items():
        cells = "".join(f"{t[f'drift_after_{s:g}s_m']:>11.3f}" if t[f"drift_after_{s:g}s_m"] is not None
                        else f"{'-':>11}" for s in DRIFT_AFTER_S)
        vel = (f"   {t['velocity_rmse_m_s']:.3f} / {t['velocity_median_error_m_s']:.3f}"
               if "velocity_rmse_m_s" in t else f"   {'-':<13}")
        z = f"{t['height_rmse_m']:.3f} ({t['height_mean_error_m']:+.3f})" if "height_rmse_m" in t else "-"
        print(f"  {name:<34}{cells}{t['drift_rmse_m']:>8.3f}{t['drift_max_m']:>8.3f}{vel:<30}{z}")
    if "dead_reckoning_over_ekf_after_10s" in r:
        print(f"  dead reckoning / EKF drift after 10 s airborne: {r['dead_reckoning_over_ekf_after_10s']:.2f}x")

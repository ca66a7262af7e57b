#!/usr/bin/env python3
"""The real AR.Drone 2 flight's optical flow against the motion capture: the figures the
simulator's "ardrone2" sensor model was fitted to (docs/real-drone.md). Prints figures;
asserts nothing.

    python3 tools/real_flow_analysis.py [DIR]      (default ../shared/data/ardrone2_flight)

- the flow's scale (least-squares slope of the navdata body velocity on the mocap's), away from
  turns (|yaw rate| < 0.3 rad/s) and in turns (> 0.8 rad/s), per axis away from turns;
- the flow's error std per axis (after the scale) by true speed, still and turning, and its
  autocorrelation (on a regular 200 Hz grid, still);
- the velocity RMSE of the navdata and of the tum_ardrone flight model driven by the navdata
  attitude alone (what a navdata-only EKF could lean on instead of the flow);
- dead reckoning after 10 s airborne with the raw flow and with the fitted scale divided out;
- the turns' yaw-rate offset: flow - mocap in the body frame is w x r with one r in both
  turns (fitted on the first turn, checked on the second). Split between the flow's
  measuring point (`[ekf] flow_lever_arm_m`) and the mocap pivot
  (`bench.ekf_real.MOCAP_PIVOT_AHEAD_M`) by the drone centre's velocity that the navdata
  attitude gives over the first 0.9 s of each turn (the flight model from the hover before it).
"""

from __future__ import annotations

import math
import sys

import numpy as np

from dronehold.bench.ekf_real import MOCAP_PIVOT_AHEAD_M
from dronehold.bench.realism import REAL_FLIGHT, windowed_rate
from dronehold.config import Settings
from dronehold.ekf.model import FlightModel
from dronehold.recorder import flight_import as fi

STILL_RAD_S, TURN_RAD_S = 0.3, 0.8
TURN_START_S = 0.9        # the centre's velocity from the attitude is trusted this long into a turn


def _slope(true: np.ndarray, meas: np.ndarray) -> float:
    return float(np.dot(true, meas) / np.dot(true, true))


def _autocorr(x: np.ndarray, lag: int) -> float:
    a, b = x[:-lag], x[lag:]
    ok = np.isfinite(a) & np.isfinite(b)
    return float(np.corrcoef(a[ok], b[ok])[0, 1])


def _turns(t: np.ndarray, w: np.ndarray) -> list[tuple[float, float]]:
    """(start, end) of every stretch turning faster than TURN_RAD_S for more than 0.5 s."""
    fast = np.abs(w) > TURN_RAD_S
    edges = np.flatnonzero(np.diff(np.r_[0, fast.astype(int), 0]))
    return [(t[a], t[b - 1]) for a, b in zip(edges[::2], edges[1::2]) if t[b - 1] - t[a] > 0.5]


def _lever(w: np.ndarray, e_right: np.ndarray) -> float:
    """r of e_right = w * r (least squares): the point ahead of the yaw axis a velocity refers to."""
    return float(np.dot(w, e_right) / np.dot(w, w))


def _centre_body_velocity(t, i0, i1, yaw_rad, roll, pitch, v0) -> np.ndarray:
    """The drone centre's body velocity (fwd, right) over t[i0:i1] by the flight model driven
    by the navdata attitude alone, from the world velocity v0 at t[i0]."""
    c1, c2 = FlightModel.from_settings(Settings().ekf).c[:2]
    v = np.array(v0, float)
    out = np.zeros((i1 - i0, 2))
    for j, i in enumerate(range(i0, i1)):
        s, c = math.sin(yaw_rad[i]), math.cos(yaw_rad[i])
        sp, st, ct = math.sin(roll[i]), math.sin(pitch[i]), math.cos(pitch[i])
        v += (t[i] - t[i - 1]) * c1 * (c2 * np.array([c * sp * ct - s * st, -s * sp * ct - c * st]) - v)
        out[j] = (v[0] * s + v[1] * c, v[0] * c - v[1] * s)
    return out


def rotation_offsets(t, w, yaw_rad, roll, pitch, v_world, bx, by, vx, vy, ok) -> None:
    """Print the yaw-rate offsets of the flow and of the mocap, fitted per turn."""
    turns = _turns(t, w)[:2]
    print(f"turns: {', '.join(f'{a:.1f}-{b:.1f} s' for a, b in turns)}")
    fits = []
    for a, b in turns:
        i0, i1 = int(np.searchsorted(t, a - 0.1)), int(np.searchsorted(t, a + TURN_START_S))
        before = v_world[max(0, i0 - 20):i0]
        vc = _centre_body_velocity(t, i0, i1, yaw_rad, roll, pitch, np.nanmean(before, axis=0))
        k = np.arange(i0, i1)
        m = ok[k] & (np.abs(w[k]) > TURN_RAD_S)
        k, vc = k[m], vc[m]
        r_flow, r_mocap = _lever(w[k], vy[k] - vc[:, 1]), _lever(w[k], by[k] - vc[:, 1])
        turn = ok & (t >= a) & (t <= b)
        r_sum = _lever(w[turn], vy[turn] - by[turn])
        fits.append((r_flow, r_mocap, r_sum, a, b))
        print(f"  turn {a:.1f}-{b:.1f} s (median {np.median(w[turn]):+.2f} rad/s): flow measures {r_flow:+.3f} m and the "
              f"mocap pivot sits {r_mocap:+.3f} m ahead of the yaw axis (first {TURN_START_S} s, against the centre from "
              f"the attitude); flow - mocap over the whole turn: {r_sum:+.3f} m")
    if len(fits) < 2:
        return
    # the held-out check: the first turn's offsets on the second turn, and the reverse
    for (fit, val) in ((fits[0], fits[1]), (fits[1], fits[0])):
        a, b = val[3], val[4]
        for name, end in (("whole", b), ("its first 1.5 s", min(b, a + 1.5))):
            m = ok & (t >= a) & (t <= end)
            raw = np.hypot(vx[m] - bx[m], vy[m] - by[m])
            cor = np.hypot(vx[m] - bx[m], (vy[m] - fit[0] * w[m]) - (by[m] - fit[1] * w[m]))
            print(f"  offsets of the turn at {fit[3]:.1f} s on the turn at {a:.1f} s ({name}, {a:.1f}-{end:.1f} s): flow - mocap "
                  f"RMS {np.sqrt(np.mean(raw ** 2)):.3f} -> {np.sqrt(np.mean(cor ** 2)):.3f} m/s, median {np.median(raw):.3f} -> {np.median(cor):.3f}")
    r_ekf = Settings().ekf.flow_lever_arm_m
    print(f"  in use: [ekf] flow_lever_arm_m = {r_ekf:+.3f} m, bench.ekf_real.MOCAP_PIVOT_AHEAD_M = {MOCAP_PIVOT_AHEAD_M:+.3f} m")
    turning = ok & (np.abs(w) > TURN_RAD_S)
    k_still = _slope(np.r_[bx[ok & (np.abs(w) < STILL_RAD_S)], by[ok & (np.abs(w) < STILL_RAD_S)]],
                     np.r_[vx[ok & (np.abs(w) < STILL_RAD_S)], vy[ok & (np.abs(w) < STILL_RAD_S)]])
    ex = vx - k_still * bx
    ey = (vy - r_ekf * w) - k_still * (by - MOCAP_PIVOT_AHEAD_M * w)
    for name, m in (("turning", turning), ("turning, the first 1.5 s of each turn", turning & np.isin(
            np.arange(len(t)), np.flatnonzero(np.any([(t >= f[3]) & (t <= f[3] + 1.5) for f in fits], axis=0))))):
        print(f"  error std after the scale and both offsets, {name}: vx {np.std(ex[m]):.3f}, vy {np.std(ey[m]):.3f} m/s")


def main(argv: list[str]) -> int:
    f = fi.read_flight(argv[0] if argv else REAL_FLIGHT)
    al = fi.MocapAlignment.fit(f)
    # a regular 200 Hz grid over the airborne part: the PC stamps come in bursts
    t = np.arange(f.t_airborne + 0.5, f.t_landed - 0.5, 0.005)
    v = fi.mocap_at(f, t, al.velocity(fi.mocap_velocity(f.mocap_t, f.mocap_p))[:, :2])
    p = fi.mocap_at(f, t, al.position(f.mocap_p)[:, :2])
    yaw_rad = np.interp(t, f.t, np.unwrap(np.radians(f.yaw_deg)))
    yaw = np.degrees(yaw_rad)
    vx, vy = np.interp(t, f.t, f.vx_m_s), np.interp(t, f.t, f.vy_m_s)
    w = np.abs(windowed_rate(t, yaw_rad))
    ok = np.all(np.isfinite(v), axis=1)
    s, c = np.sin(yaw_rad), np.cos(yaw_rad)
    bx, by = v[:, 0] * s + v[:, 1] * c, v[:, 0] * c - v[:, 1] * s
    still, turn = ok & (w < STILL_RAD_S), ok & (w > TURN_RAD_S)
    print(f"airborne {f.t_landed - f.t_airborne:.1f} s; turning > {TURN_RAD_S} rad/s {np.mean(w > TURN_RAD_S):.0%} of it "
          f"(median rate there {np.median(w[w > TURN_RAD_S]):.2f} rad/s)")
    for name, m in (("away from turns", still), ("in turns", turn)):
        print(f"flow scale {name}: {_slope(np.r_[bx[m], by[m]], np.r_[vx[m], vy[m]]):.3f}")
    k_all = _slope(np.r_[bx[still], by[still]], np.r_[vx[still], vy[still]])
    for axis, tr, me in (("vx", bx, vx), ("vy", by, vy)):
        k = _slope(tr[still], me[still])
        e = me - k_all * tr
        bins = " ".join(f"{lo:.1f}-{hi:.1f} m/s {np.std(e[still & (np.abs(tr) >= lo) & (np.abs(tr) < hi)]):.3f}"
                        for lo, hi in ((0, 0.1), (0.1, 0.3), (0.3, 0.6), (0.6, 3.0)))
        x = np.where(still, e - np.nanmean(e[still]), np.nan)
        ac = " ".join(f"{lag * 5} ms {_autocorr(x, lag):.2f}" for lag in (4, 10, 40, 60, 100))
        print(f"{axis}: scale {k:.3f} (still); error std still {np.std(e[still]):.3f}, turning {np.std(e[turn]):.3f} m/s; "
              f"by speed: {bins}; autocorrelation still: {ac}")
    # velocity RMSE: the flow, and the flight model from the navdata attitude alone
    model = FlightModel.from_settings(Settings().ekf)
    c1, c2 = model.c[0], model.c[1]
    roll, pitch = np.radians(np.interp(t, f.t, f.roll_deg)), np.radians(np.interp(t, f.t, f.pitch_deg))
    vm = np.zeros((len(t), 2))
    for i in range(1, len(t)):
        sp, cp, st, ct = math.sin(roll[i]), math.cos(roll[i]), math.sin(pitch[i]), math.cos(pitch[i])
        fx = c[i] * sp * ct - s[i] * st
        fy = -s[i] * sp * ct - c[i] * st
        vm[i] = vm[i - 1] + 0.005 * c1 * (c2 * np.array([fx, fy]) - vm[i - 1])
    v_nav = fi.navdata_world_velocity(vx, vy, yaw)
    for name, est in (("navdata flow", v_nav), ("flight model from attitude", vm)):
        e = np.linalg.norm(est - v, axis=1)
        print(f"velocity RMSE {name}: {np.sqrt(np.mean(e[ok] ** 2)):.3f} m/s (still {np.sqrt(np.mean(e[still] ** 2)):.3f}, "
              f"turning {np.sqrt(np.mean(e[turn] ** 2)):.3f}; turning median {np.median(e[turn]):.3f})")
    rotation_offsets(t, windowed_rate(t, yaw_rad), yaw_rad, roll, pitch, v, bx, by, vx, vy, ok)
    i0 = 0
    i10 = int(np.flatnonzero(ok & (t >= f.t_airborne + 10.0))[0])
    for scale in (1.0, k_all):
        dr = fi.dead_reckoning(t, vx / scale, vy / scale, yaw)
        drift = np.linalg.norm((dr[i10] - dr[i0]) - (p[i10] - p[i0]))
        print(f"dead reckoning, flow / {scale:.2f}: {drift:.3f} m after {t[i10] - t[i0]:.1f} s "
              f"(from {t[i0]:.1f} s, 0.5 s after take-off)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

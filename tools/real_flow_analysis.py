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
- dead reckoning after 10 s airborne with the raw flow and with the fitted scale divided out.
"""

from __future__ import annotations

import math
import sys

import numpy as np

from dronehold.bench.realism import REAL_FLIGHT, windowed_rate
from dronehold.ekf.model import FlightModel
from dronehold.recorder import flight_import as fi

STILL_RAD_S, TURN_RAD_S = 0.3, 0.8


def _slope(true: np.ndarray, meas: np.ndarray) -> float:
    return float(np.dot(true, meas) / np.dot(true, true))


def _autocorr(x: np.ndarray, lag: int) -> float:
    a, b = x[:-lag], x[lag:]
    ok = np.isfinite(a) & np.isfinite(b)
    return float(np.corrcoef(a[ok], b[ok])[0, 1])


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
    model = FlightModel()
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

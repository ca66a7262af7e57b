"""A real AR.Drone 2 flight recorded with ROS `ardrone_autonomy` + motion capture, read
from its CSV files and turned into a dronehold recording (`dronehold log import`).

The directory holds `navdata.csv` (ardrone_autonomy's Navdata message, ~200 Hz),
`imu.csv` (its Imu message, same stamps), `odometry.csv` (its own dead-reckoned
pose) and `optitrack.csv` (the motion-capture rigid body, 120 Hz); every row has
`stamp_unix_s`, the ROS PC's clock at arrival. `read_flight` converts
ardrone_autonomy's conventions (ROS base frame: x forward, y left, z up, angles
counter-clockwise) back to the raw navdata ones dronehold's link decodes:

    roll = rotX    pitch (theta) = -rotY    yaw (psi, clockwise) = -rotZ
    vx = vx        vy (right) = -vy         altitude = altd (mm, held between updates)

`write_recording` writes one full-mode navdata datagram per CSV row (demo option
with these values + phys_measures with the accelerometers and gyros) as
`LinkBytes("navdata")` at the row's PC stamp: what dronehold's link would have
received on that PC. The drone's own clock (`tm`) was not kept, so no time
option is written and the link times the packets by arrival, as it does in demo
mode. The flight has no ctrl_state column; it is derived from the motors and
the altitude: landed (motors off), taking off (motors on, no altitude yet),
flying (motors on, the ultrasonic has a reading). The motion capture goes in as
the `Truth` channel, in the EKF's world frame (see `MocapAlignment`).

Times in the recording are seconds since the first navdata row; motion capture
before it is dropped (a recording's clock starts at 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dronehold import config
from dronehold import messages as m
from dronehold.errors import DroneholdError
from dronehold.protocol import navdata as nd
from dronehold.recorder.mcapfile import RecordingWriter

FILES = ("navdata.csv", "imu.csv", "odometry.csv", "optitrack.csv")
MOCAP_VELOCITY_WINDOW_S = 0.05     # central difference over +-25 ms: mocap jitter out, manoeuvres kept
MAX_MOCAP_GAP_S = 0.02            # compare with the mocap only within this of a tracked sample
BATTERY_PCT = 80                   # not in the CSV; any plausible value
# state word of a configured drone streaming full navdata (the FLYING bit added in flight)
BASE_STATE = (nd.StateBits.VIDEO_ON | nd.StateBits.VISION_ON | nd.StateBits.ALTITUDE_CONTROL
              | nd.StateBits.CAMERA_READY | nd.StateBits.PIC_VERSION_OK | nd.StateBits.ATCODEC_THREAD_ON
              | nd.StateBits.NAVDATA_THREAD_ON | nd.StateBits.VIDEO_THREAD_ON | nd.StateBits.ACQUISITION_THREAD_ON)


class FlightDataError(DroneholdError):
    """A flight directory that is missing files or columns."""


@dataclass
class RealFlight:
    """The flight in the raw navdata conventions; times in seconds since the first navdata row."""
    directory: Path
    t0_unix_s: float
    t: np.ndarray            # navdata row times
    motors: np.ndarray       # (n, 4) PWM
    altitude_m: np.ndarray
    roll_deg: np.ndarray
    pitch_deg: np.ndarray    # theta, negative = nose down
    yaw_deg: np.ndarray      # psi, clockwise positive, [-180, 180)
    vx_m_s: np.ndarray       # body forward
    vy_m_s: np.ndarray       # body right
    acc_g: np.ndarray        # (n, 3) as recorded (ROS axes)
    gyro_rad_s: np.ndarray   # (n, 3) as recorded (ROS axes)
    mocap_t: np.ndarray
    mocap_p: np.ndarray      # (k, 3) mocap world, m
    mocap_q: np.ndarray      # (k, 4) x y z w
    odom_t: np.ndarray
    odom_p: np.ndarray       # (j, 3) ardrone_autonomy's odometry, its world frame (x fwd, y left at start)

    @property
    def flying(self) -> np.ndarray:
        return self.motors.max(axis=1) > 0

    @property
    def t_airborne(self) -> float:
        """First ultrasonic reading in flight: the drone has left the ground (its range starts ~0.2 m)."""
        up = np.flatnonzero(self.flying & (self.altitude_m > 0))
        if not len(up):
            raise FlightDataError(f"{self.directory}: the drone never left the ground (no altitude in flight)")
        return float(self.t[up[0]])

    @property
    def t_landed(self) -> float:
        """Last row with the motors on."""
        on = np.flatnonzero(self.flying)
        return float(self.t[on[-1]]) if len(on) else float(self.t[-1])

    def ctrl_state(self, i: int, airborne_from: int) -> int:
        if not self.flying[i]:
            major = nd.CtrlState.LANDED
        elif i < airborne_from:
            major = nd.CtrlState.TAKING_OFF
        else:
            major = nd.CtrlState.FLYING
        return int(major) << 16

    def slice(self, t_from: float, t_to: float) -> "RealFlight":
        """The rows within [t_from, t_to] (times keep their origin)."""
        def cut(t, *arrays):
            k = (t >= t_from) & (t <= t_to)
            return (t[k],) + tuple(a[k] for a in arrays)
        t, mo, al, ro, pi, ya, vx, vy, ac, gy = cut(self.t, self.motors, self.altitude_m, self.roll_deg,
                                                   self.pitch_deg, self.yaw_deg, self.vx_m_s, self.vy_m_s,
                                                   self.acc_g, self.gyro_rad_s)
        mt, mp, mq = cut(self.mocap_t, self.mocap_p, self.mocap_q)
        ot, op = cut(self.odom_t, self.odom_p)
        return RealFlight(self.directory, self.t0_unix_s, t, mo, al, ro, pi, ya, vx, vy, ac, gy, mt, mp, mq, ot, op)


def _read_csv(path: Path, columns: tuple[str, ...]) -> dict[str, np.ndarray]:
    if not path.exists():
        raise FlightDataError(f"{path}: not found (a flight directory holds {', '.join(FILES)})")
    data = np.genfromtxt(path, delimiter=",", names=True)
    missing = [c for c in columns if c not in (data.dtype.names or ())]
    if missing:
        raise FlightDataError(f"{path}: missing columns {', '.join(missing)}")
    if data.size < 2:
        raise FlightDataError(f"{path}: fewer than two rows")
    return {c: np.asarray(data[c], float) for c in columns}


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


def read_flight(directory: str | Path) -> RealFlight:
    d = Path(directory)
    if not d.is_dir():
        raise FlightDataError(f"{d}: not a directory (expected a flight with {', '.join(FILES)})")
    nav = _read_csv(d / "navdata.csv", ("stamp_unix_s", "motor1", "motor2", "motor3", "motor4", "altd_mm",
                                         "rotX_deg", "rotY_deg", "rotZ_deg", "vx_mm_s", "vy_mm_s",
                                         "ax_g", "ay_g", "az_g"))
    imu = _read_csv(d / "imu.csv", ("stamp_unix_s", "wx_rad_s", "wy_rad_s", "wz_rad_s"))
    odo = _read_csv(d / "odometry.csv", ("stamp_unix_s", "x_m", "y_m", "z_m"))
    moc = _read_csv(d / "optitrack.csv", ("stamp_unix_s", "x_m", "y_m", "z_m", "qx", "qy", "qz", "qw"))
    # a pose identical to the previous one in all seven values is mocap_optitrack repeating
    # the last pose while the rigid body is not tracked (14 % of this flight): a gap, not a pose
    mp = np.stack([moc[k] for k in ("x_m", "y_m", "z_m", "qx", "qy", "qz", "qw")], axis=1)
    tracked = np.r_[True, np.any(np.diff(mp, axis=0) != 0, axis=1)]
    moc = {k: v[tracked] for k, v in moc.items()}
    t0 = float(nav["stamp_unix_s"][0])
    t = nav["stamp_unix_s"] - t0
    if np.any(np.diff(t) < 0):
        raise FlightDataError(f"{d / 'navdata.csv'}: stamps go backwards")
    # the Imu message is published with each navdata packet: match by stamp
    it = imu["stamp_unix_s"] - t0
    gyro = np.stack([np.interp(t, it, imu[k]) for k in ("wx_rad_s", "wy_rad_s", "wz_rad_s")], axis=1)
    return RealFlight(
        directory=d, t0_unix_s=t0, t=t,
        motors=np.stack([nav[f"motor{i}"] for i in range(1, 5)], axis=1),
        altitude_m=nav["altd_mm"] / 1000.0,
        roll_deg=nav["rotX_deg"], pitch_deg=-nav["rotY_deg"], yaw_deg=_wrap(-nav["rotZ_deg"]),
        vx_m_s=nav["vx_mm_s"] / 1000.0, vy_m_s=-nav["vy_mm_s"] / 1000.0,
        acc_g=np.stack([nav["ax_g"], nav["ay_g"], nav["az_g"]], axis=1), gyro_rad_s=gyro,
        mocap_t=moc["stamp_unix_s"] - t0, mocap_p=np.stack([moc["x_m"], moc["y_m"], moc["z_m"]], axis=1),
        mocap_q=np.stack([moc["qx"], moc["qy"], moc["qz"], moc["qw"]], axis=1),
        odom_t=odo["stamp_unix_s"] - t0, odom_p=np.stack([odo["x_m"], odo["y_m"], odo["z_m"]], axis=1))


# ------------------------------------------------------------------ motion capture

def navdata_world_velocity(vx_fwd, vy_right, yaw_deg) -> np.ndarray:
    """Body velocities rotated into the EKF's world frame by the navdata yaw
    (x right, y forward at yaw 0, psi clockwise: forward = (sin psi, cos psi))."""
    psi = np.radians(yaw_deg)
    s, c = np.sin(psi), np.cos(psi)
    return np.stack([vx_fwd * s + vy_right * c, vx_fwd * c - vy_right * s], axis=1)


def dead_reckoning(t, vx_fwd, vy_right, yaw_deg) -> np.ndarray:
    """Plain dead reckoning: the navdata velocities rotated by the navdata yaw and
    integrated (trapezoid), from (0, 0); (n, 2) in the EKF's world frame."""
    v = navdata_world_velocity(vx_fwd, vy_right, yaw_deg)
    p = np.zeros_like(v)
    p[1:] = np.cumsum(0.5 * (v[1:] + v[:-1]) * np.diff(t)[:, None], axis=0)
    return p


def mocap_velocity(t: np.ndarray, p: np.ndarray, window_s: float = MOCAP_VELOCITY_WINDOW_S) -> np.ndarray:
    """Central-difference velocity over +-window/2 (the mocap stamps jitter by a few ms);
    NaN where the samples around are missing (tracking lost) for more than the window."""
    lo = np.searchsorted(t, t - window_s / 2)
    hi = np.clip(np.searchsorted(t, t + window_s / 2, side="right") - 1, 0, len(t) - 1)
    lo = np.minimum(lo, hi)
    dt = t[hi] - t[lo]
    v = np.full_like(p, np.nan)
    ok = dt >= 0.5 * window_s
    v[ok] = (p[hi[ok]] - p[lo[ok]]) / dt[ok, None]
    return v


def mocap_at(flight: "RealFlight", t: np.ndarray, values: np.ndarray, max_gap_s: float = MAX_MOCAP_GAP_S) -> np.ndarray:
    """Mocap `values` (rows per mocap sample) interpolated at times t; NaN where the
    nearest mocap sample is farther than max_gap_s (tracking lost) or t is outside."""
    mt = flight.mocap_t
    t = np.asarray(t, float)
    out = np.stack([np.interp(t, mt, values[:, k]) for k in range(values.shape[1])], axis=1)
    i = np.clip(np.searchsorted(mt, t), 1, len(mt) - 1)
    gap = np.minimum(np.abs(t - mt[i - 1]), np.abs(mt[i] - t))
    out[(gap > max_gap_s) | (t < mt[0]) | (t > mt[-1])] = np.nan
    return out


def _yaw_ccw_deg(q: np.ndarray) -> np.ndarray:
    x, y, z, w = q.T
    return np.degrees(np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


@dataclass(frozen=True)
class MocapAlignment:
    """Motion capture -> the EKF's navdata-only world frame: p = Rz(rotation) (p_mocap - origin).

    The EKF's world frame is where its first navdata packet puts it: origin under
    the drone at rest, y along the navdata heading then. The mocap frame differs by
    a rotation about z that the data does not state (the marker set is not aligned
    with the drone's nose either, so the mocap yaw does not give it): it is fitted
    once, by least squares, between the mocap velocity and the navdata velocity
    rotated by the navdata yaw over the airborne part. The same rotation is used for
    every estimate compared with it. Origin: the mocap position at the first navdata
    packet, less that packet's altitude in z (on the ground: 0)."""
    rotation_deg: float
    origin_m: tuple[float, float, float]
    yaw_offset_deg: float            # EKF yaw - mocap body yaw (the marker set's misalignment included)

    @classmethod
    def fit(cls, flight: RealFlight) -> "MocapAlignment":
        air = (flight.t >= flight.t_airborne) & (flight.t <= flight.t_landed)
        if air.sum() < 10:
            raise FlightDataError(f"{flight.directory}: too short a flight to align the motion capture")
        v_nav = navdata_world_velocity(flight.vx_m_s, flight.vy_m_s, flight.yaw_deg)[air]
        v_moc = mocap_at(flight, flight.t[air], mocap_velocity(flight.mocap_t, flight.mocap_p)[:, :2])
        ok = np.all(np.isfinite(v_moc), axis=1)
        v_nav, v_moc = v_nav[ok], v_moc[ok]
        # 2-D Procrustes: the angle that turns the mocap velocities onto the navdata ones
        cross = float(np.sum(v_moc[:, 0] * v_nav[:, 1] - v_moc[:, 1] * v_nav[:, 0]))
        dot = float(np.sum(v_moc[:, 0] * v_nav[:, 0] + v_moc[:, 1] * v_nav[:, 1]))
        rot = math.degrees(math.atan2(cross, dot))
        # the EKF starts at (0, 0, altitude) at the first packet
        t_first = float(flight.t[0])
        origin = np.array([np.interp(t_first, flight.mocap_t, flight.mocap_p[:, k]) for k in range(3)])
        origin[2] -= float(flight.altitude_m[0])
        yaw_m = _yaw_ccw_deg(flight.mocap_q)
        # EKF yaw (clockwise from +y) of a mocap heading alpha (counter-clockwise from mocap x) = 90 - (alpha + rot)
        yaw_e = 90.0 - (np.interp(flight.t[air], flight.mocap_t, np.unwrap(yaw_m, period=360.0)) + rot)
        off = _wrap(flight.yaw_deg[air] - yaw_e)
        offset = math.degrees(math.atan2(np.mean(np.sin(np.radians(off))), np.mean(np.cos(np.radians(off)))))
        return cls(rot, (float(origin[0]), float(origin[1]), float(origin[2])), offset)

    def position(self, p_mocap: np.ndarray) -> np.ndarray:
        a = math.radians(self.rotation_deg)
        c, s = math.cos(a), math.sin(a)
        d = np.asarray(p_mocap, float) - np.array(self.origin_m)
        return np.stack([c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1], d[..., 2]], axis=-1)

    def velocity(self, v_mocap: np.ndarray) -> np.ndarray:
        return self.position(np.asarray(v_mocap, float) + np.array(self.origin_m))

    def yaw_deg(self, q: np.ndarray) -> np.ndarray:
        return _wrap(90.0 - (_yaw_ccw_deg(np.atleast_2d(q)) + self.rotation_deg) + self.yaw_offset_deg)


def truth_messages(flight: RealFlight, alignment: MocapAlignment) -> list[m.Truth]:
    p = alignment.position(flight.mocap_p)
    v = alignment.velocity(mocap_velocity(flight.mocap_t, flight.mocap_p))
    yaw = np.radians(alignment.yaw_deg(flight.mocap_q))
    roll = np.radians(np.interp(flight.mocap_t, flight.t, flight.roll_deg))   # the mocap body axes are not the drone's:
    pitch = np.radians(np.interp(flight.mocap_t, flight.t, flight.pitch_deg))  # roll/pitch as navdata says them
    fly = np.interp(flight.mocap_t, flight.t, flight.flying.astype(float)) > 0.5
    keep = (flight.mocap_t >= 0.0) & np.all(np.isfinite(v), axis=1)
    return [m.Truth(t=float(flight.mocap_t[i]), seq=k + 1, position_m=p[i].tolist(), velocity_m_s=v[i].tolist(),
                    roll=float(roll[i]), pitch=float(pitch[i]), yaw=float(yaw[i]), flying=bool(fly[i]))
            for k, i in enumerate(np.flatnonzero(keep))]


# ------------------------------------------------------------------ navdata datagrams

def navdata_datagrams(flight: RealFlight) -> list[tuple[float, bytes]]:
    """(PC stamp, full-mode navdata datagram) per navdata row."""
    airborne_from = int(np.searchsorted(flight.t, flight.t_airborne))
    out = []
    for i in range(len(flight.t)):
        state = int(BASE_STATE) | (int(nd.StateBits.FLYING) if flight.flying[i] else 0)
        demo = nd.demo_option(flight.ctrl_state(i, airborne_from), BATTERY_PCT, flight.pitch_deg[i] * 1000.0,
                              flight.roll_deg[i] * 1000.0, flight.yaw_deg[i] * 1000.0,
                              int(round(flight.altitude_m[i] * 1000.0)), flight.vx_m_s[i] * 1000.0,
                              flight.vy_m_s[i] * 1000.0, 0.0)
        # ROS axes (x fwd, y left, z up) -> the drone's (x fwd, y right, z down): accs in mg, gyros in deg/s
        acc = flight.acc_g[i] * 1000.0
        gyro = np.degrees(flight.gyro_rad_s[i])
        phys = nd.phys_measures_option((float(acc[0]), float(-acc[1]), float(-acc[2])),
                                       (float(gyro[0]), float(-gyro[1]), float(-gyro[2])))
        out.append((float(flight.t[i]), nd.build_packet(state, i + 1, 1, [(nd.Tag.DEMO, demo),
                                                                           (nd.Tag.PHYS_MEASURES, phys)])))
    return out


def write_recording(flight: RealFlight, out: str | Path, settings: config.Settings,
                    alignment: MocapAlignment | None = None) -> dict:
    """The flight as an MCAP recording: navdata datagrams + Truth; returns a summary. The mocap
    alignment is fitted on `flight` unless given (a slice: fit it on the whole flight)."""
    alignment = alignment or MocapAlignment.fit(flight)
    truth = truth_messages(flight, alignment)
    packets = navdata_datagrams(flight)
    writer = RecordingWriter(out, settings, extra_metadata={
        "imported_from": str(flight.directory), "t0_unix_s": f"{flight.t0_unix_s:.6f}",
        "mocap_rotation_deg": f"{alignment.rotation_deg:.3f}", "mocap_yaw_offset_deg": f"{alignment.yaw_offset_deg:.3f}",
        "t_airborne_s": f"{flight.t_airborne:.3f}", "t_landed_s": f"{flight.t_landed:.3f}"})
    try:
        # arrival order, as the recorder would have written them live
        events = [(t, 0, m.LinkBytes(t=t, seq=i + 1, channel="navdata", data=d)) for i, (t, d) in enumerate(packets)]
        events += [(g.t, 1, g) for g in truth]
        for _, _, msg in sorted(events, key=lambda e: (e[0], e[1])):
            writer.write(msg)
    finally:
        writer.close()
    return {"file": str(out), "navdata_packets": len(packets), "truth": len(truth),
            "duration_s": round(float(flight.t[-1]), 3), "t_airborne_s": round(flight.t_airborne, 3),
            "t_landed_s": round(flight.t_landed, 3), "mocap_rotation_deg": round(alignment.rotation_deg, 2),
            "mocap_yaw_offset_deg": round(alignment.yaw_offset_deg, 2)}

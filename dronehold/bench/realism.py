"""`dronehold bench realism [--json] [--scene NAME ...]`: the simulator's sensors and imagery
against a real AR.Drone 2's.

Real side: the flight with motion capture (`../shared/data/ardrone2_flight`, read by
`dronehold.recorder.flight_import`) for the sensors, the PaVE capture
(`../shared/data/ardrone2/video-pave64.bin`, decoded by the link's `H264Decoder`)
for the imagery. Simulated side: the lockstep `SimDrone` in each scene, flown by a
script shaped like the real flight (take-off, hover, a fast clockwise turn of about a
full circle while drifting forward, short moves up to ~1 m/s, a second turn, moves,
landing), its sensor `Reading` and ground truth taken at every 5 ms physics step, its
video at 2 fps through the simulator's encoder and the same decoder.

The same statistics on both sides (the keys of `STAT_KEYS`), over the airborne part:

- velocity_error_{hover,moving,turning}_m_s: median |navdata world velocity - true| (horizontal;
  the navdata body velocity rotated by the navdata yaw) while the true speed is < 0.1 m/s,
  >= 0.3 m/s, and while the yaw rate is > 0.8 rad/s;
- velocity_scale: least-squares slope of the navdata body velocity on the true one (both axes);
- dr_drift_10s_{median,max}_m: plain dead reckoning against the truth over every 10 s window
  (starting each second);
- altitude_bias_m, altitude_noise_m: mean and std of ultrasonic altitude - true height (above 0.3 m);
  altitude_update_hz: how often the reported altitude changes;
- roll_spread_deg, pitch_spread_deg: std over the flight; attitude_noise_deg: the sample-to-sample
  noise of roll and pitch (std of the first difference / sqrt 2);
- fast20_per_frame, intensity_std: FAST corners (threshold 20, non-max suppression) and the grey
  level std per decoded frame (median over frames).

The real flight is one flight: its figures are one sample of a real drone, not a
distribution; the simulated side is reported per scene for seed 1 (`--seed`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path

import cv2
import numpy as np

from dronehold.config import REPO_ROOT, SCENES_DIR, Settings, scene_path
from dronehold.link.video import H264Decoder
from dronehold.protocol import pave
from dronehold.recorder import flight_import as fi

SHARED = REPO_ROOT.parent / "shared" / "data"
REAL_FLIGHT = SHARED / "ardrone2_flight"
REAL_VIDEO = SHARED / "ardrone2" / "video-pave64.bin"
DEFAULT_SCENES = ("room", "corridor", "facade")
STAT_KEYS = ("velocity_error_hover_m_s", "velocity_error_moving_m_s", "velocity_error_turning_m_s", "velocity_scale",
             "dr_drift_10s_median_m", "dr_drift_10s_max_m", "altitude_bias_m", "altitude_noise_m",
             "altitude_update_hz", "roll_spread_deg", "pitch_spread_deg", "attitude_noise_deg",
             "fast20_per_frame", "intensity_std")
DRIFT_WINDOW_S = 10.0
SIM_VIDEO_FPS = 2
STEP_S = 0.005
PCMD_EVERY = 6            # REF + PCMD every 30 ms, as a client sends them

# (seconds, roll, pitch, gaz, yaw) after take-off: the real flight's shape (see the module docstring)
FLIGHT_SCRIPT = ((3.0, 0.0, 0.0, 0.0, 0.0),
                 (3.8, 0.0, -0.15, 0.0, 0.9),
                 (1.0, 0.0, 0.0, 0.0, 0.0),
                 (0.8, 0.0, -0.5, 0.0, 0.0), (1.0, 0.0, 0.3, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0, 0.0),
                 (0.8, 0.5, 0.0, 0.0, 0.0), (1.0, -0.3, 0.0, 0.0, 0.0),
                 (0.8, -0.5, 0.0, 0.0, 0.0), (1.0, 0.3, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0, 0.0),
                 (3.5, 0.0, -0.2, 0.0, 0.9), (1.0, 0.0, 0.0, 0.0, 0.0),
                 (1.0, 0.0, -0.6, 0.0, 0.0), (1.0, 0.0, 0.4, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0, 0.0),
                 (1.0, 0.0, 0.4, 0.0, 0.0), (1.0, 0.0, -0.2, 0.0, 0.0), (1.5, 0.0, 0.0, 0.0, 0.0))
TAKEOFF_WAIT_S = 5.0      # the simulated take-off, before the script starts


# ------------------------------------------------------------------ statistics

def windowed_rate(t: np.ndarray, x: np.ndarray, window_s: float = 0.1) -> np.ndarray:
    """dx/dt over +-window/2: PC arrival stamps come in bursts (0.1 ms apart), a per-sample
    gradient would turn the 0.5 deg steps of the yaw into spurious rates."""
    return (np.interp(t + window_s / 2, t, x) - np.interp(t - window_s / 2, t, x)) / window_s


def sensor_stats(t, airborne, vx_b, vy_b, yaw_deg, roll_deg, pitch_deg, altitude_m, true_p, true_v) -> dict:
    """The sensor statistics of one flight; true_p (n, 3) with z = height above the floor,
    true_v (n, 2) world horizontal; NaN where the truth is unknown (mocap not tracking)."""
    known = airborne & np.all(np.isfinite(true_v), axis=1) & np.all(np.isfinite(true_p), axis=1)
    v_nav = fi.navdata_world_velocity(vx_b, vy_b, yaw_deg)
    err = np.linalg.norm(v_nav - true_v, axis=1)
    speed = np.linalg.norm(true_v, axis=1)
    yaw_rate = np.abs(windowed_rate(t, np.unwrap(np.radians(yaw_deg))))
    psi = np.radians(yaw_deg)
    s, c = np.sin(psi), np.cos(psi)
    bx = true_v[:, 0] * s + true_v[:, 1] * c
    by = true_v[:, 0] * c - true_v[:, 1] * s
    tb, mb = np.r_[bx[known], by[known]], np.r_[vx_b[known], vy_b[known]]
    scale = float(np.dot(tb, mb) / max(np.dot(tb, tb), 1e-9))

    def med(mask):
        return float(np.median(err[mask])) if mask.any() else None

    # dead reckoning over every 10 s window of the airborne part (truth known at both ends)
    dr = fi.dead_reckoning(t, vx_b, vy_b, yaw_deg)
    drifts = []
    t_air = t[airborne]
    for t_start in np.arange(t_air[0], t_air[-1] - DRIFT_WINDOW_S, 1.0):
        i0, i1 = np.searchsorted(t, t_start), np.searchsorted(t, t_start + DRIFT_WINDOW_S)
        if i1 < len(t) and known[i0] and known[i1]:
            drifts.append(float(np.linalg.norm((dr[i1] - dr[i0]) - (true_p[i1, :2] - true_p[i0, :2]))))
    high = known & (altitude_m > 0.3)
    dalt = altitude_m[high] - true_p[high, 2]
    alt_air = altitude_m[airborne]
    att = airborne & (np.r_[0.0, np.diff(t)] > 0)
    noise = [float(np.std(np.diff(a[att])) / math.sqrt(2.0)) for a in (roll_deg, pitch_deg)]
    return {
        "velocity_error_hover_m_s": med(known & (speed < 0.1)),
        "velocity_error_moving_m_s": med(known & (speed >= 0.3)),
        "velocity_error_turning_m_s": med(known & (yaw_rate > 0.8)),
        "velocity_scale": scale,
        "dr_drift_10s_median_m": float(np.median(drifts)) if drifts else None,
        "dr_drift_10s_max_m": float(np.max(drifts)) if drifts else None,
        "altitude_bias_m": float(np.mean(dalt)) if len(dalt) else None,
        "altitude_noise_m": float(np.std(dalt)) if len(dalt) else None,
        "altitude_update_hz": float(np.count_nonzero(np.diff(alt_air)) / max(t_air[-1] - t_air[0], 1e-9)),
        "roll_spread_deg": float(np.std(roll_deg[airborne])),
        "pitch_spread_deg": float(np.std(pitch_deg[airborne])),
        "attitude_noise_deg": float(np.mean(noise)),
    }


def image_stats(images: list[np.ndarray]) -> dict:
    fast = cv2.FastFeatureDetector_create(threshold=20, nonmaxSuppression=True)
    corners = [len(fast.detect(img, None)) for img in images]
    return {"fast20_per_frame": float(np.median(corners)) if corners else None,
            "intensity_std": float(np.median([img.std() for img in images])) if images else None,
            "frames": len(images)}


def decode_records(records: list[tuple[pave.PaveHeader, bytes]]) -> list[np.ndarray]:
    dec = H264Decoder()
    return [img for img in (dec.decode(h, p) for h, p in records) if img is not None]


# ------------------------------------------------------------------ the real drone

def real_stats(flight_dir: str | Path = REAL_FLIGHT, video: str | Path = REAL_VIDEO) -> dict:
    f = fi.read_flight(flight_dir)
    al = fi.MocapAlignment.fit(f)
    p = fi.mocap_at(f, f.t, al.position(f.mocap_p))
    v = fi.mocap_at(f, f.t, al.velocity(fi.mocap_velocity(f.mocap_t, f.mocap_p))[:, :2])
    airborne = (f.t >= f.t_airborne) & (f.t <= f.t_landed)
    out = sensor_stats(f.t, airborne, f.vx_m_s, f.vy_m_s, f.yaw_deg, f.roll_deg, f.pitch_deg, f.altitude_m, p, v)
    framer = pave.PaveFramer()
    images = decode_records(framer.feed(Path(video).read_bytes()))
    img = image_stats(images)
    out.update(fast20_per_frame=img["fast20_per_frame"], intensity_std=img["intensity_std"])
    out["_source"] = {"flight": str(flight_dir), "video": str(video), "video_frames": img["frames"],
                      "airborne_s": round(f.t_landed - f.t_airborne, 2)}
    return out


# ------------------------------------------------------------------ the simulator

def fly_sim(scene_path: str | Path, settings: Settings, seed: int = 1, script=FLIGHT_SCRIPT,
            video_fps: int = SIM_VIDEO_FPS) -> dict:
    """Fly the scripted flight in the lockstep simulator; per-step readings, truth and video."""
    from dronehold.bench.pilot import Pilot
    from dronehold.protocol import at
    from dronehold.sim.core import SimDrone
    drone = SimDrone.from_scene_file(scene_path, settings, seed=seed, video=video_fps > 0, video_fps=video_fps or None)
    pilot = Pilot(drone)
    pilot.configure(navdata_demo=False)
    if video_fps:
        # the simulated firmware takes video:codec_fps like the real one (which allows 15-30 only)
        pilot.send(pilot.enc.config("video:codec_fps", str(int(video_fps))))
    rows, video = [], []
    segments = [(0.5, 0, 0, 0, 0, False), (TAKEOFF_WAIT_S, 0, 0, 0, 0, True)] + [s + (True,) for s in script] \
        + [(4.0, 0, 0, 0, 0, False)]
    k = 0
    for seconds, roll, pitch, gaz, yaw, up in segments:
        hover = roll == pitch == gaz == yaw == 0
        for _ in range(int(round(seconds / STEP_S))):
            if k % PCMD_EVERY == 0:
                pilot.send(pilot.enc.ref(up), pilot.enc.pcmd(0 if hover else at.PCMD_PROGRESSIVE, roll, pitch, gaz, yaw))
            k += 1
            pilot.t += STEP_S
            drone.advance(pilot.t)
            for out in drone.take_outgoing(pilot.t):
                if out.channel == "video":
                    video.append(out.data)
            r, tr = drone.reading, drone.truth()
            ground, _ = drone.scene.floor_below(float(tr.position_m[0]), float(tr.position_m[1]))
            rows.append((pilot.t, tr.flying and not drone.body.on_ground, r.vx_fwd_m_s, r.vy_right_m_s,
                         math.degrees(r.yaw), math.degrees(r.roll), math.degrees(r.pitch),
                         round(r.altitude_m * 1000.0) / 1000.0,    # navdata carries whole millimetres
                         tr.position_m[0], tr.position_m[1], tr.position_m[2] - ground,
                         tr.velocity_m_s[0], tr.velocity_m_s[1]))
    a = np.array(rows, float)
    records = []
    for data in video:
        h = pave.parse_header(data)
        records.append((h, data[h.header_size:h.header_size + h.payload_size]))
    return {"t": a[:, 0], "airborne": a[:, 1] > 0.5, "vx": a[:, 2], "vy": a[:, 3], "yaw": a[:, 4], "roll": a[:, 5],
            "pitch": a[:, 6], "altitude": a[:, 7], "p": a[:, 8:11], "v": a[:, 11:13], "records": records}


def sim_stats(scene_path: str | Path, settings: Settings, seed: int = 1, script=FLIGHT_SCRIPT) -> dict:
    s = fly_sim(scene_path, settings, seed, script)
    if not s["airborne"].any():
        raise RuntimeError(f"{scene_path}: the simulated drone never took off")
    out = sensor_stats(s["t"], s["airborne"], s["vx"], s["vy"], s["yaw"], s["roll"], s["pitch"], s["altitude"],
                       s["p"], s["v"])
    img = image_stats(decode_records(s["records"]))
    out.update(fast20_per_frame=img["fast20_per_frame"], intensity_std=img["intensity_std"])
    out["_source"] = {"scene": str(scene_path), "seed": seed, "video_frames": img["frames"],
                      "sensor_model": settings.sim.sensor_model,
                      "max_true_speed_m_s": round(float(np.max(np.linalg.norm(s["v"], axis=1))), 2),
                      "airborne_s": round(float(np.sum(s["airborne"]) * STEP_S), 2)}
    return out


def run(scenes=DEFAULT_SCENES, seed: int = 1, settings: Settings | None = None,
        flight_dir: str | Path = REAL_FLIGHT, video: str | Path = REAL_VIDEO, sensor_model: str | None = None) -> dict:
    settings = settings or Settings()
    if sensor_model is not None:
        settings = dataclasses.replace(settings, sim=dataclasses.replace(settings.sim, sensor_model=sensor_model))
    sim = {}
    for name in scenes:
        path = scene_path(name)
        sim[path.stem] = sim_stats(path, settings, seed)
    return {"real": real_stats(flight_dir, video), "sim": sim}


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3f}" if abs(v) < 10 else f"{v:.0f}"


def print_table(r: dict) -> None:
    scenes = list(r["sim"])
    if scenes:
        src = next(iter(r["sim"].values()))["_source"]
        print(f"real AR.Drone 2 vs the simulator (seed {src['seed']}, sensor model {src['sensor_model']})\n")
    print(f"  {'statistic':<28}{'real':>9}" + "".join(f"{s:>11}" for s in scenes)
          + "".join(f"{'/' + s:>11}" for s in scenes))
    for k in STAT_KEYS:
        real = r["real"][k]
        cells = "".join(f"{_fmt(r['sim'][s][k]):>11}" for s in scenes)
        ratios = "".join(f"{(r['sim'][s][k] / real if real not in (None, 0) and r['sim'][s][k] is not None else float('nan')):>11.2f}"
                         for s in scenes)
        print(f"  {k:<28}{_fmt(real):>9}{cells}{ratios}")
    print("\n  (/scene: simulated / real; the target is 0.7-1.3 for the sensors, 0.6-1.4 for the imagery)")


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="dronehold bench realism", description=__doc__.split("\n")[0])
    p.add_argument("--json", action="store_true", help="print {'real': {...}, 'sim': {'<scene>': {...}}}")
    p.add_argument("--scene", action="append", help="a shipped scene's name or a .toml path (repeatable; "
                   f"default {', '.join(DEFAULT_SCENES)})")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--sensors", choices=("synthetic", "ardrone2"), default=None,
                   help="the simulator's sensor model (default: [sim] sensor_model)")
    p.add_argument("--flight", default=str(REAL_FLIGHT), help="real flight directory (default %(default)s)")
    p.add_argument("--video", default=str(REAL_VIDEO), help="real PaVE capture (default %(default)s)")
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0)
    for path in (args.flight, args.video):
        if not Path(path).exists():
            print(f"dronehold bench realism: {path} not found (the real captures live in ../shared/data)", file=sys.stderr)
            return 2
    r = run(args.scene or DEFAULT_SCENES, args.seed, flight_dir=args.flight, video=args.video,
            sensor_model=args.sensors)
    if args.json:
        print(json.dumps(r, indent=2))
    else:
        print_table(r)
    return 0

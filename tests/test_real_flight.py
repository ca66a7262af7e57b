"""The real AR.Drone 2 flight (ardrone_autonomy CSV + OptiTrack) into a recording, the
navdata-only EKF on it against dead reckoning, and `bench realism`'s keys."""

from __future__ import annotations

import csv
import math

import numpy as np
import pytest

from dronehold import config
from dronehold.bench import ekf_real, realism
from dronehold.link.core import LinkCore
from dronehold.messages import Navdata
from dronehold.recorder import flight_import as fi
from dronehold.recorder.mcapfile import read_messages
from dronehold.recorder.replay import load_recording

# take-off at 4.0 s: the slice holds 11 s airborne, the first turn included
SLICE_S = (0.0, 15.5)


@pytest.fixture(scope="module")
def flight_dir(ardrone_data):
    d = ardrone_data.parent / "ardrone2_flight"
    if not (d / "navdata.csv").exists():
        pytest.skip(f"{d}: the real flight is not there (../shared/data/ardrone2_flight)")
    return d


@pytest.fixture(scope="module")
def flight(flight_dir):
    return fi.read_flight(flight_dir).slice(*SLICE_S)


def test_import_writes_navdata_the_link_decodes_in_raw_conventions(flight, flight_dir, tmp_path):
    out = tmp_path / "real.mcap"
    summary = fi.write_recording(flight, out, config.Settings())
    assert summary["navdata_packets"] == len(flight.t) and summary["truth"] > 100
    rec = load_recording(out)
    assert len(rec.inbound) == len(flight.t) and rec.truth
    assert rec.inbound[0].t_deliver == pytest.approx(0.0)
    # one airborne row, decoded by the link, against the CSV's ardrone_autonomy values
    with open(flight_dir / "navdata.csv") as f:
        rows = list(csv.DictReader(f))
    i = int(np.searchsorted(flight.t, 10.0))
    row = rows[i]
    core = LinkCore(config.Settings())
    nav = [m for m in core.on_navdata(rec.inbound[i].data, rec.inbound[i].t_deliver) if isinstance(m, Navdata)][0]
    assert nav.roll_deg == pytest.approx(float(row["rotX_deg"]), abs=1e-3)
    assert nav.pitch_deg == pytest.approx(-float(row["rotY_deg"]), abs=1e-3)
    assert math.remainder(nav.yaw_deg + float(row["rotZ_deg"]), 360.0) == pytest.approx(0.0, abs=1e-3)
    assert nav.vx_m_s == pytest.approx(float(row["vx_mm_s"]) / 1000.0, abs=1e-6)
    assert nav.vy_m_s == pytest.approx(-float(row["vy_mm_s"]) / 1000.0, abs=1e-6)
    assert nav.altitude_m == pytest.approx(float(row["altd_mm"]) / 1000.0, abs=1e-3)
    assert nav.state & 1 and (nav.ctrl_state >> 16) == 3     # motors on, altitude read: flying
    first = [m for m in LinkCore(config.Settings()).on_navdata(rec.inbound[0].data, 0.0) if isinstance(m, Navdata)][0]
    assert not first.state & 1                               # on the ground, motors off


def test_mocap_gaps_are_not_poses(flight):
    # mocap_optitrack repeats the last pose while the body is not tracked: those rows are dropped
    assert np.all(np.any(np.diff(np.c_[flight.mocap_p, flight.mocap_q], axis=0) != 0, axis=1))
    al = fi.MocapAlignment.fit(flight)
    v = fi.mocap_at(flight, flight.t, al.velocity(fi.mocap_velocity(flight.mocap_t, flight.mocap_p))[:, :2])
    air = (flight.t > flight.t_airborne) & np.all(np.isfinite(v), axis=1)
    v_nav = fi.navdata_world_velocity(flight.vx_m_s, flight.vy_m_s, flight.yaw_deg)[air]
    # aligned: the navdata velocities point where the mocap's do
    cos = np.sum(v_nav * v[air], axis=1) / (np.linalg.norm(v_nav, axis=1) * np.linalg.norm(v[air], axis=1) + 1e-9)
    fast = np.linalg.norm(v[air], axis=1) > 0.3
    assert np.median(cos[fast]) > 0.9


@pytest.fixture(scope="module")
def ekf_result(flight_dir):
    return ekf_real.run(flight_dir, t_from=SLICE_S[0], t_to=SLICE_S[1])


def test_navdata_only_ekf_against_mocap_and_dead_reckoning(ekf_result):
    ekf = ekf_result["tracks"]["EKF (navdata only)"]
    dr = ekf_result["tracks"]["dead reckoning"]
    odo = ekf_result["tracks"]["ardrone_autonomy odometry"]
    # measured on this slice: EKF and dead reckoning 0.20 m after 10 s airborne (navdata only, the
    # EKF has nothing to correct the flow with), ardrone_autonomy's odometry 1.6 m
    assert ekf["drift_after_10s_m"] < 0.35
    assert ekf["drift_after_10s_m"] <= 1.05 * dr["drift_after_10s_m"]
    assert odo["drift_after_10s_m"] > 2.0 * ekf["drift_after_10s_m"]
    assert ekf["velocity_rmse_m_s"] < 0.2 and ekf["height_rmse_m"] < 0.05


def test_a_firmware_yaw_rebase_at_take_off_does_not_turn_the_world(flight, tmp_path):
    """The real firmware may re-base its yaw at take-off: +30 deg from then on must move the EKF's
    yaw offset, not rotate its velocities (dead reckoning on the raw yaw would turn)."""
    settings = config.Settings()
    shifted = fi.read_flight(flight.directory).slice(*SLICE_S)
    shifted.yaw_deg = np.where(shifted.t >= shifted.t_airborne, (shifted.yaw_deg + 30.0 + 180.0) % 360.0 - 180.0,
                               shifted.yaw_deg)
    tracks = []
    for f, name in ((flight, "a.mcap"), (shifted, "b.mcap")):
        fi.write_recording(f, tmp_path / name, settings)
        _, states, _ = ekf_real.replay_navdata(tmp_path / name, settings)
        tracks.append(np.array([[s.x, s.y] for s in states]))
    assert len(tracks[0]) == len(tracks[1])
    assert np.max(np.linalg.norm(tracks[0] - tracks[1], axis=1)) < 0.02


def test_bench_realism_has_the_same_keys_real_and_simulated(flight_dir, ardrone_data):
    real = realism.real_stats(flight_dir, ardrone_data / "video-pave64.bin")
    short = ((1.5, 0.0, 0.0, 0.0, 0.0), (1.0, 0.0, -0.3, 0.0, 0.5))
    sim = realism.sim_stats(realism.SCENES_DIR / "room.toml", config.Settings(), seed=1, script=short)
    keys = set(realism.STAT_KEYS)
    assert keys <= set(real) and keys <= set(sim)
    assert {k for k in real if not k.startswith("_")} == {k for k in sim if not k.startswith("_")}
    # the real capture decodes (17 frames) and is rich in corners
    assert real["_source"]["video_frames"] == 17 and real["fast20_per_frame"] > 50
    assert sim["_source"]["video_frames"] > 0 and sim["fast20_per_frame"] > 0
    assert 0.5 < real["velocity_scale"] < 1.0    # the real flow under-reads (docs/real-drone.md)

"""Typed, frozen settings loaded from a TOML file (the shipped default is
`etc/dronehold.toml`, inside the package as `dronehold/data/dronehold.toml`).

Every section is a frozen dataclass below; every field has a default, a type and
(where it has one) a range, declared with `setting(...)`. `load(path)` reads TOML
with `tomllib`, rejects unknown sections and keys, wrong types and out-of-range
values with a `ConfigError` naming the file, the key and what was expected, and
returns a `Settings`. Any key left out keeps its default, so a user's file only
needs what it changes. `dronehold config check [FILE]` validates a file and
prints the effective settings.

Units are in the key names (`_s`, `_m`, `_deg`, `_hz`, `_pct`) and converted at
the edge that needs another unit.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.resources
import os
import sys
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dronehold.errors import ConfigError

REPO_ROOT = Path(__file__).resolve().parent.parent
# The default configuration and the scenes are package data, so a wheel installed
# anywhere finds them (in the source tree they are symlinks to etc/, the copy
# operators start from). A regular install is a folder on disk, so the resource
# is a real path that scene files can resolve their textures against.
PACKAGE_DATA = Path(str(importlib.resources.files("dronehold") / "data"))
DEFAULT_CONFIG = PACKAGE_DATA / "dronehold.toml"
SCENES_DIR = PACKAGE_DATA / "scenes"


def scene_path(scene: str | os.PathLike) -> Path:
    """A scene file given as a path, or by the name of a shipped scene
    (`room`, `facade`, `corridor`: what `SCENES_DIR` holds)."""
    p = Path(scene).expanduser()
    if not p.exists() and p.parent == Path(".") and (SCENES_DIR / f"{p.stem}.toml").exists():
        return SCENES_DIR / f"{p.stem}.toml"
    return p


def setting(default: Any, *, min: float | None = None, max: float | None = None,
            choices: tuple | None = None, length: int | None = None, doc: str = "") -> Any:
    """A settings field: default plus the constraints the loader checks."""
    meta = {"min": min, "max": max, "choices": choices, "length": length, "doc": doc}
    if isinstance(default, (list, dict)):
        raise TypeError("use a tuple default for sequences")
    return field(default=default, metadata=meta)


# --------------------------------------------------------------------------- sections

@dataclass(frozen=True)
class DroneSettings:
    """Where the drone is and how its firmware is configured at connection."""
    host: str = setting("127.0.0.1", doc="drone address: 192.168.1.1 for a real drone, 127.0.0.1 for `dronehold sim`")
    at_port: int = setting(5556, min=1, max=65535, doc="UDP port for AT commands")
    navdata_port: int = setting(5554, min=1, max=65535, doc="UDP port for navdata")
    video_port: int = setting(5555, min=1, max=65535, doc="TCP port for PaVE/H.264 video")
    control_port: int = setting(5559, min=1, max=65535, doc="TCP port for config read-back")
    navdata_demo: bool = setting(False, doc="true: demo navdata at 15 Hz; false: full navdata at 200 Hz (the EKF wants >100 Hz)")
    video_fps: int = setting(30, choices=(15, 30), doc="front camera frame rate")
    euler_angle_max_rad: float = setting(0.21, min=0.05, max=0.52, doc="control:euler_angle_max, the tilt a PCMD of 1.0 asks for")
    control_vz_max_mm_s: float = setting(700.0, min=200.0, max=2000.0, doc="control:control_vz_max")
    control_yaw_rad_s: float = setting(1.75, min=0.7, max=6.11, doc="control:control_yaw")
    outdoor: bool = setting(False, doc="control:outdoor (firmware wind compensation)")


@dataclass(frozen=True)
class LinkSettings:
    """The client side of the AR.Drone 2 protocol."""
    send_period_s: float = setting(0.03, min=0.005, max=0.05, doc="AT send cadence; must stay under the drone's 50 ms watchdog")
    ack_timeout_s: float = setting(0.5, min=0.05, max=5.0, doc="how long to wait for the CONFIG ACK bit before resending")
    navdata_timeout_s: float = setting(0.5, min=0.05, max=10.0, doc="navdata silence after which the link restarts navdata")
    reconnect_s: float = setting(1.0, min=0.1, max=30.0, doc="pause before reconnecting a dropped video socket")
    video_threads: int = setting(1, min=1, max=4, doc="H.264 slice threads")
    command_stale_s: float = setting(0.25, min=0.05, max=2.0, doc="no Command for this long -> the link sends hover (PCMD flag 0)")
    emergency_max_sends: int = setting(10, min=1, max=100, doc="REF emergency bit held until navdata shows emergency, at most this many sends")
    send_early: bool = setting(True, doc="a new command (a PCMD the drone does not have yet) goes out at once, not at the next send slot")
    early_send_gap_s: float = setting(0.005, min=0.0, max=0.03, doc="an early send waits until this long after the previous AT datagram")


@dataclass(frozen=True)
class DelaySettings:
    """Latencies of the drone's paths, relative to the host clock at arrival.

    Measure them on your drone with `dronehold bench delays` or from a recording
    (README: "Measuring the delays")."""
    video_s: float = setting(0.125, min=0.0, max=1.0, doc="camera capture -> frame arrives at the link")
    navdata_s: float = setting(0.03, min=0.0, max=0.5, doc="navdata sample -> packet arrives at the link")
    control_s: float = setting(0.1, min=0.0, max=0.5, doc="command sent -> the drone acts on it")


@dataclass(frozen=True)
class CameraSettings:
    """AR.Drone 2 front camera at 640x360, plumb-bob (radial-tangential) model.

    Defaults: ardrone_autonomy's calibration. Override with `calib_file` (the
    format `dronehold calibrate` writes) or these keys."""
    width: int = setting(640, min=16, max=4096)
    height: int = setting(360, min=16, max=4096)
    fx: float = setting(569.883, min=1.0)
    fy: float = setting(568.007, min=1.0)
    cx: float = setting(331.403)
    cy: float = setting(135.879)
    k1: float = setting(-0.52663)
    k2: float = setting(0.27436)
    p1: float = setting(0.02114)
    p2: float = setting(-0.00639)
    k3: float = setting(0.0)
    offset_m: float = setting(0.2, min=0.0, max=1.0, doc="camera centre ahead of the body centre")
    calib_file: str = setting("", doc="optional calibration file; relative paths are relative to this config file")


@dataclass(frozen=True)
class EkfSettings:
    """Noise models of the 10-state EKF (see dronehold/ekf)."""
    predict_dt_s: float = setting(0.01, min=0.001, max=0.05, doc="largest prediction step")
    accel_sigma_xy: float = setting(8.0, min=0.01, doc="process noise, horizontal acceleration (m/s^2)")
    accel_sigma_z: float = setting(2.0, min=0.01, doc="process noise, vertical acceleration (m/s^2)")
    attitude_sigma_deg_s: float = setting(60.0, min=0.01, doc="process noise on roll/pitch rate")
    yaw_rate_sigma_deg_s2: float = setting(200.0, min=0.01, doc="process noise on yaw acceleration")
    nav_velocity_sigma_m_s: float = setting(0.4, min=0.001, doc="navdata body velocity noise while vision is good")
    nav_velocity_lost_sigma_m_s: float = setting(0.05, min=0.001, doc="navdata body velocity noise while vision is lost")
    nav_velocity_sigma_per_yaw_rate: float = setting(0.0, min=0.0, max=1.0, doc="navdata velocity noise added per rad/s of yaw rate (m/s per rad/s): the optical flow is worse in turns")
    flow_lever_arm_m: float = setting(0.0, min=-0.5, max=0.5, doc="where the AR.Drone 2's optical flow measures, ahead of the yaw axis (m, negative: behind): a yaw rate w (rad/s, clockwise) adds w * this to its rightward velocity; one real flight measured -0.09, off until a second confirms it (docs/real-drone.md)")
    nav_attitude_sigma_deg: float = setting(1.0, min=0.01)
    nav_yaw_sigma_deg: float = setting(2.0, min=0.01)
    nav_altitude_sigma_m: float = setting(0.03, min=0.001)
    floor_step_m: float = setting(0.12, min=0.02, max=1.0, doc="ultrasonic jump treated as a floor step, not motion")
    yaw_step_deg: float = setting(10.0, min=2.0, max=180.0, doc="navdata yaw jump (beyond the predicted turn) between two packets treated as the firmware re-basing its yaw (at take-off), not a turn")
    ultrasonic_min_m: float = setting(0.22, min=0.0, max=1.0, doc="ultrasonic readings below this (its minimum range, on the ground) are not fused")
    vision_xy_sigma_m: float = setting(0.03, min=0.001, doc="visual position noise at good tracking")
    vision_z_sigma_m: float = setting(0.03, min=0.001)
    vision_gate_sigma: float = setting(6.0, min=1.0, doc="Mahalanobis gate for visual poses")
    history_s: float = setting(1.0, min=0.2, max=5.0, doc="how far back a late measurement may be applied")
    scale_window_s: float = setting(2.0, min=0.5, max=10.0, doc="length of a visual/metric displacement pair")
    publish_hz: float = setting(400.0, min=10.0, max=400.0, doc="most State messages per second (navdata above this rate is fused, not all published)")
    model_c: tuple[float, ...] = setting((0.58, 17.5, 7.0, 24.0, 25.0, 90.0, 0.8, 0.6), length=8, doc="flight model c1..c8 (tum_ardrone, values used at run time)")
    nav_velocity_gate_m_s: float = setting(1.0, min=0.05, doc="navdata velocity this far from the prediction is a glitch, not fused")
    nav_velocity_unlocked_sigma_m_s: float = setting(3.0, min=0.001, doc="navdata body velocity noise while the optical flow has no lock (it misses most of the motion vision sees)")
    vision_yaw_sigma_deg: float = setting(3.0, min=0.01, doc="visual yaw noise at good tracking")
    vision_bad_factor: float = setting(3.0, min=1.0, doc="visual sigma multiplier while tracking is bad")
    vision_ref_points: int = setting(100, min=1, doc="points found at which the visual sigma is nominal (fewer: sigma * sqrt(ref / n))")
    vision_reanchor_after: int = setting(15, min=2, doc="consecutive consistent gated poses after which the filter re-anchors to vision")
    vision_reanchor_spread_m: float = setting(0.3, min=0.01, doc="those poses' residuals must agree within this spread")
    vision_timeout_s: float = setting(0.5, min=0.05, doc="no fused visual pose for this long: vision lost")
    command_timeout_s: float = setting(0.2, min=0.01, max=2.0, doc="a command older than this has no effect in the model")
    predict_ahead_dt_s: float = setting(0.025, min=0.001, max=0.1, doc="step of the prediction to now + control delay")
    scale_sigma_visual: float = setting(0.05, min=0.001, doc="noise of a horizontal visual displacement pair (map units)")
    scale_sigma_metric_m: float = setting(0.15, min=0.001, doc="noise of a horizontal navdata displacement pair (m)")
    scale_min_motion_m: float = setting(0.1, min=0.0, doc="horizontal pairs with less motion are ignored (the flow's bias drift outweighs them); vertical motion always counts")
    scale_prior_sigma: float = setting(0.3, min=0.01, max=10.0, doc="relative uncertainty of the initial scale 1.0 (the init move as the EKF measured it before the map)")
    scale_flow_scale_sigma: float = setting(0.05, min=0.0, max=1.0, doc="relative scale error of the optical flow: the horizontal channel's scale is never known better than this")
    scale_sigma_visual_z: float = setting(0.005, min=0.0001, doc="noise of a visual height node (map units): with scale_sigma_sonar_m, the vertical fit's noise ratio")
    scale_sigma_sonar_m: float = setting(0.005, min=0.0001, doc="noise of an ultrasonic height node (m); the vertical fit measures the actual noise from its residuals, never less than this")
    scale_vertical_window_s: float = setting(60.0, min=2.0, max=300.0, doc="visual and sonar heights of this many last seconds make the vertical scale fit (long enough to remember the scale manoeuvre through a hover)")
    scale_correlation_s: float = setting(1.0, min=0.01, max=30.0, doc="errors of height nodes closer than this are correlated (map error at one spot, flow lag): they count as one in the uncertainty")
    scale_rate: float = setting(0.5, min=0.01, max=10.0, doc="largest relative scale change per second applied to vision")
    flow_unverified_drift_m_s: float = setting(0.4, min=0.0, max=5.0, doc="coasting without vision on an optical flow the flow check has not verified: the position sigma grows by this much per second (a dead flow hides the drift)")
    sonar_gate_m: float = setting(0.3, min=0.05, max=5.0, doc="a visual pose whose height disagrees with the sonar reference by more than this (+ its z noise and scale uncertainty) is rejected")
    sonar_follow_m_s: float = setting(0.05, min=0.0, max=1.0, doc="the sonar reference follows accepted visual heights at most this fast (floor slopes, scale converging)")
    sonar_reinit_after: int = setting(30, min=2, max=10000, doc="this many sonar-contradicting poses in a row: the map is wrong, an event suggests re-initialising it")
    ultrasonic_max_m: float = setting(6.0, min=0.5, max=20.0, doc="ultrasonic readings at or above this (its maximum range) are not compared with vision")


@dataclass(frozen=True)
class TrackerSettings:
    levels: int = setting(4, min=1, max=5)
    fast_thresholds: tuple[int, ...] = setting((10, 15, 15, 10), doc="FAST threshold per pyramid level")
    coarse_points: int = setting(50, min=0, max=200)
    coarse_radius_px: float = setting(30.0, min=2.0)
    fine_points: int = setting(1000, min=10, max=5000)
    fine_radius_px: float = setting(10.0, min=1.0)
    max_ssd_per_pixel: float = setting(500.0, min=1.0)
    quality_good: float = setting(0.3, min=0.0, max=1.0)
    quality_lost: float = setting(0.13, min=0.0, max=1.0)
    lost_frames_before_reloc: int = setting(3, min=1, max=100)
    adaptive_fine_radius: bool = setting(True, doc="shrink the fine search radius to the prior's recent error (full radius again when tracking is not good)")
    rotation_prior: bool = setting(True, doc="small-blurry-image rotation estimate (PTAM's): the prior after a lost frame, and a second try when the first prior does not track well (fast turns)")


@dataclass(frozen=True)
class MapperSettings:
    init_baseline_m: float = setting(0.1, min=0.01, max=2.0, doc="assumed translation between the two initial keyframes")
    auto_init: bool = setting(True, doc="choose the second initial keyframe by parallax")
    auto_keyframes: bool = setting(True, doc="add keyframes automatically (distance / quality rules)")
    keyframe_min_interval_s: float = setting(0.5, min=0.0)
    keyframe_distance_ratio: float = setting(0.075, min=0.0, doc="distance to nearest keyframe / scene depth")
    max_keyframes: int = setting(200, min=3)
    local_ba_keyframes: int = setting(5, min=2, max=50)
    ba_iterations: int = setting(20, min=1, max=200)
    ba_slice_units: int = setting(80000, min=1000, doc="work units (~0.25 us of CPU each) of global BA per mapper tick (mapper/ba.py)")
    map_file: str = setting("", doc="load this map at start and save to it at shutdown")
    scale_manoeuvre: bool = setting(False, doc="the first HOLD after a map initialisation starts with a climb and descent of scale_manoeuvre_m, so the sonar measures the map's vertical scale within seconds (off by default: in the simulated scenes the map's vertical scale differs from its horizontal one by 5-45 %, docs/scale.md)")
    scale_manoeuvre_m: float = setting(0.3, min=0.05, max=1.0, doc="height of the scale manoeuvre's climb")


@dataclass(frozen=True)
class ControlSettings:
    """PID position hold. `pid` is the `[control] pid = [P I D]` of the reference thesis (Škoda 2014); the
    per-axis keys override it for one axis each when non-empty."""
    pid: tuple[float, ...] = setting((1.5, 0.3, 0.8), length=3, doc="P, I, D for x and y (the thesis's key; the thesis used [0.5 0 0.5] on the latest state, these suit the predicted state: docs/controller.md)")
    pid_z: tuple[float, ...] = setting((0.6, 0.001, 0.1), length=3)
    pid_yaw: tuple[float, ...] = setting((0.05, 0.0, 0.0), length=3, doc="per degree")
    print_control: bool = setting(False, doc="print the controller's terms every step")
    max_tilt: float = setting(0.5, min=0.0, max=1.0, doc="|roll|, |pitch| command limit")
    max_gaz_up: float = setting(0.8, min=0.0, max=1.0)
    max_gaz_down: float = setting(0.25, min=0.0, max=1.0)
    max_yaw: float = setting(0.5, min=0.0, max=1.0)
    integral_limit: float = setting(0.2, min=0.0, max=1.0)
    goto_tolerance_m: float = setting(0.2, min=0.01)
    goto_tolerance_deg: float = setting(5.0, min=0.1)
    teleop_expiry_s: float = setting(0.3, min=0.05, max=2.0, doc="teleop input stops this long after its last repeat")
    teleop_tilt: float = setting(0.3, min=0.0, max=1.0)
    steer_on: str = setting("predicted", choices=("predicted", "state"), doc="predicted: steer on the delay-compensated PredictedState; state: on the latest State (the thesis's way)")
    command_period_s: float = setting(0.02, min=0.005, max=0.1, doc="shortest interval between two scheduled commands")
    command_on_vision: bool = setting(True, doc="also command at once on the first state after a new visual pose (false: only every command_period_s)")
    disturbance_observer: bool = setting(True, doc="HOLD/GOTO cancel the horizontal disturbance (wind, lean, trim) estimated from the EKF's velocity and the commanded tilt, learnt only while that velocity sees the world (a fresh visual pose, a flow not unlocked; docs/disturbance.md)")
    disturbance_bandwidth_rad_s: float = setting(5.0, min=0.1, max=20.0, doc="the observer's poles at -w: it lags a changing disturbance by ~2/w, so 2/w ~ the 0.26 s command-to-tilt lag (faster buys nothing the airframe can follow); the gusts' corner is 0.5 rad/s")
    disturbance_max_tilt: float = setting(0.3, min=0.0, max=1.0, doc="cap on the feed-forward tilt (PCMD fraction): max_tilt minus this is left to the PIDs (0.2 = ~0.42 m/s^2, three sigma of the wind profile's gust drag)")


@dataclass(frozen=True)
class FailsafeSettings:
    stale_state_s: float = setting(0.15, min=0.02, max=2.0, doc="no fresh state for this long -> hover command")
    vision_coast_s: float = setting(1.0, min=0.0, max=30.0, doc="vision lost in HOLD: hold on the filter for this long, then hover")
    dead_reckoning_s: float = setting(5.0, min=0.0, max=60.0, doc="HOLD/GOTO before vision was ever good (no map yet, e.g. the init move): navdata-only steering for this long, then hover")
    link_lost_s: float = setting(0.5, min=0.05, max=10.0, doc="navdata silent for this long -> link lost -> hover")
    link_lost_land_s: float = setting(5.0, min=0.5, max=120.0, doc="link lost for this long -> land")
    low_battery_pct: int = setting(15, min=0, max=100, doc="land below this battery level")
    stage_dead_s: float = setting(1.0, min=0.1, max=30.0, doc="no heartbeat for this long -> the stage is dead")
    max_position_sigma_m: float = setting(0.15, min=0.01, max=10.0, doc="HOLD/GOTO: the steering state's horizontal 1-sigma (EKF covariance) above this -> hover (PCMD flag 0) instead of steering on it")
    resume_position_sigma_m: float = setting(0.08, min=0.005, max=10.0, doc="... steering resumes once it is below this with vision usable again")
    resume_max_error_m: float = setting(0.15, min=0.01, max=10.0, doc="after a hover failsafe the PIDs see at most this horizontal error until back within it (a slow return, no lurch)")


@dataclass(frozen=True)
class ApplicationSettings:
    """The thesis's [application] keys."""
    replay_file: str = setting("replay123", doc="default recording name")
    print_navdata: bool = setting(False, doc="print every navdata packet received")
    slowdown_times: float = setting(2.0, min=0.01, max=100.0, doc="replay this many times slower than real time")
    no_interactive: bool = setting(False, doc="skip the start screen")


@dataclass(frozen=True)
class RuntimeSettings:
    """Processes and ZeroMQ endpoints of the daemon."""
    runtime_dir: str = setting("", doc="ipc sockets live here; empty = $RUNTIME_DIRECTORY or /tmp/dronehold-$UID")
    bus_endpoint: str = setting("", doc="stage bus; empty = ipc in runtime_dir; tcp://ADDR:PORT to let remote stages join")
    api_endpoint: str = setting("", doc="operator API (ROUTER); empty = ipc in runtime_dir")
    telemetry_endpoint: str = setting("", doc="telemetry (PUB); empty = ipc in runtime_dir")
    curve_keys_dir: str = setting("", doc="CURVE keys for tcp endpoints (dronehold keys); required for non-loopback binds")
    heartbeat_s: float = setting(0.2, min=0.01, max=5.0)
    restart_backoff_s: float = setting(0.1, min=0.0, max=60.0)
    restart_backoff_max_s: float = setting(10.0, min=0.0, max=600.0)
    telemetry_hz: float = setting(10.0, min=0.5, max=60.0)
    map_view_hz: float = setting(2.0, min=0.0, max=10.0, doc="map summaries for the TUI's map view at most this often (only when the map changed); 0 = none")
    map_view_points: int = setting(2000, min=0, max=20000, doc="map points in a map summary at most (a stable subset of a bigger map)")
    remote_stages: tuple[str, ...] = setting((), doc="stages the daemon does not start because they run on another host")
    stage_hung_s: float = setting(5.0, min=0.1, max=600.0, doc="a running stage silent this long is killed and restarted")
    land_timeout_s: float = setting(8.0, min=0.0, max=120.0, doc="on SIGTERM/SIGINT while flying: wait this long for the landing before stopping")
    checkpoint_dir: str = setting("", doc="restarted stages resume from checkpoints here (the mapper's map); the daemon sets it to runtime_dir/checkpoint; empty = none")


@dataclass(frozen=True)
class RecorderSettings:
    enabled: bool = setting(True)
    directory: str = setting("", doc="empty = $STATE_DIRECTORY/recordings or ./recordings")
    chunk_size: int = setting(65536, min=1024, max=64 * 1024 * 1024, doc="small chunks keep a crash's loss under a second")
    keep: int = setting(50, min=1, doc="keep this many recordings, delete the oldest")
    max_total_mb: float = setting(20000.0, min=1.0)
    truth_endpoint: str = setting("", doc="simulator runs only: record the Truth published on this endpoint ([sim] truth_endpoint, loopback); empty = no truth (dronehold demo sets it)")


@dataclass(frozen=True)
class SimSettings:
    """`dronehold sim`'s side channels (not part of the drone protocol; never fed to the pipeline): ground truth out,
    disturbances in; and its sensor model."""
    truth_endpoint: str = setting("", doc="ZeroMQ PUB for msgpack Truth messages (t on the host monotonic clock), e.g. tcp://127.0.0.1:5600; empty = off")
    truth_hz: float = setting(50.0, min=1.0, max=200.0, doc="Truth messages per second on truth_endpoint / --truth-file")
    disturb_endpoint: str = setting("", doc="ZeroMQ PULL for disturbances while flying (push, occlusion, navdata/video dropout, wind; JSON), loopback only, e.g. tcp://127.0.0.1:5601; empty = off")
    sensor_model: str = setting("synthetic", choices=("synthetic", "ardrone2"), doc="the simulated sensors' errors: synthetic (hand-set) or ardrone2 (fitted to a real AR.Drone 2 flight, docs/real-drone.md)")


@dataclass(frozen=True)
class TuiSettings:
    """The operator's terminal: `dronehold tui` and `dronehold teleop` (dronehold/tui)."""
    teleop_gaz: float = setting(0.5, min=0.0, max=1.0, doc="Q/Y (Z) climb and descend command while the key is held")
    teleop_yaw: float = setting(0.5, min=0.0, max=1.0, doc="E/R yaw command while the key is held")
    release_s: float = setting(0.3, min=0.05, max=2.0, doc="no key repeat for this long -> the client sends a zero teleop")
    no_telemetry_s: float = setting(1.0, min=0.2, max=30.0, doc="no telemetry for this long -> NO TELEMETRY / DISCONNECTED")
    request_timeout_s: float = setting(1.0, min=0.05, max=10.0, doc="API request timeout (teleop requests use release_s)")
    show_points: bool = setting(True, doc="overlay the tracked points on the camera view (key P toggles)")


@dataclass(frozen=True)
class Settings:
    drone: DroneSettings = field(default_factory=DroneSettings)
    link: LinkSettings = field(default_factory=LinkSettings)
    delays: DelaySettings = field(default_factory=DelaySettings)
    camera: CameraSettings = field(default_factory=CameraSettings)
    ekf: EkfSettings = field(default_factory=EkfSettings)
    tracker: TrackerSettings = field(default_factory=TrackerSettings)
    mapper: MapperSettings = field(default_factory=MapperSettings)
    control: ControlSettings = field(default_factory=ControlSettings)
    failsafe: FailsafeSettings = field(default_factory=FailsafeSettings)
    application: ApplicationSettings = field(default_factory=ApplicationSettings)
    runtime: RuntimeSettings = field(default_factory=RuntimeSettings)
    recorder: RecorderSettings = field(default_factory=RecorderSettings)
    sim: SimSettings = field(default_factory=SimSettings)
    tui: TuiSettings = field(default_factory=TuiSettings)
    source: str = field(default="<defaults>", compare=False)

    def replace(self, **sections: Any) -> "Settings":
        """A copy with whole sections or `section={key: value}` dicts replaced."""
        new = {}
        for name, value in sections.items():
            if isinstance(value, dict):
                value = _build_section(getattr(type(self), "__dataclass_fields__")[name].default_factory,
                                       name, {**dataclasses.asdict(getattr(self, name)), **value}, "<override>")
            new[name] = value
        return dataclasses.replace(self, **new)

    def to_dict(self) -> dict[str, dict[str, Any]]:
        return {f.name: dataclasses.asdict(getattr(self, f.name)) for f in dataclasses.fields(self) if f.name != "source"}


SECTIONS: dict[str, type] = {f.name: f.default_factory for f in dataclasses.fields(Settings) if f.name != "source"}


# --------------------------------------------------------------------------- loading

def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _check_value(where: str, key: str, tp: Any, value: Any, meta: dict) -> Any:
    origin = typing.get_origin(tp)
    if origin is tuple:
        item_tp = typing.get_args(tp)[0]
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: key '{key}' must be a list of {_type_name(item_tp)}, got {value!r}")
        items = tuple(_check_value(where, f"{key}[{i}]", item_tp, v, {}) for i, v in enumerate(value))
        if meta.get("length") is not None and len(items) != meta["length"]:
            raise ConfigError(f"{where}: key '{key}' must have {meta['length']} items, got {len(items)}")
        return items
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: key '{key}' must be true or false, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: key '{key}' must be a number, got {value!r}")
        value = float(value)
    elif tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: key '{key}' must be an integer, got {value!r}")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: key '{key}' must be a string, got {value!r}")
    if meta.get("min") is not None and value < meta["min"]:
        raise ConfigError(f"{where}: key '{key}' = {value!r} is below the minimum {meta['min']}")
    if meta.get("max") is not None and value > meta["max"]:
        raise ConfigError(f"{where}: key '{key}' = {value!r} is above the maximum {meta['max']}")
    if meta.get("choices") is not None and value not in meta["choices"]:
        raise ConfigError(f"{where}: key '{key}' = {value!r} is not one of {list(meta['choices'])}")
    return value


def _build_section(cls: type, name: str, raw: dict, where: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(raw) - set(fields))
    if unknown:
        raise ConfigError(f"{where}: unknown key '{name}.{unknown[0]}' (known keys: {', '.join(sorted(fields))})")
    values = {k: _check_value(where, f"{name}.{k}", hints[k], v, dict(fields[k].metadata)) for k, v in raw.items()}
    return cls(**values)


def from_dict(raw: dict, where: str = "<dict>") -> Settings:
    """Build settings from a parsed TOML document (dict of sections)."""
    unknown = sorted(set(raw) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{where}: unknown section [{unknown[0]}] (known sections: {', '.join(SECTIONS)})")
    sections = {}
    for name, cls in SECTIONS.items():
        body = raw.get(name, {})
        if not isinstance(body, dict):
            raise ConfigError(f"{where}: '{name}' must be a table [{name}]")
        sections[name] = _build_section(cls, name, body, where)
    settings = Settings(**sections, source=where)
    _check_cross(settings, where)
    return settings


def _check_cross(s: Settings, where: str) -> None:
    if s.tracker.quality_lost >= s.tracker.quality_good:
        raise ConfigError(f"{where}: tracker.quality_lost ({s.tracker.quality_lost}) must be below tracker.quality_good ({s.tracker.quality_good})")
    if len(s.tracker.fast_thresholds) < s.tracker.levels:
        raise ConfigError(f"{where}: tracker.fast_thresholds needs one value per level ({s.tracker.levels})")
    if s.failsafe.link_lost_land_s <= s.failsafe.link_lost_s:
        raise ConfigError(f"{where}: failsafe.link_lost_land_s must exceed failsafe.link_lost_s")


def load(path: str | os.PathLike | None = None) -> Settings:
    """Load settings from `path` (default: $DRONEHOLD_CONFIG or the shipped default).
    A missing default file means built-in defaults; a missing named file is an error."""
    explicit = path is not None or "DRONEHOLD_CONFIG" in os.environ
    p = Path(path if path is not None else os.environ.get("DRONEHOLD_CONFIG", DEFAULT_CONFIG))
    if not p.exists():
        if explicit:
            raise ConfigError(f"{p}: configuration file not found")
        return Settings()
    return from_dict(read_toml(p, "configuration file"), str(p))


def read_toml(path: str | os.PathLike, what: str) -> dict:
    """A TOML file as a dict; a missing, unreadable or malformed file is a
    ConfigError that names the file and what it was meant to be."""
    p = Path(path)
    try:
        return tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{p}: {what} not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{p}: cannot read {what}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None


def resolve_path(settings: Settings, value: str) -> Path:
    """A path from the config, relative to the config file's folder."""
    p = Path(value).expanduser()
    if p.is_absolute() or settings.source.startswith("<"):
        return p
    return Path(settings.source).parent / p


def render_toml(settings: Settings) -> str:
    """The effective settings as TOML text (what `config check` prints)."""
    def fmt(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (tuple, list)):
            return "[" + ", ".join(fmt(x) for x in v) + "]"
        return repr(v)
    out = [f"# effective settings from {settings.source}"]
    for name, body in settings.to_dict().items():
        out.append(f"\n[{name}]")
        out += [f"{k} = {fmt(v)}" for k, v in body.items()]
    return "\n".join(out) + "\n"


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold config", description="Validate a configuration file and print the effective settings.")
    sub = ap.add_subparsers(dest="action", required=True)
    chk = sub.add_parser("check", help="validate FILE (default: the shipped configuration) and print the effective settings")
    chk.add_argument("file", nargs="?", default=None)
    args = ap.parse_args(argv)
    try:
        settings = load(args.file)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 1
    sys.stdout.write(render_toml(settings))
    print(f"# ok: {settings.source}", file=sys.stderr)
    return 0

"""The lockstep simulated AR.Drone 2: physics, firmware, sensors, camera and the exact
bytes the real drone sends, on simulated time, with no sockets.

    drone = SimDrone.from_scene_file("etc/scenes/room.toml", settings, seed=1)
    drone.receive_navdata_init(t)             # a client sent the navdata init bytes
    drone.receive_at(datagram, t)             # one AT datagram (UDP 5556) arriving at t
    for out in drone.take_outgoing(t): ...    # navdata datagrams, PaVE records, config text due by t
    drone.truth()                              # true state now (benchmarks/tests only)

Time only moves forward, through `advance(t)` (each of the three calls above
advances first). Physics, firmware and sensors run at 200 Hz (5 ms steps). Every
path has its latency with jitter, drawn from the seeded generator and kept in
order: AT command -> effect 60-100 ms, navdata sample -> delivery 20-40 ms,
camera capture -> PaVE record delivered 100-150 ms. Navdata: bootstrap packets
(15 Hz) until `general:navdata_demo` is configured, then the demo option at 15 Hz
(every 13th sample) or, with navdata_demo FALSE, all options at 200 Hz. Video:
the `Renderer` image of the scene from the true camera pose at `video_fps`,
encoded by `VideoEncoder`, about 1 % of frames dropped at random. Disturbances
come from the scene file and from `push`, `occlude`, `set_wind`,
`navdata_dropout`, `video_dropout`. The same seed gives the same bytes.

`Outgoing.channel` is "navdata" (one UDP datagram), "video" (one PaVE record:
header + H.264 payload) or "control" (the TCP 5559 config text after AT*CTRL=4).
`sim.server` runs this on real sockets in real time; benchmarks and tests drive it
directly.
"""

from __future__ import annotations

import heapq
import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dronehold import messages
from dronehold.camera import camera_from_settings_or_file
from dronehold.config import Settings
from dronehold.errors import ProtocolError
from dronehold.geometry import R_BODY_FROM_CAM, T_world_from_cam
from dronehold.protocol import at, navdata
from dronehold.sim import physics
from dronehold.sim.firmware import Firmware
from dronehold.sim.physics import Body
from dronehold.sim.scene import Disturbance, Scene, Wind
from dronehold.sim.sensors import FLIGHT_MINUTES, SENSOR_MODELS, Reading, Sensors

log = logging.getLogger(__name__)

DT_S = physics.DT_S
DEMO_DECIMATION = 13                 # 200 Hz / 13 ≈ 15 Hz
COMMAND_LATENCY_S = (0.06, 0.10)
NAVDATA_LATENCY_S = (0.02, 0.04)
VIDEO_LATENCY_S = (0.10, 0.15)
CONTROL_LATENCY_S = (0.005, 0.02)
VIDEO_DROP_PROBABILITY = 0.01
PUSH_DURATION_S = 0.15               # a hand push lasts this long (constant force)
MAX_AT_DATAGRAM_BYTES = 4096         # anything bigger is counted as garbage without parsing
FRAME_TRUTH_KEEP = 600               # true camera poses kept per frame number (benchmarks score visual poses)


@dataclass(frozen=True)
class Outgoing:
    channel: str          # "navdata" | "video" | "control"
    t_deliver: float      # simulated time it reaches the client
    data: bytes


@dataclass(frozen=True)
class Truth:
    t: float
    position_m: np.ndarray        # (3,) world, body centre
    velocity_m_s: np.ndarray      # (3,) world
    roll: float                   # rad
    pitch: float
    yaw: float
    yaw_rate: float               # rad/s, clockwise positive
    ctrl_state: int               # (major << 16) | minor
    flying: bool
    battery_pct: float
    occluded: bool

    def to_message(self, seq: int = 0) -> messages.Truth:
        return messages.Truth(t=self.t, seq=seq, position_m=[float(x) for x in self.position_m],
                              velocity_m_s=[float(x) for x in self.velocity_m_s],
                              roll=self.roll, pitch=self.pitch, yaw=self.yaw, sim_t=self.t, flying=bool(self.flying))

    def to_dict(self) -> dict:
        return {"t": self.t, "x": float(self.position_m[0]), "y": float(self.position_m[1]),
                "z": float(self.position_m[2]), "vx": float(self.velocity_m_s[0]),
                "vy": float(self.velocity_m_s[1]), "vz": float(self.velocity_m_s[2]),
                "roll": self.roll, "pitch": self.pitch, "yaw": self.yaw, "yaw_rate": self.yaw_rate,
                "ctrl_state": self.ctrl_state, "flying": self.flying, "battery_pct": self.battery_pct,
                "occluded": self.occluded}


@dataclass
class SimCounters:
    datagrams: int = 0
    bad_datagrams: int = 0          # not AT text at all (binary, too big, not ASCII)
    bad_commands: int = 0           # malformed commands inside otherwise good datagrams
    navdata_inits: int = 0
    navdata_sent: int = 0
    navdata_dropped: int = 0
    video_frames: int = 0
    video_dropped: int = 0
    video_skipped_late: int = 0     # not rendered: the real-time server was behind the wall clock
    last_errors: list[str] = field(default_factory=list)

    def note(self, msg: str) -> None:
        self.last_errors.append(msg)
        del self.last_errors[:-20]


class SimDrone:
    def __init__(self, scene: Scene, settings: Settings, seed: int = 0, *, video: bool = True,
                 battery_pct: float = 90.0, video_fps: int | None = None,
                 flight_minutes: float = FLIGHT_MINUTES) -> None:
        self.scene = scene
        self.settings = settings
        self.seed = seed
        self._rng_latency = np.random.default_rng([seed, scene.seed, 1])
        self._rng_wind = np.random.default_rng([seed, scene.seed, 2])
        self._rng_video = np.random.default_rng([seed, scene.seed, 3])
        self.sensors = Sensors(scene, np.random.default_rng([seed, scene.seed, 4]), battery_pct,
                               SENSOR_MODELS[settings.sim.sensor_model], flight_minutes)
        self.firmware = Firmware(settings)
        self.counters = SimCounters()
        ground, _ = scene.floor_below(*scene.start_xy_m)
        self.body = Body(position_m=np.array([scene.start_xy_m[0], scene.start_xy_m[1], ground]),
                         yaw=math.radians(scene.start_yaw_deg))
        self._step = 0                       # physics steps taken; time = step * DT_S
        self._order = 0                      # tie-breaker for heaps
        self._commands: list = []            # heap of (t_effect, order, AtCommand)
        self._last_command_effect_t = 0.0
        self._outgoing: list = []            # heap of (t_deliver, order, Outgoing)
        self._last_delivery = {"navdata": 0.0, "video": 0.0, "control": 0.0}
        self._navdata_active = False
        self._nav_seq = 0
        self._sample = 0
        self._disturbances = list(scene.disturbances)
        self._dist_index = 0
        self._disturbances_dirty = False
        self._windows: dict[str, list[tuple[float, float]]] = {"occlusion": [], "navdata_dropout": [],
                                                               "video_dropout": []}
        self._pushes: list[tuple[float, np.ndarray]] = []     # (end time, acceleration) of pushes in progress
        self.wind = scene.wind
        self._gust = np.zeros(2)
        self.reading: Reading = self.sensors.sample(self.body, 0.0, False)
        self.video_enabled = video
        # real-time servers set wall_clock (seconds on the simulated time axis): a capture that is already
        # max_video_lag_s late is skipped, so physics and navdata keep real time on a slow machine.
        # None (lockstep) keeps the run deterministic.
        self.wall_clock = None
        self.max_video_lag_s = 0.1
        # real-time servers set render_async(job, t_capture) -> bool: run job() (render + encode, returns the
        # PaVE record) off the simulation thread and hand the record back through `deliver_video`; False
        # means still busy with the previous frame, and this one is skipped. None (lockstep): render inline.
        self.render_async = None
        self.camera = camera_from_settings_or_file(settings)
        self.video_fps = int(video_fps or settings.drone.video_fps)
        self._frame_number = 0
        # frame number (as stamped in the PaVE header) -> true T_world_from_cam of the rendered image;
        # the last FRAME_TRUTH_KEEP frames only (benchmarks look a visual pose's frame up within ~1 s)
        self.frame_truth: dict[int, np.ndarray] = {}
        self._next_capture_step = 0
        self._capture_origin_step = 0        # capture k happens at origin + k / fps
        self._captured_since_origin = 0
        self._was_video_dropout = False
        self._renderer = None
        self._encoder = None
        if video:
            self._make_camera()
        self._config_version = 0

    def _make_camera(self) -> None:
        # imported here: lockstep runs without video never load PyAV
        from dronehold.sim.render import Renderer
        from dronehold.sim.video import VideoEncoder
        self._renderer = Renderer(self.scene, self.camera)
        self._encoder = VideoEncoder(self.video_fps)

    def _apply_video_config(self) -> None:
        """video:codec_fps (15..30 on the real drone) changes the capture rate."""
        try:
            fps = int(self.firmware.config.get("video:codec_fps", self.video_fps))
        except ValueError:
            return
        if 1 <= fps <= 30 and fps != self.video_fps:
            self.video_fps = fps
            # restart the capture clock at the next step
            self._capture_origin_step, self._captured_since_origin = self._step + 1, 0
            self._next_capture_step = self._step + 1

    @classmethod
    def from_scene_file(cls, path: str | Path, settings: Settings, seed: int = 0, **kw) -> "SimDrone":
        return cls(Scene.load(path), settings, seed, **kw)

    @property
    def time(self) -> float:
        return self._step * DT_S

    # ------------------------------------------------------------------ inputs

    def _latency(self, channel: str, t: float, lo_hi: tuple[float, float]) -> float:
        """Delivery time t + jittered latency, never before the previous one on the channel."""
        t_out = max(t + float(self._rng_latency.uniform(*lo_hi)), self._last_delivery[channel])
        self._last_delivery[channel] = t_out
        return t_out

    def receive_at(self, datagram: bytes, t: float) -> None:
        """One AT datagram arriving at t. Garbage is logged and counted, never raised."""
        self.advance(t)
        c = self.counters
        c.datagrams += 1
        if len(datagram) > MAX_AT_DATAGRAM_BYTES:
            c.bad_datagrams += 1
            c.note(f"AT datagram of {len(datagram)} bytes dropped")
            log.warning("AT datagram of %d bytes dropped", len(datagram))
            return
        try:
            commands, errors = at.split_datagram(datagram)
        except ProtocolError as exc:
            c.bad_datagrams += 1
            c.note(str(exc))
            log.warning("bad AT datagram: %s", exc)
            return
        for exc in errors:
            c.bad_commands += 1
            c.note(str(exc))
            log.warning("bad AT command: %s", exc)
        if commands:
            t_eff = max(t + float(self._rng_latency.uniform(*COMMAND_LATENCY_S)), self._last_command_effect_t)
            self._last_command_effect_t = t_eff
            for cmd in commands:
                self._order += 1
                heapq.heappush(self._commands, (t_eff, self._order, cmd))

    def receive_navdata_init(self, t: float) -> None:
        """A client sent the navdata init bytes: start (or keep) sending navdata."""
        self.advance(t)
        self.counters.navdata_inits += 1
        self._navdata_active = True

    def take_outgoing(self, t: float) -> list[Outgoing]:
        self.advance(t)
        out = []
        while self._outgoing and self._outgoing[0][0] <= t + 1e-12:
            out.append(heapq.heappop(self._outgoing)[2])
        return out

    def next_event_time(self) -> float | None:
        """When the next queued outgoing item is due (for servers sleeping until then)."""
        return self._outgoing[0][0] if self._outgoing else None

    def _emit(self, channel: str, t_deliver: float, data: bytes) -> None:
        self._order += 1
        heapq.heappush(self._outgoing, (t_deliver, self._order, Outgoing(channel, t_deliver, data)))

    # ------------------------------------------------------------------ disturbances (programmatic)

    def _add(self, d: Disturbance) -> None:
        self._disturbances.append(d)
        self._disturbances_dirty = True

    def push(self, distance_m: float, direction_deg: float, t: float) -> None:
        """Push the drone horizontally at t towards heading direction_deg (clockwise from +y):
        a velocity impulse a level, uncontrolled drone would coast `distance_m` from."""
        self._add(Disturbance("push", t, distance_m=distance_m, direction_deg=direction_deg))

    def occlude(self, t1: float, t2: float) -> None:
        """Something covers the front camera from t1 to t2."""
        self._add(Disturbance("occlusion", t1, until_s=t2))

    def navdata_dropout(self, t1: float, t2: float) -> None:
        self._add(Disturbance("navdata_dropout", t1, until_s=t2))

    def video_dropout(self, t1: float, t2: float) -> None:
        self._add(Disturbance("video_dropout", t1, until_s=t2))

    def set_wind(self, mean_m_s=(0.0, 0.0), gust_sigma_m_s: float = 0.0, gust_tau_s: float = 2.0,
                 t: float | None = None) -> None:
        """Change the wind (world x, y, m/s) now or at simulated time t."""
        w = Wind((float(mean_m_s[0]), float(mean_m_s[1])), float(gust_sigma_m_s), float(gust_tau_s))
        if t is None or t <= self.time:
            self.wind = w
        else:
            self._add(Disturbance("wind", t, wind=w))

    def _in_window(self, kind: str, t: float) -> bool:
        return any(a <= t < b for a, b in self._windows[kind])

    def _run_disturbances(self, t: float) -> None:
        if self._disturbances_dirty:
            pending = sorted(self._disturbances[self._dist_index:], key=lambda d: d.t_s)
            self._disturbances[self._dist_index:] = pending
            self._disturbances_dirty = False
        while self._dist_index < len(self._disturbances) and self._disturbances[self._dist_index].t_s <= t:
            d = self._disturbances[self._dist_index]
            self._dist_index += 1
            if d.kind == "push":
                v0 = physics.push_speed_m_s(d.distance_m)
                a = math.radians(d.direction_deg)
                accel = np.array([math.sin(a), math.cos(a), 0.0]) * (v0 / PUSH_DURATION_S)
                self._pushes.append((t + PUSH_DURATION_S, accel))
                log.info("push %.2f m towards %.0f deg at %.2f s", d.distance_m, d.direction_deg, t)
            elif d.kind == "wind" and d.wind is not None:
                self.wind = d.wind
            elif d.kind in self._windows:
                self._windows[d.kind].append((d.t_s, d.until_s))

    def _wind_now(self) -> np.ndarray:
        w = self.wind
        if w.gust_sigma_m_s > 0:
            # Ornstein-Uhlenbeck gusts with std gust_sigma and correlation time gust_tau
            a = DT_S / w.gust_tau_s
            self._gust += -a * self._gust + w.gust_sigma_m_s * math.sqrt(2 * a) * self._rng_wind.standard_normal(2)
        else:
            self._gust[:] = 0.0
        return np.array([w.mean_m_s[0] + self._gust[0], w.mean_m_s[1] + self._gust[1], 0.0])

    # ------------------------------------------------------------------ simulation

    def advance(self, t: float) -> None:
        """Run physics, firmware, sensors, navdata and video up to simulated time t."""
        target = int(math.floor(t / DT_S + 1e-9))
        while self._step < target:
            self._tick()

    def _tick(self) -> None:
        self._step += 1
        t = self.time
        fw = self.firmware
        while self._commands and self._commands[0][0] <= t + 1e-12:
            fw.handle(heapq.heappop(self._commands)[2], t)
        if fw.ftrim_requests:
            self.sensors.ftrim()
            fw.ftrim_requests = 0
        if fw.calib_requests:
            self.sensors.calibrate_magnetometer()
            fw.calib_requests = 0
        while fw.config_dump_requests:
            fw.config_dump_requests -= 1
            self._emit("control", self._latency("control", t, CONTROL_LATENCY_S), fw.config_text())
        if fw.config_version != self._config_version:
            self._config_version = fw.config_version
            self._apply_video_config()
        self._run_disturbances(t)
        wind = self._wind_now()
        ground_z, _ = self.scene.floor_below(float(self.body.position_m[0]), float(self.body.position_m[1]))
        self.reading = self.sensors.sample(self.body, t, fw.airborne)
        act = fw.step(t, DT_S, self.body, self.reading, ground_z)
        extra = None
        if self._pushes:
            self._pushes = [(end, a) for end, a in self._pushes if end > t]
            if self._pushes:
                extra = sum(a for _, a in self._pushes)
        self.body.step(act, DT_S, wind, ground_z, extra)
        self._navdata(t)
        if self.video_enabled and self._step >= self._next_capture_step:
            self._capture(t)
            self._frame_number += 1
            self._captured_since_origin += 1
            self._next_capture_step = self._capture_origin_step + round(self._captured_since_origin / self.video_fps / DT_S)

    # ------------------------------------------------------------------ navdata

    def _navdata(self, t: float) -> None:
        self._sample += 1
        if not self._navdata_active:
            return
        fw = self.firmware
        bootstrap = not fw.navdata_configured
        demo = fw.navdata_demo
        if (bootstrap or demo) and self._sample % DEMO_DECIMATION:
            return
        self._nav_seq += 1
        if self._in_window("navdata_dropout", t):
            self.counters.navdata_dropped += 1
            return
        state = fw.state_word(t)
        if bootstrap:
            packet = navdata.bootstrap_packet(state, self._nav_seq)
        else:
            packet = self._navdata_packet(state, demo, t)
        self.counters.navdata_sent += 1
        self._emit("navdata", self._latency("navdata", t, NAVDATA_LATENCY_S), packet)

    def _navdata_packet(self, state: int, demo: bool, t: float) -> bytes:
        r, fw = self.reading, self.firmware
        theta, phi = math.degrees(r.pitch) * 1000.0, math.degrees(r.roll) * 1000.0
        psi = math.degrees(r.yaw) * 1000.0
        altitude_mm = int(round(r.altitude_m * 1000.0))
        vx, vy, vz = r.vx_fwd_m_s * 1000.0, r.vy_right_m_s * 1000.0, r.vz_m_s * 1000.0
        demo_payload = navdata.demo_option(fw.ctrl_state_word(), int(r.battery_pct), theta, phi, psi,
                                           altitude_mm, vx, vy, vz, self._frame_number)
        if demo:
            return navdata.build_packet(state, self._nav_seq, 1, [(navdata.Tag.DEMO, demo_payload)])
        b = self.body
        wind = self._gust + np.array(self.wind.mean_m_s)
        opts = navdata.full_mode_options(
            demo_payload,
            time=navdata.time_option(t),
            phys_measures=navdata.phys_measures_option(
                gyros_deg_s=(math.degrees(b.pitch_rate), math.degrees(b.roll_rate), -math.degrees(b.yaw_rate))),
            euler_angles=navdata.euler_angles_option(theta, phi),
            altitude=navdata.altitude_option(altitude_mm, vz),
            vision=navdata.vision_option(2 if r.flow_ok else 0, theta, phi, psi, altitude_mm, t, (vx, vy, vz)),
            watchdog=navdata.watchdog_option(0),
            magneto=navdata.magneto_option(math.degrees(r.yaw)),
            wind=navdata.wind_option(float(np.linalg.norm(wind)),
                                     math.degrees(math.atan2(wind[0], wind[1]))),
        )
        return navdata.build_packet(state, self._nav_seq, 1, opts)

    # ------------------------------------------------------------------ video

    def truth_camera_pose(self) -> np.ndarray:
        b = self.body
        return T_world_from_cam(b.position_m, b.roll, b.pitch, b.yaw, self.settings.camera.offset_m)

    def _note_frame_truth(self) -> np.ndarray:
        """The true camera pose of the frame being captured now, kept under its frame number."""
        pose = self.truth_camera_pose()
        self.frame_truth[self._frame_number] = pose
        while len(self.frame_truth) > FRAME_TRUTH_KEEP:
            del self.frame_truth[next(iter(self.frame_truth))]      # insertion order = oldest first
        return pose

    def _capture(self, t: float) -> None:
        if self.wall_clock is not None and self.wall_clock() - t > self.max_video_lag_s:
            # the real-time server is behind the wall clock: drop frames rather than fall further behind
            self.counters.video_skipped_late += 1
            return
        dropout = self._in_window("video_dropout", t)
        if dropout or self._rng_video.random() < VIDEO_DROP_PROBABILITY:
            self.counters.video_dropped += 1
            self._was_video_dropout = self._was_video_dropout or dropout
            return
        if self._renderer is None:
            self._make_camera()
        b = self.body
        w_body = np.array([b.pitch_rate, b.roll_rate, -b.yaw_rate])
        w_cam = R_BODY_FROM_CAM.T @ w_body
        occluded = self._in_window("occlusion", t)
        if self.render_async is not None:
            self._capture_async(t, w_cam, occluded)
            return
        pose = self._note_frame_truth()
        img = self._renderer.render(pose, w_cam, occluded=occluded,
                                    noise_seed=int(self._rng_video.integers(1 << 31)))
        if self._was_video_dropout:
            self._encoder.force_idr()
            self._was_video_dropout = False
        record = self._encoder.encode(img, self._frame_number, int(round(t * 1000.0)))
        self.counters.video_frames += 1
        self._emit("video", self._latency("video", t, VIDEO_LATENCY_S), record)

    def _capture_async(self, t: float, w_cam: np.ndarray, occluded: bool) -> None:
        # everything the frame needs is taken now, on the simulation thread; the job touches only the
        # renderer and the encoder, which nothing else uses while render_async is set
        pose, seed = self._note_frame_truth(), int(self._rng_video.integers(1 << 31))
        frame_number, t_ms, idr = self._frame_number, int(round(t * 1000.0)), self._was_video_dropout
        renderer, encoder = self._renderer, self._encoder

        def job() -> bytes:
            img = renderer.render(pose, w_cam, occluded=occluded, noise_seed=seed)
            if idr:
                encoder.force_idr()
            return encoder.encode(img, frame_number, t_ms)
        if not self.render_async(job, t):
            self.counters.video_skipped_late += 1      # the previous frame is still being rendered
            return
        self._was_video_dropout = False

    def deliver_video(self, record: bytes, t_capture: float) -> None:
        """A record rendered by `render_async` for the capture at t_capture: queue it with the video
        latency (a record finished after that goes out at the next `take_outgoing`)."""
        self.counters.video_frames += 1
        self._emit("video", self._latency("video", t_capture, VIDEO_LATENCY_S), record)

    # ------------------------------------------------------------------ truth

    def truth(self) -> Truth:
        b, fw = self.body, self.firmware
        return Truth(self.time, b.position_m.copy(), b.velocity_m_s.copy(), b.roll, b.pitch, b.yaw, b.yaw_rate,
                     fw.ctrl_state_word(), fw.airborne, self.sensors.battery_pct,
                     self._in_window("occlusion", self.time))

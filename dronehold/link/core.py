"""The link's logic: the client side of the AR.Drone 2 protocol, without sockets
or a wall clock.

`LinkCore` turns drone bytes into typed messages and commands into AT
datagrams. Both runtimes drive it: the process runtime through
`dronehold.link.io.LinkIO` (real sockets, `time.monotonic()`), the lockstep
runtime directly with the simulator's clock. Every time it sees comes in as
an argument (`t_arrival`, `now`).

Inbound:
- `on_navdata(datagram, t_arrival)` -> `LinkBytes("navdata")` for the
  recorder, then a `Navdata` (SI units, degrees; t below) unless the packet is malformed, fails its checksum, is
  older than or equal to the last one (a jump back by more than
  `SEQUENCE_RESET_GAP` is a drone restart and is accepted), or is a bootstrap
  packet (state only: it feeds the config handshake and the watchdog).
- `on_video(tcp_bytes, t_arrival)` -> a `LinkBytes("video")` per PaVE record
  and a `Frame` per decoded image.

- `on_control(tcp_bytes, t_arrival)` -> `LinkBytes("control")` and, once the
  drone's whole configuration dump is in (TCP 5559, asked for with
  `AT*CTRL=4` after the handshake), a `config_verified` or `config_mismatch`
  Event (`dronehold.link.readback`): the handshake only proves the drone
  acknowledged each key, the dump shows it holds the value.

Problems are counted (`stats()`) and reported as `Event`s, at most one per
problem kind per second; never as exceptions.

Times. `Navdata.t` = arrival - delays.navdata_s; `Frame.t` = arrival -
delays.video_s: the estimated sample/capture time. Both arrivals are first
de-jittered with the drone's own clock (`dronehold.link.dejitter`): the PaVE
timestamp for frames, the time option for full-mode navdata (demo packets
carry no time: their raw arrival is used). The estimate keeps the drone's
sample spacing, equals the raw formula on average and is never after the
arrival.

Outbound, `datagrams_due(now)` (call it every `link.send_period_s`) returns
the AT datagrams to send now, each also queued as `LinkBytes("at")` for
`drain_outputs()`:
- an emergency REF first, when one is pending (bit 8 held until navdata
  shows the emergency bit, at most `link.emergency_max_sends` times: the
  firmware toggles emergency on the rising edge of bit 8);
- `AT*COMWDG` while the drone reports the com-watchdog bit;
- the startup configuration, one `AT*CONFIG` at a time with the handshake:
  send it, wait (<= `link.ack_timeout_s`, then resend) for the command-ACK
  bit in a navdata packet that arrived after the send, send `AT*CTRL=5`
  until the bit clears, then the next key (a key is given up after
  `CONFIG_MAX_TRIES` unanswered sends while navdata was arriving); `ready` once all are done. It
  starts when the first navdata arrives and restarts when the drone falls
  back to bootstrap;
- `AT*CTRL=4` once the handshake is done (resent every READBACK_RETRY_S while
  no dump arrives, READBACK_MAX_TRIES times, then reported unavailable);
- one-shot FTRIM / CALIB;
- REF with the flying level, and the current PCMD every time, so the drone's
  watchdog never fires. The PCMD is hover (flag 0) until a "move" Command
  arrives and whenever the newest Command is older than
  `link.command_stale_s`. A take-off while the drone is in emergency first
  sends REF with bit 8 (take-off bit low) until the emergency clears, so the
  take-off level that follows is a rising edge.

`on_message` returns the Events a command causes; `urgent` is set after an
emergency so the caller sends at once instead of at the next period. A Command
the drone does not have yet (a PCMD other than the one last sent, or `send_now`:
made on a fresh visual pose) sets `urgent` too when `link.send_early` is on, with
`urgent_gap_s` = `link.early_send_gap_s`: the IO sends at once but not sooner
than that after its previous send (an emergency has no gap). Between early
sends the 30 ms cadence still runs, so the drone's watchdog is fed as before.

Resume (a restarted link process, `resume`): the drone is the owner of the
session, so the core takes it over from the first navdata instead of starting
it again: no REF is sent before that packet (a REF with the take-off bit low
would land a flying drone); the flying level follows the packet's FLYING bit;
a drone past bootstrap keeps its configuration (no AT*CONFIG handshake, which
would reset the video encoder), and the read-back (CTRL 4) checks it: only
keys the dump contradicts are sent again. The AT sequence restarts at 1, which
the firmware takes as a reset of its counter.

Latency: `latency` (`dronehold.link.latency.LatencyMeter`) gets every navdata
message, every command at hand-off (`on_message` with `now`) and every command
when the first AT datagram carrying its PCMD goes out (`datagrams_due`).
"""

from __future__ import annotations

import logging
import math

from dronehold.config import Settings
from dronehold.errors import ProtocolError
from dronehold.link.dejitter import DroneClock
from dronehold.link.latency import LatencyMeter
from dronehold.link.readback import ConfigDump, compare
from dronehold.link.video import H264Decoder
from dronehold.messages import COMMAND_KINDS, Command, Frame, LinkBytes, Message, Navdata, OperatorRequest, event
from dronehold.protocol import at, navdata as nd, pave
from dronehold.stage import LinkStage, Resumed

log = logging.getLogger(__name__)

NAVDATA_INIT_BYTES = b"\x01\x00\x00\x00"   # the SDK's int32 1
SEQUENCE_RESET_GAP = 1000                  # a navdata sequence this far back is a drone restart, not a late packet
DEJITTER_WINDOW_S = 2.0                    # drone-time span of the capture-time offset window
EVENT_INTERVAL_S = 1.0                     # one Event per problem kind per second at most
CONFIG_MAX_TRIES = 5                       # CONFIG resends before giving up on a key
READBACK_RETRY_S = 2.0                     # ask for the config dump again after this long without one
READBACK_MAX_TRIES = 3                     # then report it unavailable (the flight does not depend on it)


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def _fmt(value: object) -> str:
    if isinstance(value, bool):
        return "TRUE" if value else "FALSE"
    if isinstance(value, float):
        return format(value, "g")
    return str(value)


class LinkCore(LinkStage):
    inputs = (Command, OperatorRequest)     # what the runtimes route to on_message

    def __init__(self, settings: Settings) -> None:
        super().__init__(settings)
        self._taking_over = False              # resumed: take the session over at the first navdata
        self._config_resumed = False           # the configuration was kept at a take-over (read-back pending)
        self.encoder = at.AtEncoder()
        self.framer = pave.PaveFramer()
        self.decoder = H264Decoder(settings.link.video_threads)
        self._outputs: list[Message] = []
        self._counts: dict[str, int] = {}
        self._event_last_t: dict[str, float] = {}
        self._now = 0.0                        # newest time seen (for Events outside a call that carries one)
        # navdata
        self._last_drone_seq: int | None = None
        self._state = 0                        # newest drone_state
        self._state_t = -math.inf              # arrival of the newest navdata
        self._seen_navdata = False
        # video
        self._video_clock = DroneClock(DEJITTER_WINDOW_S, wrap_s=2.0 ** 32 / 1000.0)    # PaVE ms, u32
        self._navdata_clock = DroneClock(DEJITTER_WINDOW_S, wrap_s=2048.0)              # 11 bits of seconds
        self._last_frame_number: int | None = None
        self._last_resyncs = 0
        # command
        self._flying = False                   # REF level
        self._pcmd: tuple[int, float, float, float, float] = (0, 0.0, 0.0, 0.0, 0.0)
        self._sent_pcmd: tuple[int, float, float, float, float] | None = None   # in the last AT datagram
        self._command_t: float | None = None   # when the newest Command arrived (None: not yet stamped)
        self._have_command = False
        self._stale = False
        self._emergency_sends_left = 0
        self._reset_sends_left = 0             # REF bit 8 sends to leave emergency before a take-off
        self._one_shots: list[str] = []        # "ftrim", "calib"
        self.urgent = False                    # something must go out now (emergency, a new command): the IO sends at once
        self.urgent_gap_s = 0.0                # ... but not sooner than this after its previous send (0: emergency)
        self.latency = LatencyMeter()
        self._unsent: Command | None = None    # the newest Command no AT datagram has carried yet
        # config handshake
        self._config_queue: list[tuple[str, str]] = []
        self._config_phase = "wait_navdata"    # wait_navdata | clear | send | wait_ack | ack | done
        self._config_sent_t = -math.inf
        self._config_tries = 0
        self._config_done: list[str] = []
        self._config_failed: list[str] = []
        # config read-back (TCP 5559) after the handshake
        self._dump = ConfigDump()
        self._readback = "off"                 # off | request | waiting | verified | mismatch | unavailable
        self._readback_t = -math.inf
        self._readback_tries = 0
        self._readback_mismatches: list[str] = []
        self._readback_missing: list[str] = []
        self._restart_config()

    # ------------------------------------------------------------------ helpers

    def _count(self, name: str, n: int = 1) -> None:
        self._counts[name] = self._counts.get(name, 0) + n

    def _event(self, t: float, name: str, text: str, *, severity: str = "warning", kind: str = "error",
               active: bool = True, rate_limited: bool = True) -> list[Message]:
        """An Event for a problem, at most one per name per EVENT_INTERVAL_S."""
        last = self._event_last_t.get(name)
        if rate_limited and last is not None and t - last < EVENT_INTERVAL_S:
            return []
        self._event_last_t[name] = t
        total = self._counts.get(name, 0)
        if total > 1:
            text = f"{text} ({total} so far)"
        (log.warning if severity in ("warning", "error", "critical") else log.info)("link %s: %s", name, text)
        return [event("link", t, name, text, kind=kind, severity=severity, active=active)]

    def _problem(self, t: float, name: str, text: str, severity: str = "warning") -> list[Message]:
        self._count(name)
        return self._event(t, name, text, severity=severity)

    # ------------------------------------------------------------------ navdata

    def navdata_init_bytes(self) -> bytes:
        """What to send to the drone's navdata port to (re)start the stream."""
        return NAVDATA_INIT_BYTES

    def on_navdata(self, data: bytes, t_arrival: float) -> list[Message]:
        self._now = max(self._now, t_arrival)
        out: list[Message] = [LinkBytes(t=t_arrival, channel="navdata", data=bytes(data))]
        self._count("navdata_packets")
        try:
            pkt = nd.parse(data)
        except ProtocolError as exc:
            return out + self._problem(t_arrival, "navdata_malformed", f"malformed navdata packet dropped: {exc}")
        if not pkt.checksum_ok:
            return out + self._problem(t_arrival, "navdata_checksum",
                                       f"navdata checksum mismatch (seq {pkt.sequence}), packet dropped")
        last = self._last_drone_seq
        if last is not None and pkt.sequence <= last:
            if last - pkt.sequence < SEQUENCE_RESET_GAP:
                name = "navdata_duplicate" if pkt.sequence == last else "navdata_old"
                self._count(name)
                return out
            out += self._problem(t_arrival, "navdata_seq_reset",
                                 f"navdata sequence went back from {last} to {pkt.sequence}: drone restarted", "info")
        elif last is not None and pkt.sequence > last + 1:
            self._count("navdata_lost", pkt.sequence - last - 1)
        self._last_drone_seq = pkt.sequence
        self._state = pkt.state
        self._state_t = t_arrival
        if not self._seen_navdata:
            self._seen_navdata = True
            out += self._event(t_arrival, "navdata_started", f"navdata arriving (state 0x{pkt.state:08x})",
                               severity="info", kind="info", rate_limited=False)
        if self._taking_over:
            out += self._take_over(pkt, t_arrival)
        if pkt.state & nd.StateBits.EMERGENCY and self._emergency_sends_left:
            self._emergency_sends_left = 0       # the drone took it: stop toggling
        if not pkt.state & nd.StateBits.EMERGENCY and self._reset_sends_left:
            self._reset_sends_left = 0           # emergency cleared: the take-off level goes out next
        if pkt.bootstrap:
            self._count("navdata_bootstrap")
            if self._config_phase == "done":
                out += self._problem(t_arrival, "navdata_bootstrap_again",
                                     "drone fell back to bootstrap navdata: configuring it again", "warning")
                self._restart_config()
            return out
        if pkt.demo is None:
            self._count("navdata_no_demo")
            return out
        msg = self._navdata_message(pkt, t_arrival)
        if msg is None:
            return out + self._problem(t_arrival, "navdata_malformed",
                                       f"navdata seq {pkt.sequence} has non-finite values, dropped")
        self._count("navdata_messages")
        self.latency.navdata(msg)
        return out + [msg]

    def _navdata_message(self, pkt: nd.NavdataPacket, t_arrival: float) -> Navdata | None:
        d = pkt.demo
        floats = (d.theta_mdeg, d.phi_mdeg, d.psi_mdeg, d.vx_mm_s, d.vy_mm_s, d.vz_mm_s)
        if not all(math.isfinite(v) for v in floats):
            return None
        heading = 0.0
        if pkt.magneto is not None and math.isfinite(pkt.magneto.heading_fusion_unwrapped_deg):
            heading = _wrap_deg(pkt.magneto.heading_fusion_unwrapped_deg)
        wind = 0.0
        if pkt.wind is not None and math.isfinite(pkt.wind.speed_m_s):
            wind = pkt.wind.speed_m_s
        demo_mode = bool(pkt.state & nd.StateBits.NAVDATA_DEMO) or pkt.tags == [nd.Tag.DEMO]
        arrival = t_arrival
        if pkt.drone_time_s is not None:
            arrival = min(t_arrival, self._navdata_clock.arrival(pkt.drone_time_s, t_arrival))
        return Navdata(t=arrival - self.settings.delays.navdata_s, t_arrival=t_arrival,
                       drone_seq=pkt.sequence, state=pkt.state, ctrl_state=d.ctrl_state,
                       battery_pct=max(0, min(100, d.battery_pct)),
                       roll_deg=d.phi_mdeg / 1000.0, pitch_deg=d.theta_mdeg / 1000.0,
                       yaw_deg=_wrap_deg(d.psi_mdeg / 1000.0), altitude_m=d.altitude_mm / 1000.0,
                       vx_m_s=d.vx_mm_s / 1000.0, vy_m_s=d.vy_mm_s / 1000.0, vz_m_s=d.vz_mm_s / 1000.0,
                       drone_time_s=pkt.drone_time_s or 0.0, demo=demo_mode, options=pkt.tags,
                       magneto_heading_deg=heading, wind_speed_m_s=wind)

    # -------------------------------------------------------------------- video

    def video_reconnected(self) -> None:
        """A new TCP connection: drop the partial record, wait for an IDR,
        restart the timestamp window."""
        self.framer.reset()
        self.decoder.reset()
        self._video_clock.reset()
        self._last_frame_number = None
        self._count("video_connections")

    def on_video(self, data: bytes, t_arrival: float) -> list[Message]:
        self._now = max(self._now, t_arrival)
        out: list[Message] = []
        self._count("video_bytes", len(data))
        records = self.framer.feed_raw(data)
        if self.framer.resyncs != self._last_resyncs:
            self._count("video_resyncs", self.framer.resyncs - self._last_resyncs)
            self._last_resyncs = self.framer.resyncs
            out += self._event(t_arrival, "video_resyncs",
                               f"video stream out of step: skipped to the next PaVE header "
                               f"({self.framer.discarded_bytes} bytes discarded so far)")
        for header, payload, raw_header in records:
            self._count("video_records")
            out.append(LinkBytes(t=t_arrival, channel="video", data=raw_header + payload))
            if self._last_frame_number is not None and header.frame_number > self._last_frame_number + 1:
                self._count("video_frames_lost", header.frame_number - self._last_frame_number - 1)
            self._last_frame_number = header.frame_number
            errors_before = self.decoder.decode_errors
            image = self.decoder.decode(header, payload)
            t_capture = min(t_arrival, self._video_clock.arrival(header.timestamp_ms / 1000.0, t_arrival)
                            - self.settings.delays.video_s)
            if image is None:
                if self.decoder.decode_errors != errors_before:
                    self._count("video_decode_errors")
                    out += self._event(t_arrival, "video_decode_errors",
                                       f"H.264 frame {header.frame_number} undecodable, skipped")
                continue
            h, w = image.shape
            self._count("video_frames")
            out.append(Frame(t=t_capture, t_arrival=t_arrival,
                             frame_number=header.frame_number, drone_timestamp_ms=header.timestamp_ms,
                             width=w, height=h, image=image.tobytes()))
        return out

    # ------------------------------------------------------------------ commands

    def on_message(self, msg: Message, now: float | None = None) -> list[Message]:
        """Take a Command or an emergency OperatorRequest; returns the Events
        it causes (a bad command, an emergency). `now` is when it reached the
        link (default: stamped at the next `datagrams_due`). Other messages
        are ignored. After an emergency `urgent` is set: send at once."""
        before = len(self._outputs)
        self._handle_message(msg, now)
        out = self._outputs[before:]
        del self._outputs[before:]
        return out

    def _handle_message(self, msg: Message, now: float | None) -> None:
        if now is not None:
            self._now = max(self._now, now)
        t = self._now if now is None else now
        if isinstance(msg, OperatorRequest):
            if msg.action == "emergency":
                self._emergency(t, f"operator request {msg.request_id or '?'} from {msg.client or '?'}")
            return
        if not isinstance(msg, Command):
            return
        if msg.kind not in COMMAND_KINDS:
            self._outputs += self._problem(t, "command_invalid", f"unknown command kind {msg.kind!r} ignored")
            return
        values = (msg.roll, msg.pitch, msg.gaz, msg.yaw)
        if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in values):
            self._outputs += self._problem(t, "command_invalid", f"non-finite {msg.kind} command values "
                                           f"{values!r}: hovering instead")
            self._pcmd = (0, 0.0, 0.0, 0.0, 0.0)
            return
        self._count("commands")
        self._have_command = True
        self._command_t = now
        if now is not None:
            self.latency.command(msg, now)
        if self._unsent is not None:
            self._count("commands_superseded")     # replaced before any datagram carried it
        self._unsent = msg
        if msg.kind == "move":
            self._pcmd = (at.PCMD_PROGRESSIVE, *(float(v) for v in values))
        elif msg.kind == "hover":
            self._pcmd = (0, 0.0, 0.0, 0.0, 0.0)
        elif msg.kind == "takeoff":
            self._flying = True
            self._pcmd = (0, 0.0, 0.0, 0.0, 0.0)
            if self._state & nd.StateBits.EMERGENCY and not self._emergency_sends_left:
                # the firmware ignores take-off while in emergency: toggle it off first
                self._reset_sends_left = self.settings.link.emergency_max_sends
                self._outputs += self._event(t, "emergency_reset", "take-off requested while in emergency: "
                                             "resetting the emergency first", severity="info", kind="info",
                                             rate_limited=False)
        elif msg.kind == "land":
            self._flying = False
            self._pcmd = (0, 0.0, 0.0, 0.0, 0.0)
        elif msg.kind == "emergency":
            self._emergency(t, msg.cause or f"command from {msg.mode}")
        elif msg.kind in ("ftrim", "calib"):
            self._one_shots.append(msg.kind)
        # a command the drone does not have yet goes out now, not at the next 30 ms slot
        # (the same PCMD again changes nothing on the drone: the cadence carries it)
        if (self.settings.link.send_early and not self.urgent and msg.kind != "emergency"
                and (msg.send_now or self._pcmd != self._sent_pcmd)):
            self.urgent = True
            self.urgent_gap_s = self.settings.link.early_send_gap_s

    def _emergency(self, t: float, why: str) -> None:
        self._flying = False
        self._pcmd = (0, 0.0, 0.0, 0.0, 0.0)
        self._reset_sends_left = 0
        self._count("emergencies")
        if self._state & nd.StateBits.EMERGENCY:
            # already cut: toggling bit 8 now would clear the emergency instead
            self._outputs += self._event(t, "emergency", f"emergency requested ({why}); the drone is already "
                                         "in emergency", severity="critical", kind="failsafe", rate_limited=False)
            return
        self._emergency_sends_left = self.settings.link.emergency_max_sends
        self.urgent = True
        self.urgent_gap_s = 0.0
        self._outputs += self._event(t, "emergency", f"EMERGENCY: motors cut ({why})", severity="critical",
                                     kind="failsafe", rate_limited=False)

    # --------------------------------------------------------------- resume

    def resume(self, snapshots: dict, now: float) -> Resumed:
        self._taking_over = True
        return Resumed("taking the drone session over at its first navdata (no take-off, no reconfiguration)")

    def _take_over(self, pkt: nd.NavdataPacket, t_arrival: float) -> list[Message]:
        """The first packet after a restart: keep what the drone is doing (see the module docstring)."""
        self._taking_over = False
        self._flying = bool(pkt.state & nd.StateBits.FLYING)
        kept = not pkt.bootstrap
        if kept:
            self._config_queue = []
            self._config_done = [k for k, _ in self._config_items()]
            self._config_phase = "done"
            self._readback, self._readback_tries = "request", 0
            self._config_resumed = True
        return self._event(t_arrival, "session_taken_over",
                           f"drone session taken over: {'flying' if self._flying else 'on the ground'}, "
                           + ("configuration kept (checked by its dump)" if kept else "bootstrap: configuring it"),
                           severity="info", kind="info", rate_limited=False)

    # --------------------------------------------------------------- config

    def _config_items(self) -> list[tuple[str, str]]:
        s = self.settings.drone
        items = [("general:navdata_demo", _fmt(s.navdata_demo))]
        if not s.navdata_demo:
            items.append(("general:navdata_options", _fmt(nd.FULL_MODE_OPTIONS_MASK)))
        items += [
            ("control:euler_angle_max", _fmt(s.euler_angle_max_rad)),
            ("control:control_vz_max", _fmt(s.control_vz_max_mm_s)),
            ("control:control_yaw", _fmt(s.control_yaw_rad_s)),
            ("control:outdoor", _fmt(s.outdoor)),
            ("video:video_channel", "0"),                       # front camera
            ("video:video_codec", _fmt(0x81)),                  # H.264 640x360
            ("video:codec_fps", _fmt(s.video_fps)),
            ("general:video_enable", "TRUE"),
        ]
        return items

    def _restart_config(self) -> None:
        self._config_queue = self._config_items()
        self._config_phase = "wait_navdata" if not self._seen_navdata else "clear"
        self._config_tries = 0
        self._config_done = []
        self._config_failed = []
        self._readback = "off"

    @property
    def ready(self) -> bool:
        """The startup configuration handshake has finished."""
        return self._config_phase == "done"

    def _config_step(self, now: float) -> list[str]:
        """AT commands of the config handshake for this send slot."""
        ack = bool(self._state & nd.StateBits.COMMAND_ACK)
        fresh = self._state_t > self._config_sent_t      # navdata that arrived after our last CONFIG
        timeout = self.settings.link.ack_timeout_s
        phase = self._config_phase
        if phase == "wait_navdata":
            if not self._seen_navdata:
                return []
            phase = "clear"
        if phase == "clear":
            # an ACK bit left over from before (another client, our previous run) must clear first
            if self._config_phase != "clear":
                self._config_phase = "clear"
                self._config_sent_t = now
            if ack and now - self._config_sent_t < timeout:
                return [self.encoder.ctrl(at.CTRL_ACK)]
            phase = "send"
        if phase == "wait_ack":
            if ack and fresh:
                phase = "ack"
                self._config_sent_t = now
            elif now - self._config_sent_t >= timeout:
                key = self._config_queue[0][0]
                if not fresh:
                    # no navdata since the send: the drone may never have heard it; a silent
                    # link must not use up the tries (resend, uncounted)
                    self._config_tries -= 1
                if self._config_tries >= CONFIG_MAX_TRIES:
                    self._config_failed.append(key)
                    self._config_queue.pop(0)
                    self._outputs += self._problem(now, "config_failed", f"drone never acknowledged {key}: "
                                                   f"gave up after {self._config_tries} tries", "error")
                    self._config_tries = 0
                else:
                    self._count("config_resends")
                phase = "send"
            else:
                self._config_phase = "wait_ack"
                return []
        if phase == "ack":
            if ack and now - self._config_sent_t < timeout:
                self._config_phase = "ack"
                return [self.encoder.ctrl(at.CTRL_ACK)]
            if ack:
                self._count("config_ack_stuck")
            self._config_done.append(self._config_queue.pop(0)[0])
            self._config_tries = 0
            phase = "send"
        if phase == "send":
            if not self._config_queue:
                if self._config_phase != "done":
                    self._config_phase = "done"
                    self._readback, self._readback_tries = "request", 0
                    self._outputs += self._event(now, "config_done", f"drone configured ({len(self._config_done)} "
                                                 f"keys, {len(self._config_failed)} failed)", severity="info", kind="info",
                                                 rate_limited=False)
                return []
            key, value = self._config_queue[0]
            self._config_tries += 1
            self._config_sent_t = now
            self._config_phase = "wait_ack"
            return [self.encoder.config(key, value)]
        return []

    # -------------------------------------------------------------- read-back

    def _readback_step(self, now: float) -> list[str]:
        """AT*CTRL=4 once the handshake is done, resent a few times while no dump arrives."""
        if self._readback not in ("request", "waiting"):
            return []
        if self._readback == "waiting" and now - self._readback_t < READBACK_RETRY_S:
            return []
        if self._readback_tries >= READBACK_MAX_TRIES:
            self._readback = "unavailable"
            self._outputs += self._event(now, "config_readback", "the drone sent no configuration dump on "
                                         f"TCP {self.settings.drone.control_port} after {self._readback_tries} "
                                         "requests: the configured values are acknowledged but not verified",
                                         severity="warning", rate_limited=False)
            return []
        self._readback, self._readback_t = "waiting", now
        self._readback_tries += 1
        return [self.encoder.ctrl(at.CTRL_GET_CONFIG)]

    def on_control(self, data: bytes, t_arrival: float) -> list[Message]:
        """Bytes from the control port (TCP 5559): a `LinkBytes("control")` for the recorder and,
        once a whole dump is in, an Event saying whether the drone holds the values the link sent."""
        self._now = max(self._now, t_arrival)
        out: list[Message] = [LinkBytes(t=t_arrival, channel="control", data=bytes(data))]
        self._count("control_bytes", len(data))
        reported = self._dump.feed(data)
        if reported is None:
            return out
        self._count("config_dumps")
        if self._readback in ("off", "request") or self._config_phase != "done":
            return out                  # a dump nobody asked for (another client's CTRL 4): nothing to check
        sent = [(k, v) for k, v in self._config_items() if k in self._config_done]
        self._readback_mismatches, self._readback_missing = compare(sent, reported)
        if self._readback_mismatches:
            self._readback = "mismatch"
            out += self._event(t_arrival, "config_mismatch", "the drone does not hold the configured values: "
                               + "; ".join(self._readback_mismatches), severity="error", rate_limited=False)
            if self._config_resumed:
                # a taken-over session: configure only what the drone does not hold
                wrong = {m.split(" ", 1)[0] for m in self._readback_mismatches}
                self._config_queue = [(k, v) for k, v in self._config_items() if k in wrong]
                self._config_done = [k for k in self._config_done if k not in wrong]
                self._config_phase, self._config_resumed = "clear", False
        else:
            self._readback = "verified"
            absent = f" ({len(self._readback_missing)} not in its dump: {', '.join(self._readback_missing)})" \
                if self._readback_missing else ""
            out += self._event(t_arrival, "config_verified", f"the drone's configuration dump confirms "
                               f"{len(sent) - len(self._readback_missing)} of {len(sent)} keys{absent}",
                               severity="info", kind="info", rate_limited=False)
        return out

    # ----------------------------------------------------------------- sending

    def datagrams_due(self, now: float) -> list[bytes]:
        """The AT datagrams to send at `now`; call every link.send_period_s."""
        self._now = max(self._now, now)
        self.urgent = False
        self.urgent_gap_s = 0.0
        commands: list[str] = []
        emergency = self._emergency_sends_left > 0
        resetting = not emergency and self._reset_sends_left > 0
        if emergency:
            self._emergency_sends_left -= 1
            commands.append(self.encoder.ref(takeoff=False, emergency=True))
        if self._state & nd.StateBits.COM_WATCHDOG:
            self._count("comwdg_sent")
            commands.append(self.encoder.comwdg())
        if self._config_phase != "done":
            commands += self._config_step(now)
        commands += self._readback_step(now)
        for shot in self._one_shots:
            commands.append(self.encoder.ftrim() if shot == "ftrim" else self.encoder.calib(0))
        self._one_shots.clear()
        if resetting:
            # bit 8 with the take-off bit low, so the take-off after it is a rising edge
            self._reset_sends_left -= 1
            commands.append(self.encoder.ref(takeoff=False, emergency=True))
        elif not emergency and not self._taking_over:
            # (taking over: no REF before the drone said whether it flies)
            commands.append(self.encoder.ref(takeoff=self._flying))
        if self._have_command and self._command_t is None:
            self._command_t = now
        stale = self._have_command and now - self._command_t > self.settings.link.command_stale_s
        if stale != self._stale:
            self._stale = stale
            if stale:
                self._count("command_stale")
            self._outputs += self._event(now, "command_stale",
                                         f"no command for {self.settings.link.command_stale_s:g} s: hovering"
                                         if stale else "commands resumed", severity="warning" if stale else "info",
                                         kind="failsafe", active=stale, rate_limited=False)
        flag, roll, pitch, gaz, yaw = (0, 0.0, 0.0, 0.0, 0.0) if stale else self._pcmd
        commands.append(self.encoder.pcmd(flag, roll, pitch, gaz, yaw))
        self._sent_pcmd = (flag, roll, pitch, gaz, yaw)
        if self._unsent is not None:
            self.latency.sent(self._unsent, now)
            self._unsent = None
        datagrams = at.pack_datagrams(commands)
        for d in datagrams:
            self._outputs.append(LinkBytes(t=now, channel="at", data=d))
        self._count("at_datagrams", len(datagrams))
        return datagrams

    # ------------------------------------------------------------------ outputs

    def drain_outputs(self) -> list[Message]:
        """LinkBytes of the AT datagrams sent and Events since the last call."""
        out, self._outputs = self._outputs, []
        return out

    def stats(self) -> dict:
        c = self._counts
        return {
            "navdata_packets": c.get("navdata_packets", 0),
            "navdata_messages": c.get("navdata_messages", 0),
            "navdata_malformed": c.get("navdata_malformed", 0),
            "navdata_checksum_errors": c.get("navdata_checksum", 0),
            "navdata_dropped_old": c.get("navdata_old", 0) + c.get("navdata_duplicate", 0),
            "navdata_lost": c.get("navdata_lost", 0),
            "navdata_bootstrap": c.get("navdata_bootstrap", 0),
            "navdata_seq_resets": c.get("navdata_seq_reset", 0),
            "drone_state": self._state,
            "video_bytes": c.get("video_bytes", 0),
            "video_records": c.get("video_records", 0),
            "video_resyncs": c.get("video_resyncs", 0),
            "video_frames": c.get("video_frames", 0),
            "video_decode_errors": c.get("video_decode_errors", 0),
            "video_skipped_before_idr": self.decoder.skipped_before_idr,
            "video_frames_lost": c.get("video_frames_lost", 0),
            "video_connections": c.get("video_connections", 0),
            "at_datagrams": c.get("at_datagrams", 0),
            "at_seq": self.encoder.next_seq - 1,
            "commands": c.get("commands", 0),
            "commands_superseded": c.get("commands_superseded", 0),
            "latency_ms": self.latency.summary(),
            "latency_samples_ms": self.latency.take_new(),     # since the previous call: the heartbeat's
            "commands_invalid": c.get("command_invalid", 0),
            "command_stale": self._stale,
            "comwdg_sent": c.get("comwdg_sent", 0),
            "emergencies": c.get("emergencies", 0),
            "emergency_resetting": self._reset_sends_left > 0,
            "flying_level": self._flying,
            "config_phase": self._config_phase,
            "config_done": list(self._config_done),
            "config_failed": list(self._config_failed),
            "config_pending": [k for k, _ in self._config_queue],
            "config_resends": c.get("config_resends", 0),
            "config_readback": self._readback,
            "config_mismatches": list(self._readback_mismatches),
            "config_dumps": c.get("config_dumps", 0),
            "ready": self.ready,
        }

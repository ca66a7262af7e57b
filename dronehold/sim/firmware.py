"""The simulated AR.Drone 2 firmware: AT command handling and the flight state machine.

    landed --REF take-off (rising edge, battery >= 20 %)--> taking off (climb to ~0.85 m)
      --> hovering (PCMD flag 0, or link lost) <--> flying (PCMD flag 1)
      --REF land--> landing --> landed;   REF emergency toggle (or a crash) --> emergency:
      motors off, falls; toggled back on the ground.

`Firmware.handle(cmd, t)` applies one parsed `dronehold.protocol.at.AtCommand`
(after the command latency, decided by `sim.core`): the sequence rule (a seq
not above the last is ignored, seq 1 resets), REF with or without the constant
bits, PCMD/PCMD_MAG (flag 0 = firmware hover), FTRIM (on the ground only), CALIB,
CONFIG (stored; sets the command-ACK state bit until CTRL 5), CTRL 4 (a config
dump is queued for TCP 5559), COMWDG. `Firmware.step(t, dt, reading)` returns
the `Actuation` for the airframe, using the sensors' own (noisy, biased) reading
for the hover and altitude loops. `state_word(t)` is the navdata drone_state.

Watchdogs: no command for > 50 ms sets state bit 30 (com watchdog); for more than
`general:com_watchdog` (2 s) the link counts as lost (bit 13): the firmware hovers,
and lands after `LINK_LOST_LAND_S`.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

from dronehold.config import Settings
from dronehold.errors import ProtocolError
from dronehold.protocol.at import (CTRL_ACK, CTRL_GET_CONFIG, PCMD_PROGRESSIVE, REF_EMERGENCY_BIT,
                                   REF_TAKEOFF_BIT, AtCommand)
from dronehold.protocol.navdata import CtrlState, StateBits
from dronehold.sim.physics import Actuation, Body
from dronehold.sim.sensors import Reading

log = logging.getLogger(__name__)

TAKEOFF_SPINUP_S = 0.6
TAKEOFF_ALTITUDE_M = 0.85
TAKEOFF_VZ_M_S = 0.7
LANDING_VZ_M_S = -0.55
HOVER_VELOCITY_GAIN_RAD_PER_M_S = 0.12   # the firmware's hover brakes on the optical flow
ALTITUDE_HOLD_GAIN_1_S = 1.5
COM_WATCHDOG_S = 0.05
LINK_LOST_LAND_S = 8.0                  # after the link is lost: hover this long, then land
MIN_TAKEOFF_BATTERY_PCT = 20.0
AUTO_LAND_BATTERY_PCT = 5.0
CRASH_TILT_RAD = 1.2


def default_config(settings: Settings) -> dict[str, str]:
    """The configuration keys the simulated drone serves on TCP 5559 (a subset of the real ~200)."""
    d = settings.drone
    return {
        "general:num_version_config": "1",
        "general:num_version_mb": "34",
        "general:num_version_soft": "2.4.8",
        "general:drone_serial": "SIMULATED0000",
        "general:navdata_demo": "TRUE",
        "general:navdata_options": "105971713",
        "general:com_watchdog": "2",
        "general:video_enable": "TRUE",
        "general:vision_enable": "TRUE",
        "general:vbat_min": "9000",
        "control:euler_angle_max": f"{d.euler_angle_max_rad:.6f}",
        "control:altitude_max": "3000",
        "control:altitude_min": "50",
        "control:control_vz_max": f"{d.control_vz_max_mm_s:.6f}",
        "control:control_yaw": f"{d.control_yaw_rad_s:.6f}",
        "control:outdoor": "TRUE" if d.outdoor else "FALSE",
        "control:flight_without_shell": "FALSE",
        "control:flying_mode": "0",
        "video:codec_fps": str(d.video_fps),
        "video:video_codec": "129",
        "video:video_channel": "0",
        "video:bitrate": "4000",
        "network:ssid_single_player": "ardrone2_sim",
        "custom:application_id": "00000000",
        "custom:profile_id": "00000000",
        "custom:session_id": "00000000",
    }


@dataclass
class Counters:
    commands: int = 0
    ignored_seq: int = 0
    bad_arguments: int = 0
    unknown_commands: int = 0
    refused_takeoffs: int = 0
    config_dumps: int = 0
    by_name: dict[str, int] = field(default_factory=dict)


class Firmware:
    def __init__(self, settings: Settings) -> None:
        self.config = default_config(settings)
        self.state = CtrlState.LANDED
        self.emergency = False
        self.navdata_configured = False     # bootstrap mode until general:navdata_demo is set
        self.ack_pending = False
        self.last_seq = 0
        self.last_command_t = -1e9
        self.ref_takeoff = False
        self.ref_emergency = False
        self.pcmd = (0, 0.0, 0.0, 0.0, 0.0)   # flag, roll, pitch, gaz, yaw in [-1, 1]
        self.config_dump_requests = 0
        self.config_version = 0             # bumped by every CONFIG (the core re-reads video:codec_fps)
        self.ftrim_requests = 0
        self.calib_requests = 0
        self.counters = Counters()
        self.state_t = 0.0                 # when the current state began
        self.hold_altitude_m: float | None = None
        self.takeoff_ground_m = 0.0
        self.low_battery = False

    # ------------------------------------------------------------------ config values

    def _cfg_float(self, key: str, default: float) -> float:
        try:
            return float(self.config.get(key, default))
        except ValueError:
            return default

    @property
    def navdata_demo(self) -> bool:
        return self.config.get("general:navdata_demo", "TRUE").upper() == "TRUE"

    @property
    def euler_angle_max_rad(self) -> float:
        return min(0.52, max(0.0, self._cfg_float("control:euler_angle_max", 0.21)))

    @property
    def vz_max_m_s(self) -> float:
        return min(2.0, max(0.2, self._cfg_float("control:control_vz_max", 700.0) / 1000.0))

    @property
    def yaw_rate_max_rad_s(self) -> float:
        return min(6.11, max(0.7, self._cfg_float("control:control_yaw", 1.75)))

    @property
    def com_watchdog_s(self) -> float:
        return max(0.1, self._cfg_float("general:com_watchdog", 2.0))

    @property
    def airborne(self) -> bool:
        return not self.emergency and self.state in (CtrlState.TAKING_OFF, CtrlState.HOVERING, CtrlState.FLYING,
                                                     CtrlState.LANDING)

    def ctrl_state_word(self) -> int:
        major = CtrlState.DEFAULT if self.emergency else self.state
        return int(major) << 16

    # ------------------------------------------------------------------ AT commands

    def handle(self, cmd: AtCommand, t: float) -> None:
        """Apply one command at simulated time t. Malformed arguments are counted and
        the command is dropped (ProtocolError from the parser's accessors)."""
        c = self.counters
        c.commands += 1
        c.by_name[cmd.name] = c.by_name.get(cmd.name, 0) + 1
        if cmd.seq == 1:
            self.last_seq = 0
        if cmd.seq <= self.last_seq:
            c.ignored_seq += 1
            return
        self.last_seq = cmd.seq
        self.last_command_t = t
        try:
            handler = getattr(self, f"_at_{cmd.name.lower()}", None)
            if handler is None:
                c.unknown_commands += 1
                return
            handler(cmd, t)
        except ProtocolError as exc:
            c.bad_arguments += 1
            log.debug("ignored %s: %s", cmd.name, exc)

    def _set_state(self, state: CtrlState, t: float) -> None:
        if state != self.state:
            log.debug("firmware %s -> %s at %.3f", self.state.name, state.name, t)
        self.state, self.state_t = state, t

    def _at_ref(self, cmd: AtCommand, t: float) -> None:
        bits = cmd.int_arg(0) & 0xFFFFFFFF
        takeoff, emergency = bool(bits & REF_TAKEOFF_BIT), bool(bits & REF_EMERGENCY_BIT)
        if emergency and not self.ref_emergency:
            self._toggle_emergency(t)
        self.ref_emergency = emergency
        if takeoff and not self.ref_takeoff and self.state == CtrlState.LANDED and not self.emergency:
            self._request_takeoff(t)
        elif not takeoff and self.state in (CtrlState.TAKING_OFF, CtrlState.HOVERING, CtrlState.FLYING):
            self._set_state(CtrlState.LANDING, t)
        self.ref_takeoff = takeoff

    def _toggle_emergency(self, t: float) -> None:
        if self.emergency:
            self.emergency = False
            self._set_state(CtrlState.LANDED, t)
        else:
            self.emergency = True

    def _request_takeoff(self, t: float) -> None:
        if self.low_battery:
            self.counters.refused_takeoffs += 1
            return
        self._set_state(CtrlState.TAKING_OFF, t)
        self.hold_altitude_m = None

    def _at_pcmd(self, cmd: AtCommand, t: float) -> None:
        flag = cmd.int_arg(0)
        values = [cmd.float_arg(i) for i in range(1, 5)]
        if any(not math.isfinite(v) for v in values):
            raise ProtocolError(f"AT*PCMD with a non-finite value {values}")
        self.pcmd = (flag, *(max(-1.0, min(1.0, v)) for v in values))

    _at_pcmd_mag = _at_pcmd

    def _at_ftrim(self, cmd: AtCommand, t: float) -> None:
        if self.state == CtrlState.LANDED and not self.emergency:
            self.ftrim_requests += 1

    def _at_calib(self, cmd: AtCommand, t: float) -> None:
        if self.airborne:
            self.calib_requests += 1

    def _at_config(self, cmd: AtCommand, t: float) -> None:
        key, value = cmd.str_arg(0), cmd.str_arg(1)
        if ":" not in key:
            raise ProtocolError(f"AT*CONFIG key {key!r} is not section:name")
        self.config[key] = value
        self.config_version += 1
        if key == "general:navdata_demo":
            self.navdata_configured = True
        self.ack_pending = True

    def _at_config_ids(self, cmd: AtCommand, t: float) -> None:
        for i, k in enumerate(("custom:session_id", "custom:profile_id", "custom:application_id")):
            if len(cmd.args) > i and isinstance(cmd.args[i], str):
                self.config[k] = cmd.args[i]

    def _at_ctrl(self, cmd: AtCommand, t: float) -> None:
        mode = cmd.int_arg(0)
        if mode == CTRL_ACK:
            self.ack_pending = False
        elif mode == CTRL_GET_CONFIG:
            self.config_dump_requests += 1
            self.counters.config_dumps += 1

    def _at_comwdg(self, cmd: AtCommand, t: float) -> None:
        pass   # any command feeds the watchdog; this one does nothing else

    def _at_led(self, cmd: AtCommand, t: float) -> None:
        pass

    _at_anim = _at_led

    def config_text(self) -> bytes:
        """What TCP 5559 sends after CTRL 4: `section:key = value` lines, NUL-terminated."""
        return ("".join(f"{k} = {v}\n" for k, v in self.config.items()) + "\0").encode("ascii", "replace")

    # ------------------------------------------------------------------ flight

    def link_silent_s(self, t: float) -> float:
        return t - self.last_command_t

    def state_word(self, t: float) -> int:
        s = (StateBits.VIDEO_ON | StateBits.VISION_ON | StateBits.ALTITUDE_CONTROL | StateBits.CAMERA_READY
             | StateBits.USB_READY | StateBits.PIC_VERSION_OK | StateBits.ATCODEC_THREAD_ON
             | StateBits.NAVDATA_THREAD_ON | StateBits.VIDEO_THREAD_ON | StateBits.ACQUISITION_THREAD_ON)
        if self.airborne:
            s |= StateBits.FLYING
        if self.ref_takeoff:
            s |= StateBits.USER_START
        if self.ack_pending:
            s |= StateBits.COMMAND_ACK
        if self.navdata_demo:
            s |= StateBits.NAVDATA_DEMO
        if not self.navdata_configured:
            s |= StateBits.NAVDATA_BOOTSTRAP
        if self.low_battery:
            s |= StateBits.LOW_BATTERY
        silent = self.link_silent_s(t)
        if silent > COM_WATCHDOG_S:
            s |= StateBits.COM_WATCHDOG
        if silent > self.com_watchdog_s:
            s |= StateBits.COM_LOST
        if self.emergency:
            s |= StateBits.EMERGENCY
        return int(s)

    def step(self, t: float, dt: float, body: Body, reading: Reading, ground_z_m: float) -> Actuation:
        self.low_battery = reading.battery_pct < MIN_TAKEOFF_BATTERY_PCT
        if not self.emergency and self.airborne and (abs(body.roll) > CRASH_TILT_RAD or abs(body.pitch) > CRASH_TILT_RAD):
            self.emergency = True
        if self.emergency:
            if body.on_ground:
                self.state = CtrlState.LANDED
            return Actuation(motors_on=False)
        height = float(body.position_m[2]) - ground_z_m
        altitude_est = float(body.position_m[2])   # the firmware's fused altitude (filters floor steps)
        silent = self.link_silent_s(t)
        if self.state in (CtrlState.HOVERING, CtrlState.FLYING):
            if silent > self.com_watchdog_s + LINK_LOST_LAND_S or reading.battery_pct < AUTO_LAND_BATTERY_PCT:
                self._set_state(CtrlState.LANDING, t)
        st = self.state
        if st == CtrlState.LANDED:
            return Actuation(motors_on=False)
        if st == CtrlState.TAKING_OFF:
            if t - self.state_t < TAKEOFF_SPINUP_S:
                self.takeoff_ground_m = ground_z_m
                return Actuation(motors_on=True, vz_cmd_m_s=0.0)
            if reading.altitude_m >= TAKEOFF_ALTITUDE_M - 0.03 and not body.on_ground:
                self.hold_altitude_m = self.takeoff_ground_m + TAKEOFF_ALTITUDE_M
                self._set_state(CtrlState.HOVERING, t)
            else:
                act = self._hover(reading)
                act.vz_cmd_m_s = TAKEOFF_VZ_M_S if reading.altitude_m < TAKEOFF_ALTITUDE_M - 0.15 else 0.3
                return act
        if self.state == CtrlState.LANDING:
            if body.on_ground and height < 0.02:
                self._set_state(CtrlState.LANDED, t)
                return Actuation(motors_on=False)
            act = self._hover(reading)
            act.vz_cmd_m_s = LANDING_VZ_M_S if height > 0.25 else 0.6 * LANDING_VZ_M_S
            return act
        # hovering / flying
        flag, roll, pitch, gaz, yaw = self.pcmd
        link_lost = silent > self.com_watchdog_s
        if link_lost or not (flag & PCMD_PROGRESSIVE):
            self._set_state(CtrlState.HOVERING, t)
            act = self._hover(reading)
            gaz = 0.0 if link_lost else gaz
            yaw = 0.0 if link_lost else yaw
        else:
            self._set_state(CtrlState.FLYING, t)
            m = self.euler_angle_max_rad
            act = Actuation(motors_on=True, roll_cmd_rad=roll * m, pitch_cmd_rad=pitch * m)
        act.yaw_rate_cmd_rad_s = yaw * self.yaw_rate_max_rad_s
        if abs(gaz) > 1e-3:
            act.vz_cmd_m_s = gaz * self.vz_max_m_s
            self.hold_altitude_m = None
        else:
            if self.hold_altitude_m is None:
                self.hold_altitude_m = altitude_est
            err = self.hold_altitude_m - altitude_est
            act.vz_cmd_m_s = max(-self.vz_max_m_s, min(self.vz_max_m_s, ALTITUDE_HOLD_GAIN_1_S * err))
        altitude_max_m = self._cfg_float("control:altitude_max", 3000.0) / 1000.0
        if height > altitude_max_m and act.vz_cmd_m_s > 0:
            act.vz_cmd_m_s = 0.0
        return act

    def _hover(self, reading: Reading) -> Actuation:
        """The firmware's own hover: brake on the measured optical-flow velocity.
        Forward speed -> nose up (positive pitch); speed to the right -> roll left."""
        k, m = HOVER_VELOCITY_GAIN_RAD_PER_M_S, self.euler_angle_max_rad
        pitch = max(-m, min(m, k * reading.vx_fwd_m_s))
        roll = max(-m, min(m, -k * reading.vy_right_m_s))
        return Actuation(motors_on=True, roll_cmd_rad=roll, pitch_cmd_rad=pitch)

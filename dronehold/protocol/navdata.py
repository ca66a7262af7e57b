"""Navdata (UDP 5554): the parser the link reads drone packets with, and the
builders the simulated drone writes them with.

A packet is `u32 0x55667788, u32 drone_state, u32 sequence, u32 vision_defined`
followed by options `u16 tag, u16 size (with its 4-byte header), payload`; the
last option is the checksum (tag 0xFFFF, size 8, the unsigned 32-bit sum of
every byte before it). Everything is little-endian.

`parse(data)` walks the options by size (a size below 4 or past the end is
rejected: it would loop or overrun), keeps every option's raw payload, fully
decodes the demo option and decodes the time, euler_angles, altitude, magneto
and wind options when present; the checksum is verified into `checksum_ok`
(a bad sum is reported, not raised: the caller counts and drops it). Anything
malformed raises `ProtocolError` and nothing else.

Units stay as on the wire here (milli-degrees, mm, mm/s); the link converts to
SI once, at the edge (`dronehold.link.core`). Wire conventions (what the
simulator must emit): theta = pitch, negative = nose down (as PCMD pitch);
phi = roll, positive = right side down; psi = yaw, clockwise positive; demo
vx forward, vy right, vz up, body frame.

Option sizes of the builders are those of a real firmware-2 full-mode packet
(`navdata-full.bin`): `OPTION_SIZES`. Fields a client reads are filled in;
the rest are zeros.
"""

from __future__ import annotations

import enum
import struct
from dataclasses import dataclass

import numpy as np

from dronehold.errors import ProtocolError

NAVDATA_HEADER = 0x55667788
HEADER_BYTES = 16
OPTION_HEADER_BYTES = 4
CHECKSUM_TAG = 0xFFFF
CHECKSUM_OPTION_BYTES = 8
BOOTSTRAP_PACKET_BYTES = HEADER_BYTES + CHECKSUM_OPTION_BYTES   # 24
DEMO_PACKET_BYTES = HEADER_BYTES + 148 + CHECKSUM_OPTION_BYTES  # 172
MAX_PACKET_BYTES = 65507       # a UDP payload


class StateBits(enum.IntFlag):
    """drone_state bits."""
    FLYING = 1 << 0
    VIDEO_ON = 1 << 1
    VISION_ON = 1 << 2
    CONTROL_ALGO = 1 << 3            # 0 euler-angle control, 1 angular-speed control
    ALTITUDE_CONTROL = 1 << 4
    USER_START = 1 << 5              # the start button (REF take-off bit) is on
    COMMAND_ACK = 1 << 6             # a CONFIG was received; clear with AT*CTRL=5
    CAMERA_READY = 1 << 7
    TRAVELLING = 1 << 8
    USB_READY = 1 << 9
    NAVDATA_DEMO = 1 << 10
    NAVDATA_BOOTSTRAP = 1 << 11      # no navdata options sent yet
    MOTOR_PROBLEM = 1 << 12
    COM_LOST = 1 << 13
    SOFTWARE_FAULT = 1 << 14
    LOW_BATTERY = 1 << 15
    USER_EMERGENCY_LANDING = 1 << 16
    TIMER_ELAPSED = 1 << 17
    MAGNETO_NEEDS_CALIBRATION = 1 << 18
    ANGLES_OUT_OF_RANGE = 1 << 19
    TOO_MUCH_WIND = 1 << 20
    ULTRASOUND_DEAF = 1 << 21
    CUTOUT_DETECTED = 1 << 22
    PIC_VERSION_OK = 1 << 23
    ATCODEC_THREAD_ON = 1 << 24
    NAVDATA_THREAD_ON = 1 << 25
    VIDEO_THREAD_ON = 1 << 26
    ACQUISITION_THREAD_ON = 1 << 27
    CONTROL_WATCHDOG = 1 << 28       # control loop late (> 5 ms)
    ADC_WATCHDOG = 1 << 29
    COM_WATCHDOG = 1 << 30           # no AT command for > 50 ms: send AT*COMWDG
    EMERGENCY = 1 << 31


def state_names(state: int) -> list[str]:
    """Names of the bits set in a drone_state word, lowest bit first."""
    return [b.name.lower() for b in StateBits if state & b.value]


class CtrlState(enum.IntEnum):
    """Major part of ctrl_state (ctrl_state >> 16)."""
    DEFAULT = 0
    INIT = 1
    LANDED = 2
    FLYING = 3
    HOVERING = 4
    TEST = 5
    TAKING_OFF = 6
    GOTO_FIX = 7
    LANDING = 8
    LOOPING = 9


def ctrl_state_name(ctrl_state: int) -> str:
    """'landed', 'flying', 'hovering', ... for a full ctrl_state word."""
    major = (int(ctrl_state) >> 16) & 0xFFFF
    try:
        return CtrlState(major).name.lower()
    except ValueError:
        return f"unknown({major})"


class Tag(enum.IntEnum):
    DEMO = 0
    TIME = 1
    RAW_MEASURES = 2
    PHYS_MEASURES = 3
    GYROS_OFFSETS = 4
    EULER_ANGLES = 5
    REFERENCES = 6
    TRIMS = 7
    RC_REFERENCES = 8
    PWM = 9
    ALTITUDE = 10
    VISION_RAW = 11
    VISION_OF = 12
    VISION = 13
    VISION_PERF = 14
    TRACKERS_SEND = 15
    VISION_DETECT = 16
    WATCHDOG = 17
    ADC_DATA_FRAME = 18
    VIDEO_STREAM = 19
    GAMES = 20
    PRESSURE_RAW = 21
    MAGNETO = 22
    WIND = 23
    KALMAN_PRESSURE = 24
    HDVIDEO_STREAM = 25
    WIFI = 26
    ZIMMU_3000 = 27
    CHECKSUM = 0xFFFF


def tag_name(tag: int) -> str:
    try:
        return Tag(tag).name.lower()
    except ValueError:
        return f"unknown({tag})"


# Option sizes (with the 4-byte option header) in a real full-mode packet.
OPTION_SIZES: dict[int, int] = {
    Tag.DEMO: 148, Tag.TIME: 8, Tag.RAW_MEASURES: 52, Tag.PHYS_MEASURES: 46, Tag.GYROS_OFFSETS: 16,
    Tag.EULER_ANGLES: 12, Tag.REFERENCES: 88, Tag.TRIMS: 16, Tag.RC_REFERENCES: 24, Tag.PWM: 76,
    Tag.ALTITUDE: 56, Tag.VISION_RAW: 16, Tag.VISION_OF: 44, Tag.VISION: 92, Tag.VISION_PERF: 108,
    Tag.TRACKERS_SEND: 364, Tag.VISION_DETECT: 328, Tag.WATCHDOG: 8, Tag.ADC_DATA_FRAME: 40,
    Tag.VIDEO_STREAM: 65, Tag.GAMES: 12, Tag.PRESSURE_RAW: 18, Tag.MAGNETO: 75, Tag.WIND: 56,
    Tag.KALMAN_PRESSURE: 72, Tag.HDVIDEO_STREAM: 32, Tag.WIFI: 8, Tag.ZIMMU_3000: 216,
}

# general:navdata_options mask the link asks for in full mode: what it reads.
FULL_MODE_OPTIONS_MASK = sum(1 << t for t in (Tag.DEMO, Tag.TIME, Tag.RAW_MEASURES, Tag.PHYS_MEASURES,
                                              Tag.EULER_ANGLES, Tag.ALTITUDE, Tag.VISION, Tag.WATCHDOG,
                                              Tag.MAGNETO, Tag.WIND))


# ------------------------------------------------------------------ decoded options

_DEMO = struct.Struct("<IIfffifffI")          # 40 bytes; 104 deprecated bytes follow
_TIME = struct.Struct("<I")
_EULER = struct.Struct("<ff")
_ALTITUDE = struct.Struct("<ifiiff3fI2fI")    # 52 bytes
_MAGNETO = struct.Struct("<3h3f3f3ffffBIfff")  # 71 bytes, packed
_WIND = struct.Struct("<ff ff 6f 3f")         # 52 bytes
_WATCHDOG = struct.Struct("<i")


@dataclass(frozen=True)
class DemoOption:
    ctrl_state: int            # (major << 16) | minor
    battery_pct: int
    theta_mdeg: float          # pitch
    phi_mdeg: float            # roll
    psi_mdeg: float            # yaw
    altitude_mm: int
    vx_mm_s: float
    vy_mm_s: float
    vz_mm_s: float
    num_frames: int


@dataclass(frozen=True)
class AltitudeOption:
    vision_mm: int             # fused altitude the firmware controls on
    vz_mm_s: float
    ref_mm: int                # altitude reference (target)
    raw_mm: int                # raw ultrasound
    obs_acc_z: float
    obs_alt_m: float
    obs_state: int
    est_state: int


@dataclass(frozen=True)
class MagnetoOption:
    mx: int                    # raw counts
    my: int
    mz: int
    raw: tuple[float, float, float]
    rectified: tuple[float, float, float]
    offset: tuple[float, float, float]
    heading_unwrapped_deg: float
    heading_gyro_unwrapped_deg: float
    heading_fusion_unwrapped_deg: float    # the firmware's fused heading
    calibration_ok: bool
    state: int
    radius: float
    error_mean: float
    error_var: float


@dataclass(frozen=True)
class WindOption:
    speed_m_s: float
    angle_deg: float
    compensation_theta: float
    compensation_phi: float
    state: tuple[float, ...]   # the firmware's 6-state wind estimator


def time_to_seconds(word: int) -> float:
    """The drone's time word: 11 bits of seconds above 21 bits of microseconds."""
    return (word >> 21) + (word & 0x1FFFFF) * 1e-6


def seconds_to_time(seconds: float) -> int:
    whole = int(seconds)
    micros = min(999_999, int(round((seconds - whole) * 1e6)))
    return ((whole & 0x7FF) << 21) | micros


def _need(tag: int, payload: bytes, st: struct.Struct) -> None:
    if len(payload) < st.size:
        raise ProtocolError(f"navdata option {tag_name(tag)}: {len(payload)} payload bytes, needs {st.size}")


def decode_demo(payload: bytes) -> DemoOption:
    _need(Tag.DEMO, payload, _DEMO)
    return DemoOption(*_DEMO.unpack_from(payload))


def decode_time(payload: bytes) -> float:
    """Drone time in seconds."""
    _need(Tag.TIME, payload, _TIME)
    return time_to_seconds(_TIME.unpack_from(payload)[0])


def decode_euler_angles(payload: bytes) -> tuple[float, float]:
    """(theta, phi) in milli-degrees from the accelerometers."""
    _need(Tag.EULER_ANGLES, payload, _EULER)
    return _EULER.unpack_from(payload)


def decode_altitude(payload: bytes) -> AltitudeOption:
    _need(Tag.ALTITUDE, payload, _ALTITUDE)
    v = _ALTITUDE.unpack_from(payload)
    return AltitudeOption(vision_mm=v[0], vz_mm_s=v[1], ref_mm=v[2], raw_mm=v[3], obs_acc_z=v[4],
                          obs_alt_m=v[5], obs_state=v[9], est_state=v[12])


def decode_magneto(payload: bytes) -> MagnetoOption:
    _need(Tag.MAGNETO, payload, _MAGNETO)
    v = _MAGNETO.unpack_from(payload)
    return MagnetoOption(mx=v[0], my=v[1], mz=v[2], raw=tuple(v[3:6]), rectified=tuple(v[6:9]),
                         offset=tuple(v[9:12]), heading_unwrapped_deg=v[12], heading_gyro_unwrapped_deg=v[13],
                         heading_fusion_unwrapped_deg=v[14], calibration_ok=bool(v[15]), state=v[16],
                         radius=v[17], error_mean=v[18], error_var=v[19])


def decode_wind(payload: bytes) -> WindOption:
    _need(Tag.WIND, payload, _WIND)
    v = _WIND.unpack_from(payload)
    return WindOption(speed_m_s=v[0], angle_deg=v[1], compensation_theta=v[2], compensation_phi=v[3],
                      state=tuple(v[4:10]))


def decode_watchdog(payload: bytes) -> int:
    _need(Tag.WATCHDOG, payload, _WATCHDOG)
    return _WATCHDOG.unpack_from(payload)[0]


# -------------------------------------------------------------------------- packet

@dataclass(frozen=True)
class NavdataPacket:
    state: int
    sequence: int
    vision_defined: int
    options: list[tuple[int, bytes]]       # (tag, payload without the option header), in order, checksum excluded
    checksum: int                          # the value the packet carries
    checksum_ok: bool
    demo: DemoOption | None = None
    drone_time_s: float | None = None
    euler_angles_mdeg: tuple[float, float] | None = None   # (theta, phi) from the accelerometers
    altitude: AltitudeOption | None = None
    magneto: MagnetoOption | None = None
    wind: WindOption | None = None
    watchdog: int | None = None
    size: int = 0                          # bytes in the datagram

    @property
    def bootstrap(self) -> bool:
        return bool(self.state & StateBits.NAVDATA_BOOTSTRAP)

    @property
    def tags(self) -> list[int]:
        return [t for t, _ in self.options]

    def option(self, tag: int) -> bytes | None:
        for t, payload in self.options:
            if t == tag:
                return payload
        return None

    def state_bits(self) -> list[str]:
        return state_names(self.state)


_DECODERS = {
    Tag.DEMO: ("demo", decode_demo),
    Tag.TIME: ("drone_time_s", decode_time),
    Tag.EULER_ANGLES: ("euler_angles_mdeg", decode_euler_angles),
    Tag.ALTITUDE: ("altitude", decode_altitude),
    Tag.MAGNETO: ("magneto", decode_magneto),
    Tag.WIND: ("wind", decode_wind),
    Tag.WATCHDOG: ("watchdog", decode_watchdog),
}


_OPTION_HEADER = struct.Struct("<HH")
_U32 = struct.Struct("<I")


def checksum_of(data: bytes) -> int:
    """Unsigned 32-bit sum of the bytes."""
    if len(data) < 256:
        return sum(data) & 0xFFFFFFFF
    return int(np.frombuffer(data, np.uint8).sum(dtype=np.uint64)) & 0xFFFFFFFF   # 10x faster on full packets


def parse(data: bytes) -> NavdataPacket:
    """One navdata datagram -> NavdataPacket; malformed bytes raise ProtocolError."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"navdata is bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) < HEADER_BYTES + CHECKSUM_OPTION_BYTES:
        raise ProtocolError(f"navdata packet of {len(data)} bytes is shorter than header + checksum (24)")
    if len(data) > MAX_PACKET_BYTES:
        raise ProtocolError(f"navdata packet of {len(data)} bytes is larger than a UDP datagram")
    header, state, sequence, vision_defined = struct.unpack_from("<4I", data)
    if header != NAVDATA_HEADER:
        raise ProtocolError(f"navdata header 0x{header:08x} is not 0x{NAVDATA_HEADER:08x}")
    options: list[tuple[int, bytes]] = []
    offset = HEADER_BYTES
    checksum = None
    n = len(data)          # once: a full packet has ~30 options and this loop runs 200 times a second
    while offset < n:
        if offset + OPTION_HEADER_BYTES > n:
            raise ProtocolError(f"navdata option header at byte {offset} runs past the end ({n})")
        tag, size = _OPTION_HEADER.unpack_from(data, offset)
        if size < OPTION_HEADER_BYTES:
            raise ProtocolError(f"navdata option {tag_name(tag)} at byte {offset} has size {size} (< 4)")
        end = offset + size
        if end > n:
            raise ProtocolError(f"navdata option {tag_name(tag)} at byte {offset} (size {size}) "
                                f"runs past the end ({n})")
        if tag == CHECKSUM_TAG:
            if size != CHECKSUM_OPTION_BYTES:
                raise ProtocolError(f"navdata checksum option has size {size}, not 8")
            if end != n:
                raise ProtocolError(f"{n - end} bytes follow the navdata checksum option")
            checksum = _U32.unpack_from(data, offset + OPTION_HEADER_BYTES)[0]
            break
        options.append((tag, data[offset + OPTION_HEADER_BYTES:end]))
        offset = end
    if checksum is None:
        raise ProtocolError("navdata packet has no checksum option")
    decoded: dict = {}
    for tag, payload in options:
        if tag in _DECODERS:
            name, fn = _DECODERS[tag]
            decoded.setdefault(name, fn(payload))     # a repeated tag: the first one counts
    return NavdataPacket(state=state, sequence=sequence, vision_defined=vision_defined, options=options,
                         checksum=checksum, checksum_ok=checksum == checksum_of(data[:offset]),
                         size=len(data), **decoded)


# ------------------------------------------------------------------ drone side

def _option_bytes(tag: int, payload: bytes) -> bytes:
    size = len(payload) + OPTION_HEADER_BYTES
    if not 0 <= tag <= 0xFFFF:
        raise ProtocolError(f"navdata option tag {tag} does not fit 16 bits")
    if size > 0xFFFF:
        raise ProtocolError(f"navdata option {tag_name(tag)} of {size} bytes does not fit a u16 size")
    return struct.pack("<HH", tag, size) + payload


def build_packet(state: int, sequence: int, vision_defined: int, options: list[tuple[int, bytes]]) -> bytes:
    """A navdata datagram: header, the options (tag, payload without the
    4-byte option header) in order, then the checksum option."""
    body = bytearray(struct.pack("<4I", NAVDATA_HEADER, state & 0xFFFFFFFF, sequence & 0xFFFFFFFF,
                                 vision_defined & 0xFFFFFFFF))
    for tag, payload in options:
        if tag == CHECKSUM_TAG:
            raise ProtocolError("build_packet appends the checksum option itself")
        body += _option_bytes(tag, bytes(payload))
    body += struct.pack("<HHI", CHECKSUM_TAG, CHECKSUM_OPTION_BYTES, checksum_of(body))
    return bytes(body)


def bootstrap_packet(state: int, sequence: int) -> bytes:
    """What the drone sends before the client configures navdata: the bootstrap
    bit set (added here), no options, checksum: 24 bytes."""
    return build_packet(state | StateBits.NAVDATA_BOOTSTRAP, sequence, 0, [])


def _padded(tag: int, payload: bytes) -> bytes:
    """Pad a payload with zeros to the real firmware's size for that option."""
    size = OPTION_SIZES[tag] - OPTION_HEADER_BYTES
    if len(payload) > size:
        raise ProtocolError(f"navdata option {tag_name(tag)} payload of {len(payload)} bytes exceeds {size}")
    return payload + bytes(size - len(payload))


def demo_option(ctrl_state: int, battery_pct: int, theta_mdeg: float, phi_mdeg: float, psi_mdeg: float,
                altitude_mm: int, vx: float, vy: float, vz: float, num_frames: int = 0) -> bytes:
    """Payload of the demo option (tag 0, 148 bytes with its header). vx, vy, vz in mm/s."""
    return _padded(Tag.DEMO, _DEMO.pack(ctrl_state & 0xFFFFFFFF, int(battery_pct), theta_mdeg, phi_mdeg, psi_mdeg,
                                        int(altitude_mm), vx, vy, vz, num_frames & 0xFFFFFFFF))


def time_option(drone_time_s: float) -> bytes:
    return _padded(Tag.TIME, _TIME.pack(seconds_to_time(drone_time_s)))


def raw_measures_option(accs: tuple[int, int, int] = (2048, 2048, 2560), gyros: tuple[int, int, int] = (0, 0, 0),
                        vbat_raw: int = 0, us_echo_mm: int = 0) -> bytes:
    """Raw sensor counts: accelerometers (u16), gyros (i16), battery ADC, ultrasound echo."""
    head = struct.pack("<3H3h2hI", *(a & 0xFFFF for a in accs), *gyros, 0, 0, vbat_raw & 0xFFFFFFFF)
    echo = struct.pack("<9H", 0, 0, 0, us_echo_mm & 0xFFFF, 0, 0, 0, 0, 0)
    return _padded(Tag.RAW_MEASURES, head + echo)


def phys_measures_option(accs_mg: tuple[float, float, float] = (0.0, 0.0, -1000.0),
                         gyros_deg_s: tuple[float, float, float] = (0.0, 0.0, 0.0),
                         temperature: float = 25.0) -> bytes:
    """Calibrated accelerometers (milli-g) and gyros (deg/s)."""
    return _padded(Tag.PHYS_MEASURES, struct.pack("<fH3f3f", temperature, 0, *accs_mg, *gyros_deg_s))


def euler_angles_option(theta_mdeg: float, phi_mdeg: float) -> bytes:
    return _padded(Tag.EULER_ANGLES, _EULER.pack(theta_mdeg, phi_mdeg))


def altitude_option(vision_mm: int, vz_mm_s: float = 0.0, ref_mm: int = 0, raw_mm: int | None = None) -> bytes:
    raw = vision_mm if raw_mm is None else raw_mm
    return _padded(Tag.ALTITUDE, _ALTITUDE.pack(int(vision_mm), vz_mm_s, int(ref_mm), int(raw),
                                                0.0, vision_mm / 1000.0, 0.0, 0.0, 0.0, 0, 0.0, 0.0, 0))


def vision_option(vision_state: int = 0, theta_capture_mdeg: float = 0.0, phi_capture_mdeg: float = 0.0,
                  psi_capture_mdeg: float = 0.0, altitude_capture_mm: int = 0, time_capture_s: float = 0.0,
                  body_v_mm_s: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> bytes:
    """The bottom-camera vision option: attitude and altitude when the picture
    was taken and the optical-flow body velocity."""
    payload = struct.pack("<Ii4fifffiI3f3fIIff", vision_state, 0, 0.0, 0.0, 0.0, 0.0, 1,
                          theta_capture_mdeg, phi_capture_mdeg, psi_capture_mdeg, int(altitude_capture_mm),
                          seconds_to_time(time_capture_s), *body_v_mm_s, 0.0, 0.0, 0.0, 0, 0, 0.0, 0.0)
    return _padded(Tag.VISION, payload)


def watchdog_option(count: int = 0) -> bytes:
    return _padded(Tag.WATCHDOG, _WATCHDOG.pack(int(count)))


def magneto_option(heading_deg: float, mx: int = 0, my: int = 0, mz: int = 0, calibration_ok: bool = True,
                   heading_raw_deg: float | None = None, heading_gyro_deg: float | None = None) -> bytes:
    """heading_deg is the fused (unwrapped) heading; the raw and gyro headings
    default to it."""
    raw = heading_deg if heading_raw_deg is None else heading_raw_deg
    gyro = heading_deg if heading_gyro_deg is None else heading_gyro_deg
    payload = _MAGNETO.pack(int(mx), int(my), int(mz), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
                            raw, gyro, heading_deg, 1 if calibration_ok else 0, 0, 0.0, 0.0, 0.0)
    return _padded(Tag.MAGNETO, payload)


def wind_option(speed_m_s: float, angle_deg: float = 0.0, compensation_theta: float = 0.0,
                compensation_phi: float = 0.0) -> bytes:
    return _padded(Tag.WIND, _WIND.pack(speed_m_s, angle_deg, compensation_theta, compensation_phi,
                                        *([0.0] * 6), 0.0, 0.0, 0.0))


def zero_option(tag: int) -> bytes:
    """An all-zero payload of the real size, for options nobody reads."""
    return bytes(OPTION_SIZES[tag] - OPTION_HEADER_BYTES)


def full_mode_options(demo: bytes, **payloads: bytes) -> list[tuple[int, bytes]]:
    """All 28 options in tag order, as a real full-mode packet carries them:
    the demo payload given, others from `payloads` by lower-case tag name
    (`time=time_option(...)`, `wind=...`), zeros for the rest."""
    unknown = set(payloads) - {t.name.lower() for t in Tag}
    if unknown:
        raise ProtocolError(f"unknown navdata option names: {sorted(unknown)}")
    out = [(int(Tag.DEMO), demo)]
    for tag in sorted(OPTION_SIZES):
        if tag == Tag.DEMO:
            continue
        out.append((int(tag), payloads.get(Tag(tag).name.lower(), zero_option(tag))))
    return out

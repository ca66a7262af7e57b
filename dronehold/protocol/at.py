"""AT commands (UDP 5556): the encoder the link sends with and the parser the
simulated drone reads with.

The link's `LinkCore` owns one `AtEncoder`; every method returns one command
string without its terminator (`AT*PCMD=5,1,0,-1097229926,0,0`), stamped with
the next sequence number (1, 2, 3, ...; the drone ignores a command whose seq
is not above the last one and treats seq 1 as a reset). `pack_datagrams` joins
commands, each terminated by CR, into datagrams of at most 1024 bytes (a
command never spans two datagrams).

The drone side (`dronehold.sim`) calls `parse_datagram(bytes)`, a lenient
parser: CR or LF terminators, several commands per datagram, quoted strings and
decimal integers as arguments, node `ar-drone`'s seq 0 accepted. Floats travel
as the signed int32 with the same IEEE-754 bits; `AtCommand.float_arg(i)`
turns one back. Anything that is not AT text raises `ProtocolError`, never
another exception.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field

from dronehold.errors import ProtocolError

MAX_DATAGRAM_BYTES = 1024

# AT*REF bits: bit 9 = take off / stay flying (0 = land), bit 8 = emergency
# toggle; bits 18, 20, 22, 24 and 28 are always set by the official SDK.
REF_TAKEOFF_BIT = 1 << 9
REF_EMERGENCY_BIT = 1 << 8
REF_CONSTANT_BITS = (1 << 18) | (1 << 20) | (1 << 22) | (1 << 24) | (1 << 28)   # 290717696
REF_LAND = REF_CONSTANT_BITS                                  # 290717696
REF_TAKEOFF = REF_CONSTANT_BITS | REF_TAKEOFF_BIT             # 290718208
REF_EMERGENCY = REF_CONSTANT_BITS | REF_EMERGENCY_BIT         # 290717952

# AT*PCMD flag bits
PCMD_PROGRESSIVE = 1 << 0      # use the four values (0 = let the firmware hover)
PCMD_COMBINED_YAW = 1 << 1
PCMD_ABSOLUTE = 1 << 2

# AT*CTRL modes
CTRL_ACK = 5                   # clear the command-ACK state bit after a CONFIG
CTRL_GET_CONFIG = 4            # send the configuration on TCP 5559


def float_to_int_bits(value: float) -> int:
    """The signed int32 with the same IEEE-754 single-precision bits as `value`
    (-0.3 -> -1097229926). -0.0 is sent as 0, as the SDK does."""
    value = float(value)
    if not math.isfinite(value):
        raise ProtocolError(f"AT float argument must be finite, got {value!r}")
    try:
        return struct.unpack("<i", struct.pack("<f", value + 0.0))[0]
    except OverflowError:
        raise ProtocolError(f"AT float argument {value!r} does not fit a 32-bit float") from None


def int_bits_to_float(bits: int) -> float:
    """Inverse of `float_to_int_bits`; accepts the signed or unsigned spelling."""
    if not -(1 << 31) <= bits < (1 << 32):
        raise ProtocolError(f"AT float argument {bits} is not a 32-bit value")
    return struct.unpack("<f", struct.pack("<I", bits & 0xFFFFFFFF))[0]


def _clamp_unit(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ProtocolError(f"PCMD {name} must be finite, got {value!r}")
    return min(1.0, max(-1.0, value))


def _quote(what: str, text: str) -> str:
    text = str(text)
    if '"' in text or "\r" in text or "\n" in text:
        raise ProtocolError(f"AT {what} {text!r} must not contain quotes or line breaks")
    return f'"{text}"'


class AtEncoder:
    """Builds AT command strings with a monotonically increasing sequence number.

    The first command gets seq 1 (which also tells the drone to reset its
    counter); `reset()` starts over at 1, e.g. after the link reconnects."""

    def __init__(self) -> None:
        self._next_seq = 1

    @property
    def next_seq(self) -> int:
        """The sequence number the next command will carry."""
        return self._next_seq

    def reset(self) -> None:
        self._next_seq = 1

    def _cmd(self, name: str, *args: object) -> str:
        seq = self._next_seq
        self._next_seq += 1
        parts = [str(seq)] + [str(a) for a in args]
        return f"AT*{name}=" + ",".join(parts)

    def ref(self, takeoff: bool, emergency: bool = False) -> str:
        """AT*REF: takeoff=True keeps/gets the drone flying, False lands it;
        emergency sets the toggle bit (send it a few times, then clear it)."""
        bits = REF_CONSTANT_BITS
        if takeoff:
            bits |= REF_TAKEOFF_BIT
        if emergency:
            bits |= REF_EMERGENCY_BIT
        return self._cmd("REF", bits)

    def pcmd(self, flag: int, roll: float, pitch: float, gaz: float, yaw: float) -> str:
        """AT*PCMD: values are fractions of the configured maxima, clamped to
        [-1, 1]. Without the progressive bit (flag 0) the firmware hovers and
        the values are meaningless, so they are sent as zeros."""
        flag = int(flag)
        if not 0 <= flag <= 7:
            raise ProtocolError(f"PCMD flag must be 0..7, got {flag}")
        values = [_clamp_unit(n, v) for n, v in (("roll", roll), ("pitch", pitch), ("gaz", gaz), ("yaw", yaw))]
        if not flag & PCMD_PROGRESSIVE:
            values = [0.0] * 4
        return self._cmd("PCMD", flag, *(float_to_int_bits(v) for v in values))

    def pcmd_mag(self, flag: int, roll: float, pitch: float, gaz: float, yaw: float,
                 psi: float, psi_accuracy: float) -> str:
        """AT*PCMD_MAG: PCMD plus the magnetometer heading psi in [-1, 1]
        (fraction of 180 degrees) and its accuracy."""
        flag = int(flag)
        if not 0 <= flag <= 7:
            raise ProtocolError(f"PCMD_MAG flag must be 0..7, got {flag}")
        values = [_clamp_unit(n, v) for n, v in (("roll", roll), ("pitch", pitch), ("gaz", gaz), ("yaw", yaw),
                                                  ("psi", psi), ("psi_accuracy", psi_accuracy))]
        if not flag & PCMD_PROGRESSIVE:
            values[:4] = [0.0] * 4
        return self._cmd("PCMD_MAG", flag, *(float_to_int_bits(v) for v in values))

    def ftrim(self) -> str:
        return self._cmd("FTRIM")

    def calib(self, device: int = 0) -> str:
        return self._cmd("CALIB", int(device))

    def config(self, key: str, value: object) -> str:
        """AT*CONFIG="section:key","value"; booleans become TRUE/FALSE."""
        if isinstance(value, bool):
            value = "TRUE" if value else "FALSE"
        if ":" not in str(key):
            raise ProtocolError(f"AT*CONFIG key must be 'section:name', got {key!r}")
        return self._cmd("CONFIG", _quote("config key", key), _quote("config value", value))

    def config_ids(self, session: str, user: str, app: str) -> str:
        return self._cmd("CONFIG_IDS", _quote("session id", session), _quote("user id", user),
                         _quote("application id", app))

    def ctrl(self, mode: int) -> str:
        return self._cmd("CTRL", int(mode), 0)

    def comwdg(self) -> str:
        return self._cmd("COMWDG")


def pack_datagrams(commands: list[str]) -> list[bytes]:
    """Join commands into as few datagrams as possible, each command CR-terminated
    and each datagram at most 1024 bytes, keeping the order."""
    datagrams: list[bytes] = []
    current = bytearray()
    for command in commands:
        try:
            encoded = command.encode("ascii") + b"\r"
        except UnicodeEncodeError:
            raise ProtocolError(f"AT command is not ASCII: {command!r}") from None
        if len(encoded) > MAX_DATAGRAM_BYTES:
            raise ProtocolError(f"AT command of {len(encoded)} bytes exceeds a {MAX_DATAGRAM_BYTES}-byte datagram")
        if len(current) + len(encoded) > MAX_DATAGRAM_BYTES:
            datagrams.append(bytes(current))
            current = bytearray()
        current += encoded
    if current:
        datagrams.append(bytes(current))
    return datagrams


# ------------------------------------------------------------------- drone side

@dataclass(frozen=True)
class AtCommand:
    """One parsed command: `name` without the `AT*` prefix ("REF", "PCMD",
    "CONFIG", ...), its sequence number and its arguments (int or str)."""
    name: str
    seq: int
    args: list = field(default_factory=list)

    def int_arg(self, i: int) -> int:
        try:
            value = self.args[i]
        except IndexError:
            raise ProtocolError(f"AT*{self.name}: missing argument {i + 1}") from None
        if not isinstance(value, int):
            raise ProtocolError(f"AT*{self.name}: argument {i + 1} is not an integer: {value!r}")
        return value

    def str_arg(self, i: int) -> str:
        try:
            value = self.args[i]
        except IndexError:
            raise ProtocolError(f"AT*{self.name}: missing argument {i + 1}") from None
        if not isinstance(value, str):
            raise ProtocolError(f"AT*{self.name}: argument {i + 1} is not a string: {value!r}")
        return value

    def float_arg(self, i: int) -> float:
        """Argument i (an int32 carrying float bits) as a float."""
        return int_bits_to_float(self.int_arg(i))


_NAME_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_")


def _parse_args(text: str, where: str) -> list:
    """Comma-separated decimal integers and double-quoted strings."""
    args: list = []
    i, n = 0, len(text)
    while True:
        if i < n and text[i] == '"':
            end = text.find('"', i + 1)
            if end < 0:
                raise ProtocolError(f"{where}: unterminated string")
            args.append(text[i + 1:end])
            i = end + 1
        else:
            end = text.find(",", i)
            end = n if end < 0 else end
            token = text[i:end].strip()
            digits = token[1:] if token[:1] in "+-" else token
            if not digits or not digits.isdigit() or not digits.isascii():
                raise ProtocolError(f"{where}: argument {token!r} is neither an integer nor a quoted string")
            value = int(token)
            if not -(1 << 31) <= value < (1 << 32):
                raise ProtocolError(f"{where}: integer {value} does not fit 32 bits")
            args.append(value)
            i = end
        if i >= n:
            return args
        if text[i] != ",":
            raise ProtocolError(f"{where}: expected ',' after an argument, got {text[i]!r}")
        i += 1


def parse_command(line: str) -> AtCommand:
    """One command without its terminator: `AT*NAME=seq[,arg,...]`."""
    where = f"AT command {line[:40]!r}"
    if not line.startswith("AT*"):
        raise ProtocolError(f"{where}: does not start with 'AT*'")
    name, eq, rest = line[3:].partition("=")
    if not name or not set(name) <= _NAME_CHARS:
        raise ProtocolError(f"{where}: bad command name {name!r}")
    if not eq:
        raise ProtocolError(f"{where}: no '=' and sequence number")
    args = _parse_args(rest, where)
    seq = args[0]
    if not isinstance(seq, int) or seq < 0:
        raise ProtocolError(f"{where}: sequence number must be a non-negative integer, got {seq!r}")
    return AtCommand(name=name, seq=seq, args=args[1:])


def split_datagram(data: bytes) -> tuple[list[AtCommand], list[ProtocolError]]:
    """Parse every command of a datagram, keeping the good ones: returns the
    commands and one error per malformed command (the drone ignores those)."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise ProtocolError(f"an AT datagram is bytes, got {type(data).__name__}")
    data = bytes(data)
    if len(data) > MAX_DATAGRAM_BYTES:
        raise ProtocolError(f"AT datagram of {len(data)} bytes exceeds {MAX_DATAGRAM_BYTES}")
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise ProtocolError("AT datagram is not ASCII text") from None
    commands: list[AtCommand] = []
    errors: list[ProtocolError] = []
    for line in text.replace("\n", "\r").split("\r"):
        line = line.strip(" \t\0")
        if not line:
            continue
        try:
            commands.append(parse_command(line))
        except ProtocolError as exc:
            errors.append(exc)
    return commands, errors


def parse_datagram(data: bytes) -> list[AtCommand]:
    """Every command of one AT datagram (CR or LF separated); a datagram holding
    anything that is not a well-formed command raises `ProtocolError`."""
    commands, errors = split_datagram(data)
    if errors:
        raise errors[0]
    return commands

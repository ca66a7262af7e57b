"""Config read-back: what the drone says its configuration is, against what the
link configured.

The CONFIG handshake (LinkCore) only learns that the drone *acknowledged* each
key (navdata state bit 6), not that it took the value: a firmware that clamps
`control:euler_angle_max`, or a second client that changed it, would go
unnoticed, and the controller's command scaling would be wrong. After the
handshake the link sends `AT*CTRL=4`; the drone answers on TCP 5559 with its
whole configuration as `section:key = value` lines ended by a NUL byte.
`ConfigDump` collects those bytes (they come in any chunking); `compare` checks
the keys the link sent. Used by LinkCore (`on_control`), fed by LinkIO's
control socket or, in lockstep, by the simulator's "control" channel.
"""

from __future__ import annotations

import math

MAX_DUMP_BYTES = 256 * 1024     # the real dump is ~10 KB; beyond this the stream is not a config dump
REL_TOLERANCE = 1e-4            # the drone prints floats in its own format (e.g. 2.0999999e-01)


class ConfigDump:
    """Collects one dump; `feed` returns the parsed keys once the NUL arrives."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self.overflowed = False

    def feed(self, data: bytes) -> dict[str, str] | None:
        end = data.find(b"\0")
        if end < 0:
            self._buf += data
            if len(self._buf) > MAX_DUMP_BYTES:
                self._buf.clear()
                self.overflowed = True
            return None
        text = bytes(self._buf + data[:end]).decode("ascii", "replace")
        self._buf = bytearray(data[end + 1:])    # the start of a next dump, if any
        return parse_dump(text)


def parse_dump(text: str) -> dict[str, str]:
    """`section:key = value` lines -> {key: value}; other lines are ignored."""
    out: dict[str, str] = {}
    for line in text.splitlines():
        key, sep, value = line.partition("=")
        key = key.strip()
        if sep and ":" in key:
            out[key] = value.strip()
    return out


def same_value(sent: str, reported: str) -> bool:
    """Whether the drone's text for a value means what the link sent (booleans in
    any case, numbers in any float format)."""
    a, b = sent.strip(), reported.strip()
    if a.upper() == b.upper():
        return True
    try:
        x, y = float(a), float(b)
    except ValueError:
        return False
    return math.isclose(x, y, rel_tol=REL_TOLERANCE, abs_tol=1e-9)


def compare(sent: list[tuple[str, str]], reported: dict[str, str]) -> tuple[list[str], list[str]]:
    """(mismatches as 'key = reported (sent value)', keys missing from the dump)."""
    mismatches, missing = [], []
    for key, value in sent:
        if key not in reported:
            missing.append(key)
        elif not same_value(value, reported[key]):
            mismatches.append(f"{key} = {reported[key]} (sent {value})")
    return mismatches, missing

"""PaVE video records (TCP 5555): header codec and the incremental framer.

The drone's video socket carries back-to-back records: a PaVE header
("PaVE", version 2, codec 4 = H.264, `header_size` bytes — 64 and 68 both
occur, always skip `header_size`) followed by `payload_size` bytes of Annex-B
H.264, one frame per record. The link (`dronehold.link.core`) feeds whatever
chunks TCP delivers into a `PaveFramer` and gets `(header, payload)` pairs;
the simulated drone writes records with `build_header`.

The framer survives garbage: if the buffer does not start with a valid
header it scans forward for the next "PaVE" (counting a resync), and it never
waits for more than `max_payload_bytes` (1 MiB by default) — a header that
announces more is treated as garbage, so a corrupt size cannot stall the
stream or grow memory without bound.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from dronehold.errors import ProtocolError

SIGNATURE = b"PaVE"
MIN_HEADER_BYTES = 64
MAX_HEADER_BYTES = 256          # anything bigger is garbage, not a newer firmware
DEFAULT_MAX_PAYLOAD_BYTES = 1 << 20
CODEC_H264 = 4

FRAME_IDR = 1
FRAME_I = 2
FRAME_P = 3
FRAME_HEADERS = 4
FRAME_TYPE_NAMES = {0: "unknown", FRAME_IDR: "IDR", FRAME_I: "I", FRAME_P: "P", FRAME_HEADERS: "headers"}

# offsets 0..51; bytes 46-47 and 52-63 are reserved
_HEADER = struct.Struct("<4sBBHIHHHHIIBBBBIIHBBBBxxI")


@dataclass(frozen=True)
class PaveHeader:
    version: int = 2
    codec: int = CODEC_H264
    header_size: int = 64
    payload_size: int = 0
    encoded_width: int = 640        # the H.264 picture, macroblock-aligned
    encoded_height: int = 368
    display_width: int = 640        # the visible part
    display_height: int = 360
    frame_number: int = 0
    timestamp_ms: int = 0           # the drone's clock when the frame was captured (u32, wraps)
    total_chunks: int = 1
    chunk_index: int = 0
    frame_type: int = FRAME_P       # FRAME_IDR, FRAME_I, FRAME_P, FRAME_HEADERS
    control: int = 0
    stream_position: int = 0        # byte position of this payload in the whole stream (64 bits)
    stream_id: int = 0
    total_slices: int = 1
    slice_index: int = 0
    sps_size: int = 0               # header1: SPS bytes at the start of an IDR payload
    pps_size: int = 0               # header2: PPS bytes after the SPS
    advertised_size: int = 0

    @property
    def frame_type_name(self) -> str:
        return FRAME_TYPE_NAMES.get(self.frame_type, f"type{self.frame_type}")

    @property
    def is_keyframe(self) -> bool:
        return self.frame_type in (FRAME_IDR, FRAME_I)


def parse_header(buf: bytes, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES) -> PaveHeader:
    """The header at the start of `buf` (at least 64 bytes); ProtocolError if
    it is not a plausible PaVE header."""
    if len(buf) < MIN_HEADER_BYTES:
        raise ProtocolError(f"PaVE header needs {MIN_HEADER_BYTES} bytes, got {len(buf)}")
    v = _HEADER.unpack_from(buf)
    if v[0] != SIGNATURE:
        raise ProtocolError(f"PaVE signature missing (got {bytes(v[0])!r})")
    h = PaveHeader(version=v[1], codec=v[2], header_size=v[3], payload_size=v[4], encoded_width=v[5],
                   encoded_height=v[6], display_width=v[7], display_height=v[8], frame_number=v[9],
                   timestamp_ms=v[10], total_chunks=v[11], chunk_index=v[12], frame_type=v[13], control=v[14],
                   stream_position=v[15] | (v[16] << 32), stream_id=v[17], total_slices=v[18],
                   slice_index=v[19], sps_size=v[20], pps_size=v[21], advertised_size=v[22])
    if not MIN_HEADER_BYTES <= h.header_size <= MAX_HEADER_BYTES:
        raise ProtocolError(f"PaVE header_size {h.header_size} is outside {MIN_HEADER_BYTES}..{MAX_HEADER_BYTES}")
    if h.payload_size > max_payload_bytes:
        raise ProtocolError(f"PaVE payload_size {h.payload_size} exceeds the {max_payload_bytes}-byte limit")
    if h.display_width > h.encoded_width or h.display_height > h.encoded_height:
        raise ProtocolError(f"PaVE display size {h.display_width}x{h.display_height} exceeds the encoded "
                            f"size {h.encoded_width}x{h.encoded_height}")
    return h


def build_header(payload_size: int, frame_number: int, timestamp_ms: int, frame_type: int = FRAME_P, *,
                 header_size: int = 64, encoded_width: int = 640, encoded_height: int = 368,
                 display_width: int = 640, display_height: int = 360, stream_position: int = 0,
                 sps_size: int = 0, pps_size: int = 0, stream_id: int = 5) -> bytes:
    """A PaVE header (signature, version 2, codec 4) of `header_size` bytes
    (64, or 68 like some firmwares; the extra bytes are zeros)."""
    if not MIN_HEADER_BYTES <= header_size <= MAX_HEADER_BYTES:
        raise ProtocolError(f"PaVE header_size must be {MIN_HEADER_BYTES}..{MAX_HEADER_BYTES}, got {header_size}")
    try:
        packed = _HEADER.pack(SIGNATURE, 2, CODEC_H264, header_size, payload_size, encoded_width, encoded_height,
                              display_width, display_height, frame_number & 0xFFFFFFFF, timestamp_ms & 0xFFFFFFFF,
                              1, 0, frame_type, 0, stream_position & 0xFFFFFFFF, (stream_position >> 32) & 0xFFFFFFFF,
                              stream_id, 1, 0, sps_size, pps_size, payload_size)
    except struct.error as exc:
        raise ProtocolError(f"PaVE header field out of range: {exc}") from None
    return packed + bytes(header_size - len(packed))


class PaveFramer:
    """Turns a TCP byte stream, in chunks of any size, into (header, payload) records."""

    def __init__(self, max_payload_bytes: int = DEFAULT_MAX_PAYLOAD_BYTES) -> None:
        self.max_payload_bytes = max_payload_bytes
        self._buf = bytearray()
        self.records = 0            # complete records yielded
        self.resyncs = 0            # stretches of garbage skipped to find the next "PaVE"
        self.discarded_bytes = 0    # bytes thrown away while resynchronising
        self._searching = False     # inside a stretch of garbage (counted once)

    @property
    def buffered(self) -> int:
        return len(self._buf)

    def reset(self) -> None:
        """Forget a partial record (the TCP connection was replaced)."""
        self._buf.clear()
        self._searching = False

    def _discard(self, n: int) -> None:
        if not self._searching:
            self.resyncs += 1
            self._searching = True
        del self._buf[:n]
        self.discarded_bytes += n

    def feed(self, data: bytes) -> list[tuple[PaveHeader, bytes]]:
        """Append TCP bytes; return every record completed by them."""
        return [(h, p) for h, p, _ in self.feed_raw(data)]

    def feed_raw(self, data: bytes) -> list[tuple[PaveHeader, bytes, bytes]]:
        """As `feed`, with each record's raw header bytes as a third item
        (the recorder stores records exactly as received)."""
        self._buf += data
        out: list[tuple[PaveHeader, bytes, bytes]] = []
        while True:
            start = self._buf.find(SIGNATURE)
            if start < 0:
                # keep a possible partial signature at the end
                keep = next((k for k in (3, 2, 1) if self._buf.endswith(SIGNATURE[:k])), 0)
                if len(self._buf) > keep:
                    self._discard(len(self._buf) - keep)
                return out
            if start > 0:
                self._discard(start)
            if len(self._buf) < MIN_HEADER_BYTES:
                return out
            try:
                header = parse_header(self._buf, self.max_payload_bytes)
            except ProtocolError:
                # not a real header: skip its "P" and look for the next signature
                self._discard(1)
                continue
            total = header.header_size + header.payload_size
            if len(self._buf) < total:
                return out
            raw_header = bytes(self._buf[:header.header_size])
            payload = bytes(self._buf[header.header_size:total])
            del self._buf[:total]
            self.records += 1
            self._searching = False
            out.append((header, payload, raw_header))

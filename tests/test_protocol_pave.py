"""PaVE header codec and the incremental framer against the real capture."""

import random

import pytest

from dronehold.errors import ProtocolError
from dronehold.protocol import pave


@pytest.fixture
def stream(ardrone_data):
    return (ardrone_data / "video-pave64.bin").read_bytes()


def _records(stream, chunk):
    f = pave.PaveFramer()
    out = []
    for i in range(0, len(stream), chunk):
        out += f.feed(stream[i:i + chunk])
    return f, out


@pytest.mark.parametrize("chunk", [1, 7, 1460, 100000])
def test_real_capture_any_chunking(stream, chunk):
    f, recs = _records(stream, chunk)
    assert len(recs) == 20 and f.resyncs == 0 and f.buffered == 0
    types = [h.frame_type_name for h, _ in recs]
    assert types[:4] == ["P", "P", "P", "IDR"]
    for h, payload in recs:
        assert h.header_size == 64 and len(payload) == h.payload_size
        assert (h.encoded_width, h.encoded_height, h.display_width, h.display_height) == (640, 368, 640, 360)
        assert payload.startswith(b"\x00\x00\x00\x01")
    idr = recs[3][0]
    assert (idr.sps_size, idr.pps_size) == (14, 10)


def test_header_round_trip_64_and_68():
    for size in (64, 68):
        raw = pave.build_header(1234, 77, 4_000_000_123, pave.FRAME_IDR, header_size=size, sps_size=14,
                                pps_size=10, stream_position=(5 << 32) + 9)
        assert len(raw) == size
        h = pave.parse_header(raw)
        assert (h.version, h.codec, h.header_size, h.payload_size) == (2, 4, size, 1234)
        assert (h.frame_number, h.timestamp_ms, h.frame_type) == (77, 4_000_000_123, 1)
        assert h.stream_position == (5 << 32) + 9 and h.is_keyframe


def test_68_byte_headers_are_skipped_correctly():
    payloads = [bytes([i]) * (100 + i) for i in range(5)]
    data = b"".join(pave.build_header(len(p), i, i * 33, header_size=68) + p for i, p in enumerate(payloads))
    f = pave.PaveFramer()
    recs = f.feed(data)
    assert [p for _, p in recs] == payloads


def test_resync_after_garbage(stream):
    rnd = random.Random(3)
    _, recs = _records(stream, 4096)
    mixed = bytearray()
    for h, p in recs:
        mixed += bytes(rnd.randrange(256) for _ in range(rnd.randrange(0, 50))) + b"PaV"   # junk + false start
        mixed += pave.build_header(len(p), h.frame_number, h.timestamp_ms, h.frame_type) + p
    f = pave.PaveFramer()
    got = []
    for i in range(0, len(mixed), 999):
        got += f.feed(bytes(mixed[i:i + 999]))
    assert [p for _, p in got] == [p for _, p in recs]
    assert f.resyncs >= 15


def test_huge_payload_size_is_garbage_not_a_stall():
    bogus = bytearray(pave.build_header(10, 1, 1))
    bogus[8:12] = (0xFFFFFFF0).to_bytes(4, "little")
    with pytest.raises(ProtocolError, match="limit"):
        pave.parse_header(bytes(bogus))
    good = pave.build_header(3, 2, 2) + b"abc"
    f = pave.PaveFramer()
    recs = f.feed(bytes(bogus) + good)
    assert [p for _, p in recs] == [b"abc"] and f.resyncs == 1
    assert f.buffered == 0


def test_bad_headers_raise():
    with pytest.raises(ProtocolError):
        pave.parse_header(b"PaVE")
    with pytest.raises(ProtocolError):
        pave.parse_header(b"XXXX" + bytes(60))
    h = bytearray(pave.build_header(0, 0, 0))
    h[6:8] = (10).to_bytes(2, "little")
    with pytest.raises(ProtocolError, match="header_size"):
        pave.parse_header(bytes(h))
    with pytest.raises(ProtocolError):
        pave.build_header(1, 1, 1, header_size=10)

"""Property tests and a bounded fuzz run: random and mutated AT, navdata and
PaVE bytes never raise anything but ProtocolError and never hang."""

import random
import signal

import pytest
from hypothesis import given, settings as hsettings, strategies as st, HealthCheck

from dronehold.errors import ProtocolError
from dronehold.protocol import at, navdata as nd, pave

FAST = hsettings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
ROUND_TRIP = hsettings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture
def alarm():
    """Fail instead of hanging: a parser loop that does not terminate trips SIGALRM."""
    def boom(*_):
        raise TimeoutError("parser did not terminate")
    old = signal.signal(signal.SIGALRM, boom)
    signal.alarm(60)
    yield
    signal.alarm(0)
    signal.signal(signal.SIGALRM, old)


def _only_protocol_error(fn, data):
    try:
        fn(data)
    except ProtocolError:
        pass


@FAST
@given(st.binary(max_size=1100))
def test_at_random_bytes(data):
    _only_protocol_error(at.parse_datagram, data)
    try:
        cmds, errors = at.split_datagram(data)
    except ProtocolError:
        return
    assert all(isinstance(e, ProtocolError) for e in errors)
    assert all(isinstance(c, at.AtCommand) and c.seq >= 0 for c in cmds)


@ROUND_TRIP
@given(st.lists(st.tuples(st.floats(allow_nan=False, allow_infinity=False, width=32),
                          st.floats(-1, 1, width=32), st.floats(-1, 1, width=32), st.floats(-1, 1, width=32)),
                min_size=1, max_size=40))
def test_at_pcmd_round_trip(values):
    enc = at.AtEncoder()
    cmds = [enc.pcmd(1, *v) for v in values]
    parsed = [c for g in at.pack_datagrams(cmds) for c in at.parse_datagram(g)]
    for (r, p, g, y), c in zip(values, parsed):
        assert c.float_arg(1) == max(-1.0, min(1.0, r)) + 0.0
        assert (c.float_arg(2), c.float_arg(3), c.float_arg(4)) == (p + 0.0, g + 0.0, y + 0.0)


@FAST
@given(st.binary(max_size=3000))
def test_navdata_random_bytes(data):
    _only_protocol_error(nd.parse, data)
    _only_protocol_error(nd.parse, nd.build_packet(0, 1, 0, [])[:16] + data)


@ROUND_TRIP
@given(st.integers(0, 2**32 - 1), st.integers(0, 2**32 - 1),
       st.lists(st.tuples(st.integers(0, 0xFFFE), st.binary(max_size=200)), max_size=12))
def test_navdata_build_parse_round_trip(state, seq, options):
    data = nd.build_packet(state, seq, 1, options)
    try:
        p = nd.parse(data)
    except ProtocolError:
        # only a known option too short to decode may fail
        assert any(t in (0, 1, 5, 10, 17, 22, 23) for t, _ in options)
        return
    assert p.checksum_ok and (p.state, p.sequence) == (state, seq)
    assert p.options == [(t, b) for t, b in options]


@FAST
@given(st.binary(max_size=5000), st.integers(1, 700))
def test_pave_framer_random_bytes(data, chunk):
    f = pave.PaveFramer(max_payload_bytes=4096)
    for i in range(0, len(data), chunk):
        for h, payload in f.feed(data[i:i + chunk]):
            assert len(payload) == h.payload_size <= 4096
    assert f.buffered <= 64 + 4096


def _mutate(rnd, data):
    b = bytearray(data)
    for _ in range(rnd.randrange(1, 8)):
        op = rnd.randrange(4)
        if op == 0 and b:
            b[rnd.randrange(len(b))] = rnd.randrange(256)
        elif op == 1 and b:
            del b[rnd.randrange(len(b)):][:rnd.randrange(1, 40)]
        elif op == 2:
            i = rnd.randrange(len(b) + 1)
            b[i:i] = bytes(rnd.randrange(256) for _ in range(rnd.randrange(1, 16)))
        elif op == 3 and len(b) > 4:
            i = rnd.randrange(len(b) - 4)
            b[i:i + 4] = rnd.choice([b"\x00\x00\x00\x00", b"\xff\xff\xff\xff", b"PaVE", b"\x00\x00\x01\x00"])
    return bytes(b)


def test_bounded_mutation_fuzz(ardrone_data, alarm):
    rnd = random.Random(20261212)
    nav = (ardrone_data / "navdata-full.bin").read_bytes()
    demo = nd.build_packet(0x400, 5, 1, [(0, nd.demo_option(0x30000, 50, 1, 2, 3, 4, 5, 6, 7))])
    video = (ardrone_data / "video-pave64.bin").read_bytes()[:30000]
    at_text = b'AT*REF=1,290718208\rAT*PCMD=2,1,0,-1097229926,0,0\rAT*CONFIG=3,"general:navdata_demo","TRUE"\r'
    counts = {"nav_ok": 0, "nav_err": 0, "at_ok": 0, "at_err": 0, "pave_records": 0}
    for i in range(1500):
        try:
            nd.parse(_mutate(rnd, nav if i % 2 else demo))
            counts["nav_ok"] += 1
        except ProtocolError:
            counts["nav_err"] += 1
        try:
            at.parse_datagram(_mutate(rnd, at_text))
            counts["at_ok"] += 1
        except ProtocolError:
            counts["at_err"] += 1
    f = pave.PaveFramer()
    for _ in range(40):
        m = _mutate(rnd, video)
        for j in range(0, len(m), 1500):
            counts["pave_records"] += len(f.feed(m[j:j + 1500]))
    # both outcomes happen: the mutations reach the parsers' checks and their success paths
    assert counts["nav_ok"] and counts["nav_err"] and counts["at_ok"] and counts["at_err"]
    assert counts["pave_records"] > 40 and f.resyncs > 0

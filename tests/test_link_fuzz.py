"""LinkCore never raises on hostile bytes: random and mutated navdata
datagrams and video streams become counted Events, not exceptions."""

import random

from hypothesis import HealthCheck, given, settings as hsettings, strategies as st

from dronehold.config import Settings
from dronehold.link.core import LinkCore
from dronehold.messages import Event, Frame, LinkBytes
from dronehold.protocol import pave

FAST = hsettings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow,
                                                                          HealthCheck.function_scoped_fixture])


@FAST
@given(st.lists(st.binary(max_size=400), max_size=10))
def test_random_navdata_datagrams(datagrams):
    core = LinkCore(Settings())
    for i, d in enumerate(datagrams):
        out = core.on_navdata(d, float(i))
        assert isinstance(out[0], LinkBytes)
    core.datagrams_due(100.0)


@FAST
@given(st.lists(st.binary(max_size=3000), max_size=6))
def test_random_video_chunks(chunks):
    core = LinkCore(Settings())
    for i, c in enumerate(chunks):
        core.on_video(b"PaVE" + c if i % 2 else c, float(i))


def _mutate(rnd, data, n):
    b = bytearray(data)
    for _ in range(n):
        i = rnd.randrange(len(b))
        b[i] = rnd.randrange(256)
    return bytes(b)


def test_mutated_real_video_is_survived(ardrone_data):
    """Corrupt H.264 payloads (PaVE headers intact) reach the decoder: counted, never raised."""
    rnd = random.Random(11)
    recs = pave.PaveFramer().feed_raw((ardrone_data / "video-pave64.bin").read_bytes())
    core = LinkCore(Settings())
    frames = 0
    for rep in range(4):
        for h, p, raw in recs:
            payload = _mutate(rnd, p, rnd.randrange(0, 30)) if rep else p
            out = core.on_video(raw + payload, 10.0 + rep)
            frames += sum(isinstance(m, Frame) for m in out)
    st = core.stats()
    assert st["video_records"] == 80 and frames >= 17
    assert all(len(m.image) == m.width * m.height for m in out if isinstance(m, Frame))


def test_mutated_real_navdata_is_survived(ardrone_data):
    rnd = random.Random(12)
    real = (ardrone_data / "navdata-full.bin").read_bytes()
    core = LinkCore(Settings())
    events = 0
    for i in range(400):
        out = core.on_navdata(_mutate(rnd, real, rnd.randrange(1, 6)), i * 0.005)
        events += sum(isinstance(m, Event) for m in out)
    st = core.stats()
    assert st["navdata_packets"] == 400
    assert st["navdata_checksum_errors"] + st["navdata_malformed"] > 300 and events > 0

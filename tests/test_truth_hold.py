"""`demo.Truth` (the demo's reader of the simulator's truth stream) keeps every
sample for a time window, and `truth_hold_figures` scores a hold from them
against the true position where the hold began."""

import math
import socket
import time

import pytest
import zmq

from dronehold import messages as m
from dronehold.app.demo import Truth, truth_hold_figures

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)


def _tr(t: float, x: float, y: float, z: float = 1.0, seq: int = 0) -> m.Truth:
    return m.Truth(t=t, seq=seq, position_m=[x, y, z], velocity_m_s=[0.0, 0.0, 0.0], sim_t=t - 100.0)


def test_hold_figures_are_relative_to_the_start_of_the_hold():
    # a drift 0.3 m to the right and back, then 0.4 m forward; 10 cm up by the end
    path = [(0.0, 0.0), (0.3, 0.0), (0.0, 0.0), (0.0, 0.4)]
    samples = [_tr(10.0 + i, 2.0 + dx, -1.0 + dy, 1.0 + 0.1 * (i == 3)) for i, (dx, dy) in enumerate(path)]
    f = truth_hold_figures(samples)
    assert f["truth_max_m"] == pytest.approx(0.4)
    assert f["truth_rms_m"] == pytest.approx(math.sqrt((0.09 + 0.16) / 4))
    assert f["truth_drift_m"] == pytest.approx(math.hypot(0.4, 0.1))
    assert f["truth_samples"] == 4
    assert truth_hold_figures(samples[:1]) == {}


def test_feed_keeps_a_window_of_decoded_samples_and_skips_garbage():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        endpoint = f"tcp://127.0.0.1:{probe.getsockname()[1]}"
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.setsockopt(zmq.LINGER, 0)
    pub.bind(endpoint)
    feed = Truth(endpoint)
    try:
        deadline = time.monotonic() + 10.0
        while feed.poll() is None and time.monotonic() < deadline:     # until the subscription is up
            pub.send(m.encode(_tr(1.0, 0.0, 0.0, seq=0)))
            time.sleep(0.02)
        for i in range(1, 41):
            pub.send(m.encode(_tr(1.0 + i, 0.01 * i, 0.0, seq=i)))
            pub.send(b"not a message")
            pub.send(m.encode(m.Event(t=1.0 + i, text="not truth")))
        got = []
        while len(got) < 11 and time.monotonic() < deadline:
            time.sleep(0.05)
            got = feed.since(31.0)
        assert [s.seq for s in got] == list(range(30, 41))
        assert [s.seq for s in feed.since(11.0, 13.0)] == [10, 11, 12]
        latest = feed.poll()
        assert latest["t"] == 41.0 and latest["x"] == pytest.approx(0.4) and latest["sim_t"] == pytest.approx(-59.0)
    finally:
        feed.close()
        pub.close()
        ctx.term()

"""The real-time simulator's ground-truth side channel: `Truth` messages that
decode with `messages.decode`, equal the simulated drone's state, and carry t on
the host monotonic clock (the daemon's clock) with a constant offset to the
simulator's own time; a non-loopback or malformed endpoint is a clear error."""

import socket
import threading
import time

import pytest
import zmq

from dronehold.config import Settings
from dronehold.errors import DroneholdError
from dronehold.messages import Truth, decode, encode
from dronehold.sim.core import SimDrone
from dronehold.sim.scene import Scene
from dronehold.sim.server import SimServer

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)


def _scene():
    s = Scene(light=0.6)
    s.add_room((6.0, 6.0, 3.0), floor="wood", walls="posters")
    return s


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _server(**kw) -> SimServer:
    drone = SimDrone(_scene(), Settings(), seed=3, video=False)
    return SimServer(drone, at_port=0, navdata_port=0, video_port=0, control_port=0, **kw)


def test_truth_message_is_the_drone_state_on_the_host_clock():
    t_before = time.monotonic()
    srv = _server()
    try:
        srv.drone.advance(1.234)                    # simulated time moves on; the offset stays the start
        tr = srv.drone.truth()
        msg = srv.truth_message()
        assert isinstance(msg, Truth)
        assert msg.position_m == [float(v) for v in tr.position_m]
        assert msg.velocity_m_s == [float(v) for v in tr.velocity_m_s]
        assert (msg.roll, msg.pitch, msg.yaw, msg.flying) == (tr.roll, tr.pitch, tr.yaw, tr.flying)
        assert msg.sim_t == pytest.approx(1.234, abs=0.006)     # advanced in 5 ms physics steps
        assert t_before <= msg.t - msg.sim_t <= time.monotonic()
        assert decode(encode(msg)) == msg
        assert srv.truth_message().seq == msg.seq + 1
    finally:
        srv.close()


def test_truth_published_on_zmq_decodes_and_matches():
    endpoint = f"tcp://127.0.0.1:{_free_port()}"
    t_before = time.monotonic()
    srv = _server(truth_endpoint=endpoint, truth_hz=100.0)
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.LINGER, 0)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.RCVTIMEO, 5000)
    sub.connect(endpoint)
    th = threading.Thread(target=srv.serve, daemon=True)
    th.start()
    got: list[tuple[Truth, float]] = []
    try:
        while len(got) < 30:
            got.append((decode(sub.recv()), time.monotonic()))
    finally:
        srv.stop()
        th.join(5)
        start_position = [float(v) for v in srv.drone.truth().position_m]
        srv.close()
        sub.close()
        ctx.term()
    msgs = [g for g, _ in got]
    assert all(isinstance(g, Truth) for g in msgs)
    seqs = [g.seq for g in msgs]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    assert all(b.sim_t > a.sim_t for a, b in zip(msgs, msgs[1:]))
    offsets = [g.t - g.sim_t for g in msgs]
    assert max(offsets) - min(offsets) < 1e-9                 # one constant: the server's start
    assert t_before <= offsets[0]
    assert all(g.t <= t_recv for g, t_recv in got)             # stamped when true, never in the future
    # nobody flies it: the landed drone sits where it started, and every sample says so
    assert all(g.position_m == pytest.approx(start_position, abs=1e-6) and not g.flying for g in msgs)


@pytest.mark.parametrize("endpoint, words", [
    ("tcp://10.1.2.3:5600", ["sim.truth_endpoint", "this host"]),
    ("udp://127.0.0.1:5600", ["sim.truth_endpoint", "tcp://"]),
])
def test_bad_truth_endpoints_are_clear_errors(endpoint, words):
    with pytest.raises(DroneholdError) as exc:
        _server(truth_endpoint=endpoint)
    assert all(w in str(exc.value) for w in words)


def test_bad_truth_rate_is_a_clear_error():
    with pytest.raises(DroneholdError, match="truth rate"):
        _server(truth_hz=0.0)


def test_dronehold_sim_takes_the_endpoint_from_the_config(tmp_path):
    from dronehold.sim import cli
    cfg = tmp_path / "c.toml"
    cfg.write_text('[sim]\ntruth_endpoint = "tcp://10.9.8.7:5600"\ntruth_hz = 25.0\n')
    ports = ["--at-port", "0", "--navdata-port", "0", "--video-port", "0", "--control-port", "0"]
    with pytest.raises(DroneholdError, match="sim.truth_endpoint tcp://10.9.8.7:5600"):
        cli.main(["--config", str(cfg), "--seconds", "0.2", *ports])
    with pytest.raises(DroneholdError, match="truth rate"):      # the command line wins over the file
        cli.main(["--config", str(cfg), "--truth-endpoint", "", "--truth-hz", "0", "--seconds", "0.2", *ports])

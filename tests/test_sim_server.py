"""The real-time server on ephemeral loopback ports: navdata to the init's source
port, video to several clients (a stalled one does not stall the others), config on
the control port, garbage never crashes or stalls it, a taken port is a clear error."""

import socket
import threading
import time

import pytest

from dronehold.config import Settings
from dronehold.errors import DroneholdError
from dronehold.protocol import at, navdata
from dronehold.protocol.pave import PaveFramer
from dronehold.sim.core import SimDrone
from dronehold.sim.scene import Scene
from dronehold.sim.server import SimServer

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)


def _scene():
    s = Scene(light=0.6)
    s.add_room((6.0, 6.0, 3.0), floor="wood", walls="posters")
    return s


@pytest.fixture
def server():
    drone = SimDrone(_scene(), Settings(), seed=1, video=True, video_fps=15)
    srv = SimServer(drone, at_port=0, navdata_port=0, video_port=0, control_port=0)
    th = threading.Thread(target=srv.serve, daemon=True)
    th.start()
    yield srv
    srv.stop()
    th.join(5)
    srv.close()


_open_udp: list[socket.socket] = []


@pytest.fixture(autouse=True)
def _close_udp():
    yield
    while _open_udp:
        _open_udp.pop().close()


def _udp():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    _open_udp.append(s)      # closed after the test (no ResourceWarning under -W error)
    s.bind(("127.0.0.1", 0))
    s.settimeout(2.0)
    return s


def _recv_navdata(sock, n, timeout=3.0):
    out, end = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        try:
            out.append(navdata.parse(sock.recvfrom(65535)[0]))
        except socket.timeout:
            break
    return out


def test_navdata_to_the_init_source_and_garbage_survived(server):
    nav, cmd = _udp(), _udp()
    nav.sendto(b"\x01\x00\x00\x00", ("127.0.0.1", server.ports["navdata"]))
    first = _recv_navdata(nav, 3)
    assert len(first) == 3 and all(p.bootstrap for p in first)
    garbage = [b"\xff" * 2000, b"AT*REF=", b"hello\r\n", b"AT*PCMD=2,1,1,1\r", b"\x00", b"AT*CONFIG=3,\"x\"\r"]
    for g in garbage * 5:
        cmd.sendto(g, ("127.0.0.1", server.ports["at"]))
    nav.sendto(b"\x00" * 5000, ("127.0.0.1", server.ports["navdata"]))     # odd init bytes are fine too
    enc = at.AtEncoder()
    for dg in at.pack_datagrams([enc.config("general:navdata_demo", "TRUE")]):
        cmd.sendto(dg, ("127.0.0.1", server.ports["at"]))
    end = time.monotonic() + 10.0
    got_demo = False
    while time.monotonic() < end and not got_demo:
        got_demo = any(p.demo is not None for p in _recv_navdata(nav, 5, 0.5))
    assert got_demo, "the simulator kept serving after garbage"
    c, fw = server.drone.counters, server.drone.firmware.counters
    assert c.bad_datagrams == 5 and c.bad_commands == 10            # too big / not AT text
    assert fw.bad_arguments >= 2 and fw.ignored_seq >= 8            # well-formed but wrong arguments, old seq
    assert server.counters.socket_errors == 0


def _video_client(port):
    s = socket.create_connection(("127.0.0.1", port), timeout=3.0)
    return s


def test_a_stalled_video_client_does_not_stall_another(server):
    from dronehold.sim.server import VIDEO_CLIENT_BUFFER_BYTES
    stalled = _video_client(server.ports["video"])
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    reader = _video_client(server.ports["video"])
    framer = PaveFramer()
    records = []
    end = time.monotonic() + 15.0      # generous: the machine may be loaded; 20 records take ~1.3 s
    while time.monotonic() < end and len(records) < 20:
        try:
            records += framer.feed(reader.recv(65536))
        except socket.timeout:
            break
    assert len(records) >= 20, "the reading client kept receiving although the other never reads"
    numbers = [h.frame_number for h, _ in records]
    assert numbers == sorted(numbers)
    # what the stalled client cannot take is dropped for it, never queued without bound
    assert all(len(c.buffer) <= VIDEO_CLIENT_BUFFER_BYTES for c in server._video_clients.values())
    stalled.close()
    reader.close()


def test_config_on_the_control_port(server):
    ctl = socket.create_connection(("127.0.0.1", server.ports["control"]), timeout=0.5)
    cmd = _udp()
    enc = at.AtEncoder()
    data, end = b"", time.monotonic() + 10.0
    while not data.endswith(b"\0") and time.monotonic() < end:
        if not data:   # ask (again) until the dump arrives: the accept may come after the first request
            for dg in at.pack_datagrams([enc.ctrl(at.CTRL_GET_CONFIG)]):
                cmd.sendto(dg, ("127.0.0.1", server.ports["at"]))
        try:
            chunk = ctl.recv(65536)
        except socket.timeout:
            continue
        assert chunk
        data += chunk
    assert data.endswith(b"\0")
    text = data.split(b"\0")[0]
    assert b"control:euler_angle_max = " in text and b"general:navdata_demo = " in text
    ctl.close()


def test_a_port_in_use_is_a_clear_error():
    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    port = taken.getsockname()[1]
    drone = SimDrone(_scene(), Settings(), video=False)
    with pytest.raises(DroneholdError, match=f"port {port} .* in use"):
        SimServer(drone, at_port=port, navdata_port=0, video_port=0, control_port=0)
    taken.close()


def test_cli_reports_a_port_in_use(capsys):
    from dronehold import cli
    taken = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    taken.bind(("127.0.0.1", 0))
    taken.listen(1)
    port = taken.getsockname()[1]
    rc = cli.main(["sim", "--video-port", str(port), "--at-port", "0", "--navdata-port", "0",
                   "--control-port", "0", "--seconds", "0.1"])
    assert rc == 1 and f"port {port}" in capsys.readouterr().err
    taken.close()


def test_truth_on_zmq_and_jsonl_and_video_reconnects(tmp_path):
    import zmq

    from dronehold.messages import Truth, decode
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    zport = probe.getsockname()[1]
    probe.close()
    truth_file = tmp_path / "truth.jsonl"
    drone = SimDrone(_scene(), Settings(), seed=1, video=True, video_fps=15)
    srv = SimServer(drone, at_port=0, navdata_port=0, video_port=0, control_port=0,
                    truth_endpoint=f"tcp://127.0.0.1:{zport}", truth_file=str(truth_file))
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.RCVTIMEO, 3000)
    sub.connect(f"tcp://127.0.0.1:{zport}")
    th = threading.Thread(target=srv.serve, daemon=True)
    th.start()
    try:
        msg = decode(sub.recv())             # a plain messages.encode frame, no bus prefix
        assert isinstance(msg, Truth) and len(msg.position_m) == 3 and len(msg.velocity_m_s) == 3
        for _ in range(2):     # connect, read some records, drop the connection, come back
            s = _video_client(srv.ports["video"])
            framer, records = PaveFramer(), []
            end = time.monotonic() + 3.0
            while len(records) < 5 and time.monotonic() < end:
                records += framer.feed(s.recv(65536))
            s.close()
            assert len(records) >= 5
    finally:
        srv.stop()
        th.join(5)
        srv.close()
        sub.close()
        ctx.term()
    import json
    rows = [json.loads(line) for line in truth_file.read_text().splitlines()]
    assert len(rows) >= 3 and rows[-1]["t"] > rows[0]["t"]


def test_an_at_flood_does_not_hold_back_navdata(server):
    """Regression: each AT datagram advances the drone (through video frames); what falls due
    must go out between datagrams, not after the burst."""
    nav, cmd = _udp(), _udp()
    nav.settimeout(0.005)
    nav.sendto(b"\x01\x00\x00\x00", ("127.0.0.1", server.ports["navdata"]))
    enc = at.AtEncoder()
    for dg in at.pack_datagrams([enc.config("general:navdata_demo", "FALSE")]):
        cmd.sendto(dg, ("127.0.0.1", server.ports["at"]))
    got, end = 0, time.monotonic() + 10.0
    while time.monotonic() < end and got < 50:
        for dg in at.pack_datagrams([enc.ref(False), enc.pcmd(0, 0, 0, 0, 0)]):
            cmd.sendto(dg, ("127.0.0.1", server.ports["at"]))
        try:
            while True:
                nav.recvfrom(65535)
                got += 1
        except socket.timeout:
            pass
    assert got >= 50        # ~200 Hz full mode: 50 in 0.25 s; the bug delivered none while the flood lasted

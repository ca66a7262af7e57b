"""LinkIO over real loopback sockets against a small drone peer written here
(ephemeral ports): handshake, send cadence, COMWDG, emergency, video
reconnect, and honest failure when nothing listens."""

import socket
import statistics
import threading
import time

import pytest

from dronehold.config import Settings
from dronehold.link.io import LinkIO
from dronehold.messages import Event, Frame, LinkBytes, Navdata, OperatorRequest, Command
from dronehold.protocol import at, navdata as nd, pave
from fake_firmware import FakeFirmware

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)

S = nd.StateBits


class PeerDrone:
    """Drone side on 127.0.0.1: AT over UDP, navdata over UDP (replies to the
    init's source), video over TCP (the real capture, looped at ~30 fps)."""

    def __init__(self, video_stream: bytes):
        self.at = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.at.bind(("127.0.0.1", 0))
        self.nav = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.nav.bind(("127.0.0.1", 0))
        self.vid = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.vid.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.vid.bind(("127.0.0.1", 0))
        self.vid.listen(2)
        for s in (self.at, self.nav, self.vid):
            s.settimeout(0.05)
        self.records = [h for h in pave.PaveFramer().feed_raw(video_stream)]
        self.firmware = FakeFirmware(S.NAVDATA_BOOTSTRAP | S.COM_WATCHDOG)
        self.lock = threading.Lock()
        self.datagrams: list[tuple[float, bytes]] = []
        self.client = None
        self.inits = 0
        self.video_conn = None
        self.video_connects = 0
        self.running = True
        self.threads = [threading.Thread(target=f, daemon=True) for f in (self._at_loop, self._nav_loop, self._video_loop)]
        for t in self.threads:
            t.start()

    def ports(self):
        return {"host": "127.0.0.1", "at_port": self.at.getsockname()[1],
                "navdata_port": self.nav.getsockname()[1], "video_port": self.vid.getsockname()[1]}

    def _at_loop(self):
        while self.running:
            try:
                data, _ = self.at.recvfrom(2048)
            except socket.timeout:
                continue
            t = time.monotonic()
            with self.lock:
                self.datagrams.append((t, data))
                for c in at.parse_datagram(data):
                    self.firmware.apply(c)

    def _nav_loop(self):
        seq = 0
        next_t = time.monotonic()
        while self.running:
            try:
                data, addr = self.nav.recvfrom(64)
                self.inits += 1
                self.client = addr
            except socket.timeout:
                pass
            except OSError:
                pass
            if self.client is None:
                continue
            while time.monotonic() >= next_t:       # ~100 Hz
                seq += 1
                with self.lock:
                    pkt = self.firmware.packet(seq, nd.demo_option(0x20000, 55, 10, 20, 30, 0, 1, 2, 3))
                try:
                    self.nav.sendto(pkt, self.client)
                except OSError:
                    pass
                next_t += 0.01

    def _video_loop(self):
        while self.running:
            try:
                conn, _ = self.vid.accept()
            except socket.timeout:
                continue
            self.video_conn = conn
            self.video_connects += 1
            i = 0
            try:
                while self.running and self.video_conn is conn:
                    h, p, raw = self.records[i % len(self.records)]
                    conn.sendall(raw + p)
                    i += 1
                    time.sleep(0.033)
            except OSError:
                pass
            conn.close()

    def drop_video(self):
        conn, self.video_conn = self.video_conn, None
        if conn is not None:
            conn.shutdown(socket.SHUT_RDWR)

    @property
    def state(self):
        return self.firmware.state

    @property
    def config(self):
        return self.firmware.config

    def set_state(self, bits):
        with self.lock:
            self.firmware.state |= bits

    def close(self):
        self.running = False
        for t in self.threads:
            t.join(2)
        for s in (self.at, self.nav, self.vid):
            s.close()


def wait_for(cond, timeout_s):
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


@pytest.mark.slow
def test_link_io_against_peer(ardrone_data, capsys):
    peer = PeerDrone((ardrone_data / "video-pave64.bin").read_bytes())
    s = Settings().replace(drone=peer.ports(), link={"reconnect_s": 0.2})
    io = LinkIO(s)
    msgs = []
    try:
        io.start()
        collect = lambda: msgs.extend(io.poll(0.01)) or False
        assert wait_for(lambda: collect() or io.stats()["ready"], 8.0), io.stats()
        assert peer.config["general:navdata_demo"] == "FALSE" and peer.config["video:video_codec"] == "129"
        # COMWDG was answered (the peer starts with bit 30 set); set it again
        peer.set_state(S.COM_WATCHDOG)
        assert wait_for(lambda: collect() or not (peer.state & S.COM_WATCHDOG), 2.0)
        assert io.stats()["comwdg_sent"] >= 2
        # frames and navdata flow
        assert wait_for(lambda: collect() or sum(isinstance(m, Frame) for m in msgs) >= 10, 5.0)
        # cadence over ~1 s
        n0 = len(peer.datagrams)
        time.sleep(1.0)
        with peer.lock:
            times = [t for t, _ in peer.datagrams[n0:]]
        iv = sorted(b - a for a, b in zip(times, times[1:]))
        median_ms = 1000 * statistics.median(iv)
        p95_ms = 1000 * iv[int(0.95 * len(iv))]
        # video drop -> reconnect -> frames again
        peer.drop_video()
        assert wait_for(lambda: peer.video_connects >= 2, 5.0)
        collect()
        frames_before = sum(isinstance(m, Frame) for m in msgs)
        assert wait_for(lambda: collect() or sum(isinstance(m, Frame) for m in msgs) > frames_before + 3, 5.0)
        # emergency: in the very next datagram sent
        io.submit(Command(kind="takeoff"))
        time.sleep(0.1)
        collect()
        t_submit = time.monotonic()
        io.submit(OperatorRequest(action="emergency", request_id="x"))
        assert wait_for(lambda: collect() or peer.state & S.EMERGENCY, 2.0)
        collect()
        sent_after = [m for m in msgs if isinstance(m, LinkBytes) and m.channel == "at" and m.t >= t_submit]
        first = at.parse_datagram(sent_after[0].data)
        assert first[0].name == "REF" and first[0].int_arg(0) == at.REF_EMERGENCY
        with peer.lock:
            t_emerg = next(t for t, d in peer.datagrams if t >= t_submit and b",290717952" in d)
        st = io.stats()
    finally:
        io.stop()
        peer.close()
    nav = [m for m in msgs if isinstance(m, Navdata)]
    assert nav and nav[-1].battery_pct == 55 and nav[-1].t < nav[-1].t_arrival
    frames = [m for m in msgs if isinstance(m, Frame)]
    assert all((f.width, f.height) == (640, 360) for f in frames)
    assert st["video_connected"] or st["io_video_connects"] >= 2
    assert st["io_video_connects"] >= 2 and st["io_video_dropped"] >= 1
    assert any(isinstance(m, Event) and m.name == "video_dropped" for m in msgs)
    with capsys.disabled():
        print(f"\n[link io] AT send period median {median_ms:.1f} ms, p95 {p95_ms:.1f} ms over {len(iv)} intervals; "
              f"emergency reached the peer {1000 * (t_emerg - t_submit):.1f} ms after submit; "
              f"link's own send period median {st['send_period_ms_median']:.1f} ms p95 {st['send_period_ms_p95']:.1f} ms")
    # generous: a loaded 2-core CI box still keeps the median near 30 ms
    assert 15.0 < median_ms < 60.0
    assert t_emerg - t_submit < 0.03 + 0.05


def _free_port(kind):
    s = socket.socket(socket.AF_INET, kind)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.mark.slow
def test_link_io_unreachable_drone_is_reported_not_fatal():
    s = Settings().replace(drone={"host": "127.0.0.1", "at_port": _free_port(socket.SOCK_DGRAM),
                                  "navdata_port": _free_port(socket.SOCK_DGRAM),
                                  "video_port": _free_port(socket.SOCK_STREAM)},
                           link={"reconnect_s": 0.2})
    io = LinkIO(s)
    msgs = []
    io.start()
    try:
        wait_for(lambda: msgs.extend(io.poll(0.05)) or ({"video_connect_failed", "navdata_unreachable"}
                 <= {m.name for m in msgs if isinstance(m, Event)} and io.stats().get("io_video_connect_failed", 0) >= 2),
                 5.0)
        io.submit(Command(kind="hover"))
        time.sleep(0.2)
        msgs += io.poll(0)
        st = io.stats()
    finally:
        t0 = time.monotonic()
        io.stop()
        stop_s = time.monotonic() - t0
    names = {m.name for m in msgs if isinstance(m, Event)}
    assert "video_connect_failed" in names and "navdata_unreachable" in names
    assert st["at_datagrams"] > 5 and st["io_video_connect_failed"] >= 2 and not st["ready"]
    assert stop_s < 3.0


def test_link_io_survives_a_core_bug_and_bounds_its_queue(monkeypatch):
    from dronehold.link import io as link_io
    s = Settings().replace(drone={"host": "127.0.0.1", "at_port": _free_port(socket.SOCK_DGRAM),
                                  "navdata_port": _free_port(socket.SOCK_DGRAM),
                                  "video_port": _free_port(socket.SOCK_STREAM)})
    link = LinkIO(s)
    calls = {"n": 0}
    real = link.core.datagrams_due

    def flaky(now):
        calls["n"] += 1
        if calls["n"] == 2:
            raise RuntimeError("boom")
        return real(now)

    link.core.datagrams_due = flaky
    monkeypatch.setattr(link_io, "MAX_QUEUED", 20)
    link.start()
    try:
        assert wait_for(lambda: calls["n"] >= 30, 5.0)
        st = link.stats()
    finally:
        link.stop()
    msgs = link.poll(0)
    assert st["io_internal_error"] == 1 and st["at_datagrams"] >= 28         # the send thread kept going
    assert len(msgs) <= 20 and st["io_queue_dropped"] > 0                    # nobody polled: bounded
    assert isinstance(msgs[-1], LinkBytes)                                   # the newest are kept

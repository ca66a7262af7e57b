"""`dronehold sim` on real sockets: runs a `SimDrone` in real time on 127.0.0.1.

    UDP at_port (5556)       AT datagrams in           -> SimDrone.receive_at
    UDP navdata_port (5554)  init bytes in, navdata out (to the source address/port of the
                             latest init datagram, sent from this port like the real drone)
    TCP video_port (5555)    PaVE records to every connected client
    TCP control_port (5559)  config text after AT*CTRL=4 to every connected client

One loop thread (one `selectors` loop, non-blocking sockets) plus one thread that
renders and encodes video frames (`_VideoWorker`); simulated time is
`time.monotonic()` since start. A video client that does not read is never
waited for: records it cannot take are dropped for it alone (never half a
record), and a client whose buffer stays full is disconnected. Garbage on any
socket is logged and counted (`SimServer.counters`, `SimDrone.counters`),
never raised. Port 0 binds an ephemeral port (tests); `SimServer.ports` tells which.

Ground truth (for benchmarks, tests and recordings only, never for the pipeline) is a
side channel outside the drone protocol: `messages.Truth` at `truth_hz`, encoded with
`messages.encode` (one ZeroMQ frame, no bus topic prefix) on a PUB bound to
`truth_endpoint` (loopback only: `[sim] truth_endpoint`), and/or one JSON object per
line in `truth_file`. Clock: the daemon stamps everything with host `time.monotonic()`
(the link: arrival time minus the path's delay), and simulated time here is
`time.monotonic() - start`, so `Truth.t = start + drone.time` is the same clock as the
States it is scored against (`Truth.sim_t` keeps the simulator's own time). On one host
CLOCK_MONOTONIC is shared by all processes, so no offset needs estimating.

Disturbances (a push by hand, the camera covered, navdata or video lost, wind) can
be sent while it flies, on a loopback ZeroMQ PULL (`disturb_endpoint`,
`dronehold.sim.disturb`): what a person or the weather does to a real drone, for
the benchmarks that fly the process runtime.
Keeping real time on a starved machine (one loop iteration, each at most ~one render long):
drain the AT and navdata sockets completely (stamping each datagram with its arrival
time before any simulation work), then advance the drone by at most `MAX_CATCHUP_S`
of simulated time, deliver what is due and publish truth; repeat without sleeping
while behind. Physics, firmware and navdata always run; a video capture already more
than `MAX_VIDEO_LAG_S` behind the wall clock, or due while the previous frame is
still rendering, is not rendered (counted in `SimDrone.counters.video_skipped_late`):
video is dropped first, and a render never blocks the loop. The stop flag is
checked every iteration, so `stop()` (SIGTERM/SIGINT in `sim.cli`) ends `serve`
within one iteration.
"""

from __future__ import annotations

import errno
import json
import logging
import selectors
import socket
import threading
import time
from dataclasses import dataclass, field

from dronehold import messages
from dronehold.errors import DroneholdError
from dronehold.transport.endpoints import check_local_endpoint
from dronehold.sim.core import DT_S, SimDrone
from dronehold.sim.disturb import DisturbInbox

log = logging.getLogger(__name__)

MAX_UDP_BYTES = 65535
VIDEO_CLIENT_BUFFER_BYTES = 512 * 1024   # more queued than this: drop records for that client
VIDEO_CLIENT_STALL_S = 5.0               # buffer full this long: disconnect the client
MAX_VIDEO_CLIENTS = 8
MAX_CONTROL_CLIENTS = 8
LOOP_PERIOD_S = 0.002
# a capture this far behind the wall clock is late: rendered and encoded (15-60 ms on a loaded machine) it
# would miss its delivery 100-150 ms after capture; skipped, its CPU goes to the physics catch-up instead
MAX_VIDEO_LAG_S = 0.05
MAX_CATCHUP_S = 0.01                     # simulated time advanced per loop iteration while behind
MAX_DRAIN_DATAGRAMS = 4096               # per socket per iteration: bounds one iteration under a flood


@dataclass
class ServerCounters:
    at_datagrams: int = 0
    navdata_inits: int = 0
    navdata_sent: int = 0
    navdata_send_errors: int = 0
    video_clients: int = 0
    video_records_sent: int = 0
    video_records_dropped: int = 0      # dropped for a slow client
    video_clients_dropped: int = 0
    control_clients: int = 0
    control_bytes_in: int = 0
    socket_errors: int = 0
    truth_published: int = 0
    at_max_drained: int = 0             # most AT datagrams read in one iteration
    loop_max_gap_s: float = 0.0         # longest wall time between two socket polls


class _VideoWorker:
    """One thread rendering and encoding video frames for the loop thread (`SimDrone.render_async`):
    a render (tens of ms on a loaded machine) then never holds back socket reads, physics, navdata or
    truth. One frame at a time: a capture while the previous one is still rendering is refused (the
    drone skips it), so video is what gets dropped when the CPU is short. The renderer and the H.264
    encoder release the GIL for most of their work."""

    def __init__(self) -> None:
        self._cv = threading.Condition()
        self._job = None                  # (job, t_capture) waiting or running
        self._done: list[tuple[bytes, float]] = []
        self._closed = False
        self.errors = 0
        self._thread = threading.Thread(target=self._run, name="sim-video", daemon=True)
        self._thread.start()

    def submit(self, job, t_capture: float) -> bool:
        with self._cv:
            if self._job is not None or self._closed:
                return False
            self._job = (job, t_capture)
            self._cv.notify()
            return True

    def take_done(self) -> list[tuple[bytes, float]]:
        with self._cv:
            done, self._done = self._done, []
        return done

    def _run(self) -> None:
        while True:
            with self._cv:
                while self._job is None and not self._closed:
                    self._cv.wait()
                if self._closed:
                    return
                job, t_capture = self._job
            try:
                record = job()
            except Exception:          # a broken frame must not end the video (or the thread)
                self.errors += 1
                log.exception("rendering a video frame failed")
                record = None
            with self._cv:
                if record is not None:
                    self._done.append((record, t_capture))
                self._job = None

    def close(self, timeout_s: float = 1.0) -> None:
        with self._cv:
            self._closed = True
            self._cv.notify()
        self._thread.join(timeout_s)


@dataclass
class _TcpClient:
    sock: socket.socket
    addr: tuple
    buffer: bytearray = field(default_factory=bytearray)
    full_since: float | None = None


class SimServer:
    def __init__(self, drone: SimDrone, host: str = "127.0.0.1", *, at_port: int = 5556, navdata_port: int = 5554,
                 video_port: int = 5555, control_port: int = 5559, truth_endpoint: str = "",
                 truth_file: str = "", truth_hz: float = 50.0, disturb_endpoint: str = "") -> None:
        self.drone = drone
        self.host = host
        self.counters = ServerCounters()
        self._sel = selectors.DefaultSelector()
        self._socks: list[socket.socket] = []
        self._video_clients: dict[int, _TcpClient] = {}
        self._control_clients: dict[int, _TcpClient] = {}
        self._navdata_addr: tuple | None = None
        self._t0 = time.monotonic()
        drone.wall_clock = self.now            # late video captures are skipped (see SimDrone.wall_clock)
        drone.max_video_lag_s = MAX_VIDEO_LAG_S
        self._video_worker = None
        if drone.video_enabled:
            self._video_worker = _VideoWorker()
            drone.render_async = self._video_worker.submit
        self._stop = threading.Event()
        if not 0.0 < truth_hz <= 1000.0:
            raise DroneholdError(f"truth rate {truth_hz} Hz must be within (0, 1000]")
        self.truth_period_s = 1.0 / truth_hz
        self._truth_seq = 0
        self._next_truth_t = 0.0
        self._last_truth_t = -1.0          # simulated time of the last sample (each instant once)
        self._zmq_ctx = self._zmq_pub = None
        self._disturb: DisturbInbox | None = None
        self._truth_fh = None
        try:
            self._at = self._bind(socket.SOCK_DGRAM, at_port, "AT commands (UDP)")
            self._nav = self._bind(socket.SOCK_DGRAM, navdata_port, "navdata (UDP)")
            self._video = self._bind(socket.SOCK_STREAM, video_port, "video (TCP)")
            self._control = self._bind(socket.SOCK_STREAM, control_port, "control/config (TCP)")
            if truth_endpoint:
                check_local_endpoint(truth_endpoint, "sim.truth_endpoint", "ground truth stays on this host")
                import zmq
                self._zmq_ctx = zmq.Context()
                self._zmq_pub = self._zmq_ctx.socket(zmq.PUB)
                self._zmq_pub.setsockopt(zmq.LINGER, 0)
                try:
                    self._zmq_pub.bind(truth_endpoint)
                except zmq.ZMQError as exc:
                    raise DroneholdError(f"cannot bind the truth endpoint {truth_endpoint}: {exc}") from None
            if disturb_endpoint:
                self._disturb = DisturbInbox(disturb_endpoint)
            if truth_file:
                try:
                    self._truth_fh = open(truth_file, "w", encoding="utf-8")
                except OSError as exc:
                    raise DroneholdError(f"cannot write the truth file {truth_file}: {exc.strerror}") from None
        except BaseException:
            self.close()
            raise
        self.ports = {"at": self._at.getsockname()[1], "navdata": self._nav.getsockname()[1],
                      "video": self._video.getsockname()[1], "control": self._control.getsockname()[1]}
        self._sel.register(self._at, selectors.EVENT_READ, "at")
        self._sel.register(self._nav, selectors.EVENT_READ, "nav")
        self._sel.register(self._video, selectors.EVENT_READ, "video-listen")
        self._sel.register(self._control, selectors.EVENT_READ, "control-listen")

    def _bind(self, kind: int, port: int, what: str) -> socket.socket:
        s = socket.socket(socket.AF_INET, kind)
        self._socks.append(s)
        if kind == socket.SOCK_STREAM:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((self.host, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise DroneholdError(f"port {port} for {what} on {self.host} is in use "
                                     f"(another `dronehold sim` or a drone client?); choose another with the port options") from None
            raise DroneholdError(f"cannot bind {what} to {self.host}:{port}: {exc.strerror}") from None
        if kind == socket.SOCK_STREAM:
            s.listen(8)
        s.setblocking(False)
        return s

    # ------------------------------------------------------------------ loop

    def now(self) -> float:
        return time.monotonic() - self._t0

    def stop(self) -> None:
        self._stop.set()

    def serve(self, seconds: float | None = None) -> None:
        """Run until `stop()` or for `seconds` of real time."""
        end = None if seconds is None else self.now() + seconds
        last_poll = time.monotonic()
        while not self._stop.is_set() and (end is None or self.now() < end):
            now = self.now()
            if now - self.drone.time >= DT_S:
                timeout = 0.0              # behind real time: poll the sockets and keep catching up
            else:
                due = self.drone.next_event_time()
                next_step = self.drone.time + DT_S
                timeout = max(0.0, min(LOOP_PERIOD_S, next_step - now, LOOP_PERIOD_S if due is None else due - now))
            events = self._sel.select(timeout)
            t_poll = time.monotonic()
            self.counters.loop_max_gap_s = max(self.counters.loop_max_gap_s, t_poll - last_poll)
            last_poll = t_poll
            for key, _ in events:
                try:
                    self._on_readable(key)
                except OSError as exc:
                    self.counters.socket_errors += 1
                    log.warning("socket error on %s: %s", key.data, exc)
            if self._disturb is not None:
                self._disturb.apply(self.drone)
            self._pump()
            # truth is due on the simulated clock (the state it describes): behind real time the
            # drone advances a few ms per iteration, and a wall-clock schedule would publish the same
            # instant twice; keep the rate (no drift from late iterations) but never burst to catch up
            t_sim = self.drone.time
            if t_sim >= self._next_truth_t and t_sim > self._last_truth_t:
                self._last_truth_t = t_sim
                self._publish_truth()
                self._next_truth_t = max(self._next_truth_t + self.truth_period_s, t_sim)

    def _pump(self) -> None:
        """Advance the drone by at most MAX_CATCHUP_S towards now and send everything due."""
        now = self.now()
        target = min(now, self.drone.time + MAX_CATCHUP_S)
        if self._video_worker is not None:
            for record, t_capture in self._video_worker.take_done():
                self.drone.deliver_video(record, t_capture)
        for out in self.drone.take_outgoing(target):
            self._deliver(out.channel, out.data)
        self._flush_clients(now)

    def _drain(self, sock: socket.socket) -> list[tuple[bytes, tuple, float]]:
        """Every datagram waiting on sock (up to MAX_DRAIN_DATAGRAMS), stamped with its arrival time."""
        got = []
        while len(got) < MAX_DRAIN_DATAGRAMS:
            try:
                data, addr = sock.recvfrom(MAX_UDP_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:       # keep what was read; the next poll tries again
                self.counters.socket_errors += 1
                log.warning("socket error reading %s: %s", sock.getsockname(), exc)
                break
            got.append((data, addr, self.now()))
        return got

    def _on_readable(self, key) -> None:
        what = key.data
        if what == "at":
            # read everything first: simulation work (a video frame) between reads would delay the rest
            datagrams = self._drain(self._at)
            self.counters.at_datagrams += len(datagrams)
            self.counters.at_max_drained = max(self.counters.at_max_drained, len(datagrams))
            for data, _addr, t_arrival in datagrams:
                self.drone.receive_at(data, t_arrival)
        elif what == "nav":
            for _data, addr, t_arrival in self._drain(self._nav):
                self.counters.navdata_inits += 1
                if addr != self._navdata_addr:
                    log.info("navdata client %s:%d", *addr)
                self._navdata_addr = addr
                self.drone.receive_navdata_init(t_arrival)
        elif what in ("video-listen", "control-listen"):
            listener = self._video if what == "video-listen" else self._control
            clients = self._video_clients if what == "video-listen" else self._control_clients
            try:
                sock, addr = listener.accept()
            except BlockingIOError:
                return
            if len(clients) >= (MAX_VIDEO_CLIENTS if what == "video-listen" else MAX_CONTROL_CLIENTS):
                log.warning("refusing %s client %s: too many clients", what.split("-")[0], addr)
                sock.close()
                return
            sock.setblocking(False)
            clients[sock.fileno()] = _TcpClient(sock, addr)
            self._sel.register(sock, selectors.EVENT_READ, ("client", what.split("-")[0], sock.fileno()))
            if what == "video-listen":
                self.counters.video_clients += 1
            else:
                self.counters.control_clients += 1
            log.info("%s client %s:%d connected", what.split("-")[0], *addr)
        elif isinstance(what, tuple) and what[0] == "client":
            _, kind, fd = what
            clients = self._video_clients if kind == "video" else self._control_clients
            client = clients.get(fd)
            if client is None:
                return
            try:
                data = client.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                data = b""
            if not data:
                self._drop_client(clients, fd, "closed")
            else:
                self.counters.control_bytes_in += len(data)   # clients have nothing to say: ignore

    def _drop_client(self, clients: dict, fd: int, why: str) -> None:
        client = clients.pop(fd, None)
        if client is None:
            return
        try:
            self._sel.unregister(client.sock)
        except (KeyError, ValueError):
            pass
        client.sock.close()
        log.info("client %s:%d %s", client.addr[0], client.addr[1], why)

    def _deliver(self, channel: str, data: bytes) -> None:
        if channel == "navdata":
            if self._navdata_addr is None:
                return
            try:
                self._nav.sendto(data, self._navdata_addr)
                self.counters.navdata_sent += 1
            except OSError as exc:
                # e.g. the client's port closed (ICMP unreachable): keep going
                self.counters.navdata_send_errors += 1
                log.debug("navdata send failed: %s", exc)
        elif channel == "video":
            for client in self._video_clients.values():
                if len(client.buffer) + len(data) > VIDEO_CLIENT_BUFFER_BYTES:
                    self.counters.video_records_dropped += 1
                    continue
                client.buffer += data
                self.counters.video_records_sent += 1
        elif channel == "control":
            for client in self._control_clients.values():
                if len(client.buffer) < VIDEO_CLIENT_BUFFER_BYTES:
                    client.buffer += data

    def _flush_clients(self, now: float) -> None:
        for clients in (self._video_clients, self._control_clients):
            for fd, client in list(clients.items()):
                if not client.buffer:
                    client.full_since = None
                    continue
                try:
                    n = client.sock.send(client.buffer)
                    del client.buffer[:n]
                except (BlockingIOError, InterruptedError):
                    n = 0
                except OSError as exc:
                    self._drop_client(clients, fd, f"dropped ({exc.strerror})")
                    continue
                if n == 0 and len(client.buffer) > VIDEO_CLIENT_BUFFER_BYTES // 2:
                    client.full_since = client.full_since or now
                    if now - client.full_since > VIDEO_CLIENT_STALL_S:
                        self.counters.video_clients_dropped += 1
                        self._drop_client(clients, fd, "disconnected: not reading")
                elif n:
                    client.full_since = None

    def truth_message(self) -> messages.Truth:
        """The drone's true state now as a `Truth` message on the host monotonic clock (see the module doc)."""
        tr = self.drone.truth()
        self._truth_seq += 1
        return tr.to_message(self._truth_seq).replace(t=self._t0 + tr.t)

    def _publish_truth(self) -> None:
        if self._zmq_pub is None and self._truth_fh is None:
            return
        msg = self.truth_message()
        if self._zmq_pub is not None:
            import zmq
            try:
                self._zmq_pub.send(messages.encode(msg), zmq.NOBLOCK)
            except zmq.ZMQError:
                pass
        if self._truth_fh is not None:
            self._truth_fh.write(json.dumps(msg.to_dict()) + "\n")
        self.counters.truth_published += 1

    def close(self) -> None:
        if getattr(self, "_video_worker", None) is not None:
            self._video_worker.close()
            self.drone.render_async = None
            self._video_worker = None
        for clients in (self._video_clients, self._control_clients):
            for fd in list(clients):
                self._drop_client(clients, fd, "closed by the simulator")
        for s in self._socks:
            try:
                self._sel.unregister(s)
            except (KeyError, ValueError):
                pass
            s.close()
        self._socks.clear()
        self._sel.close()
        if self._zmq_pub is not None:
            self._zmq_pub.close()
            self._zmq_ctx.term()
            self._zmq_pub = self._zmq_ctx = None
        if self._truth_fh is not None:
            self._truth_fh.close()
            self._truth_fh = None
        if self._disturb is not None:
            self._disturb.close()
            self._disturb = None

    def __enter__(self) -> "SimServer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

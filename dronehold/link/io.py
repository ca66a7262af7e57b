"""The link's real sockets: `LinkIO` wraps a `LinkCore` with the drone's three
channels and the 30 ms send loop. The daemon's link stage process runs one.

Threads (all poll with short timeouts, so `stop()` returns promptly):
- send: every `link.send_period_s` (or at once when the core flags an
  emergency or a new command (one the drone does not have yet), the latter no sooner
  than `link.early_send_gap_s` after the previous send) asks the core for
  `datagrams_due(now)` and sends them to host:at_port over UDP; a send out of
  turn restarts the cadence;
- navdata: a UDP socket on an ephemeral local port, connected to
  host:navdata_port (so only the drone's navdata port is heard); sends the
  init bytes every 100 ms until packets arrive, and again whenever navdata
  has been silent for `link.navdata_timeout_s`;
- video: a TCP client to host:video_port; on refusal, drop or a silent
  stream it logs, reports an Event and reconnects after `link.reconnect_s`;
- control: a TCP client to host:control_port (5559) that hands the drone's
  configuration dump to the core (`on_control`, the config read-back). The
  flight does not need it: a refused port is reported once and retried quietly.

The core is not thread-safe: every call into it holds one lock. Messages
(Navdata, Frame, LinkBytes, Event) collect in a queue that `poll(timeout_s)`
drains; inbound ones carry `time.monotonic()` at arrival. `wake_fd()` is a
pipe that turns readable whenever the queue gets messages, so the link
process can wait on it and on its ZeroMQ sockets in one poll (a command from
the bus then never waits for a poll slice). Socket trouble is
logged, counted and reported as an Event, and never stops the link.
"""

from __future__ import annotations

import logging
import os
import socket
import statistics
import threading
import time
from collections import deque

from dronehold.config import Settings
from dronehold.link.core import LinkCore
from dronehold.messages import Command, Message, OperatorRequest, event

log = logging.getLogger(__name__)

NAVDATA_INIT_PERIOD_S = 0.1        # resend the init bytes this often while navdata is silent
VIDEO_IDLE_S = 2.0                 # a connected video socket silent this long is replaced
RECV_TIMEOUT_S = 0.05
SEND_PERIOD_HISTORY = 2000         # send intervals kept for stats()
MAX_QUEUED = 20000                 # messages kept for poll(); older ones are dropped (and counted) beyond this


class LinkIO:
    def __init__(self, settings: Settings, core: LinkCore | None = None) -> None:
        self.settings = settings
        self.core = core or LinkCore(settings)
        self._lock = threading.Lock()                # guards the core
        self._cond = threading.Condition()           # guards the output queue
        self._queue: deque[Message] = deque()
        self._wake = threading.Event()               # wakes the send thread (emergency)
        self._running = threading.Event()
        self._threads: list[threading.Thread] = []
        self._at_sock: socket.socket | None = None
        self._counts: dict[str, int] = {}
        self._stats_lock = threading.Lock()          # guards _counts, _send_intervals, _event_last
        self._send_intervals: deque[float] = deque(maxlen=SEND_PERIOD_HISTORY)
        self._event_last: dict[str, float] = {}
        self.navdata_local_port = 0                  # ephemeral port navdata arrives on (for tests, diagnostics)
        self._navdata_last_t: float | None = None
        self._video_connected = False
        self._wake_r = self._wake_w = -1             # the wake_fd() pipe (guarded by _cond), open while started

    # ------------------------------------------------------------------ public

    def wake_fd(self) -> int:
        """A file descriptor that is readable while poll() has messages waiting
        (for a zmq.Poller / select); -1 when the link is not started."""
        return self._wake_r

    def start(self) -> None:
        if self._running.is_set():
            return
        self._running.set()
        with self._cond:
            self._wake_r, self._wake_w = os.pipe()
            os.set_blocking(self._wake_r, False)
            os.set_blocking(self._wake_w, False)
        self._at_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        for name, target in (("link-send", self._send_loop), ("link-navdata", self._navdata_loop),
                             ("link-video", self._video_loop), ("link-control", self._control_loop)):
            th = threading.Thread(target=target, name=name, daemon=True)
            th.start()
            self._threads.append(th)
        d = self.settings.drone
        log.info("link started: AT -> %s:%d, navdata <- %s:%d, video <- %s:%d",
                 d.host, d.at_port, d.host, d.navdata_port, d.host, d.video_port)

    def stop(self) -> None:
        self._running.clear()
        self._wake.set()
        for th in self._threads:
            th.join(timeout=2.0)
        self._threads.clear()
        if self._at_sock is not None:
            self._at_sock.close()
            self._at_sock = None
        with self._cond:                 # a thread that outlived the join must not write to a reused fd
            for fd in (self._wake_r, self._wake_w):
                if fd >= 0:
                    os.close(fd)
            self._wake_r = self._wake_w = -1

    def __enter__(self) -> "LinkIO":
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def submit(self, msg: Message) -> None:
        """Hand a Command or OperatorRequest to the link (any thread)."""
        if not isinstance(msg, (Command, OperatorRequest)):
            return
        with self._lock:
            outputs = self.core.on_message(msg, now=time.monotonic())
            urgent = self.core.urgent
        self._emit(outputs)
        if urgent:
            self._wake.set()

    def poll(self, timeout_s: float = 0.0) -> list[Message]:
        """Everything decoded or sent since the last call; waits up to
        timeout_s for at least one message."""
        with self._cond:
            if not self._queue and timeout_s > 0:
                self._cond.wait(timeout_s)
            if self._wake_r >= 0:
                try:
                    os.read(self._wake_r, 65536)     # emptied with the queue, under the same lock
                except BlockingIOError:
                    pass
            out = list(self._queue)
            self._queue.clear()
        return out

    def stats(self) -> dict:
        with self._lock:
            s = dict(self.core.stats())
        with self._stats_lock:
            s.update({f"io_{k}": v for k, v in self._counts.items()})
            iv = sorted(self._send_intervals)
        if iv:
            s["send_period_ms_median"] = 1000.0 * statistics.median(iv)
            s["send_period_ms_p95"] = 1000.0 * iv[min(len(iv) - 1, int(0.95 * len(iv)))]
            s["send_period_ms_max"] = 1000.0 * iv[-1]
        s["video_connected"] = self._video_connected
        s["navdata_local_port"] = self.navdata_local_port
        return s

    # ----------------------------------------------------------------- helpers

    def _core_call(self, fn, *args, default):
        """One call into the core under the lock. A bug in the core must not
        silently kill a socket thread: it is logged with its traceback,
        counted and reported, and the thread goes on."""
        try:
            with self._lock:
                return fn(*args)
        except Exception as exc:   # noqa: BLE001 - last line of defence of a socket thread
            log.exception("link: internal error in %s", getattr(fn, "__name__", fn))
            self._trouble("internal_error", f"internal error in LinkCore.{getattr(fn, '__name__', fn)}: "
                          f"{type(exc).__name__}: {exc}", "error")
            return default

    def _emit(self, msgs: list[Message]) -> None:
        if not msgs:
            return
        with self._cond:
            self._queue.extend(msgs)
            overflow = len(self._queue) - MAX_QUEUED
            for _ in range(max(0, overflow)):
                self._queue.popleft()          # nobody polls: keep the newest, count the loss
            self._cond.notify_all()
            if self._wake_w >= 0:
                try:
                    os.write(self._wake_w, b"\x01")
                except BlockingIOError:
                    pass                       # full: it is readable already
        if overflow > 0:
            with self._stats_lock:
                self._counts["queue_dropped"] = self._counts.get("queue_dropped", 0) + overflow

    def _inc(self, name: str) -> int:
        with self._stats_lock:
            self._counts[name] = n = self._counts.get(name, 0) + 1
        return n

    def _trouble(self, name: str, text: str, severity: str = "warning", active: bool = True) -> None:
        """Log, count and report a socket problem (one Event/log line per name per second)."""
        n = self._inc(name)
        now = time.monotonic()
        with self._stats_lock:
            last = self._event_last.get(name)
            if last is not None and now - last < 1.0:
                return
            self._event_last[name] = now
        full = text if n == 1 else f"{text} ({n} so far)"
        (log.info if severity == "info" else log.warning)("link %s: %s", name, full)
        self._emit([event("link", now, name, full, kind="error" if severity != "info" else "info", severity=severity,
                          active=active)])

    # --------------------------------------------------------------- send loop

    def _send_loop(self) -> None:
        period = self.settings.link.send_period_s
        d = self.settings.drone
        target = (d.host, d.at_port)
        next_t = time.monotonic()
        last_sent: float | None = None
        while self._running.is_set():
            woke = self._wake.wait(max(0.0, next_t - time.monotonic()))
            if not self._running.is_set():
                break
            self._wake.clear()
            if woke and last_sent is not None:
                with self._lock:
                    gap_s = getattr(self.core, "urgent_gap_s", 0.0) if getattr(self.core, "urgent", False) else 0.0
                hold_s = last_sent + gap_s - time.monotonic()
                if hold_s > 0 and self._wake.wait(hold_s):     # an emergency during the hold ends it
                    self._wake.clear()
            now = time.monotonic()
            datagrams = self._core_call(self.core.datagrams_due, now, default=[])
            outputs = self._core_call(self.core.drain_outputs, default=[])
            for dgram in datagrams:
                try:
                    self._at_sock.sendto(dgram, target)
                except OSError as exc:
                    self._trouble("at_send_failed", f"cannot send AT commands to {target[0]}:{target[1]}: "
                                  f"{exc.strerror or exc}", "error")
            self._emit(outputs)
            if last_sent is not None:
                with self._stats_lock:
                    self._send_intervals.append(now - last_sent)
            last_sent = now
            if woke:
                next_t = now + period        # an urgent send restarts the cadence
            else:
                next_t += period
                if next_t < now - period:    # we fell far behind (suspend, overload): do not burst
                    self._inc("send_overruns")
                    next_t = now + period

    # ------------------------------------------------------------------ navdata

    def _open_navdata(self) -> socket.socket | None:
        d = self.settings.drone
        try:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.settimeout(RECV_TIMEOUT_S)
            sock.connect((d.host, d.navdata_port))
            self.navdata_local_port = sock.getsockname()[1]
            return sock
        except OSError as exc:
            self._trouble("navdata_socket", f"cannot open the navdata socket to {d.host}:{d.navdata_port}: "
                          f"{exc.strerror or exc}", "error")
            return None

    def _navdata_loop(self) -> None:
        d = self.settings.drone
        timeout = self.settings.link.navdata_timeout_s
        sock = None
        last_init = -1e9
        silent_reported = False
        started = time.monotonic()
        while self._running.is_set():
            if sock is None:
                sock = self._open_navdata()
                if sock is None:
                    time.sleep(self.settings.link.reconnect_s)
                    continue
            now = time.monotonic()
            last = self._navdata_last_t
            silent = last is None or now - last > timeout
            if silent and now - last_init >= NAVDATA_INIT_PERIOD_S:
                with self._lock:
                    init = self.core.navdata_init_bytes()
                try:
                    sock.send(init)
                except OSError as exc:
                    self._trouble("navdata_unreachable", f"drone navdata port {d.host}:{d.navdata_port} "
                                  f"unreachable: {exc.strerror or exc}", "error")
                last_init = now
                self._inc("navdata_inits")
                if last is not None and not silent_reported:
                    silent_reported = True
                    self._trouble("navdata_silent", f"no navdata for {timeout:g} s: restarting navdata", "warning")
                elif last is None and now - started > 2.0 and not silent_reported:
                    silent_reported = True
                    self._trouble("navdata_silent", f"no navdata from {d.host}:{d.navdata_port} yet "
                                  "(is the drone on and reachable?)", "warning")
            try:
                data = sock.recv(65535)
            except socket.timeout:
                continue
            except OSError as exc:
                # connected UDP reports an ICMP port-unreachable here: nobody listens at the drone's port
                self._trouble("navdata_unreachable", f"drone navdata port {d.host}:{d.navdata_port} "
                              f"unreachable: {exc.strerror or exc}", "error")
                time.sleep(RECV_TIMEOUT_S)
                continue
            t_arrival = time.monotonic()
            if silent_reported:
                silent_reported = False
                self._trouble("navdata_restored", "navdata arriving again", "info", active=False)
            self._navdata_last_t = t_arrival
            self._emit(self._core_call(self.core.on_navdata, data, t_arrival, default=[]))
        if sock is not None:
            sock.close()

    # -------------------------------------------------------------------- video

    def _sleep(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while self._running.is_set() and time.monotonic() < end:
            time.sleep(min(0.05, max(0.0, end - time.monotonic())))

    def _video_loop(self) -> None:
        d = self.settings.drone
        where = f"{d.host}:{d.video_port}"
        while self._running.is_set():
            try:
                sock = socket.create_connection((d.host, d.video_port), timeout=1.0)
            except OSError as exc:
                self._trouble("video_connect_failed", f"cannot connect to the video port {where}: "
                              f"{exc.strerror or exc}; retrying every {self.settings.link.reconnect_s:g} s", "warning")
                self._sleep(self.settings.link.reconnect_s)
                continue
            sock.settimeout(RECV_TIMEOUT_S)
            with self._lock:
                self.core.video_reconnected()
            self._video_connected = True
            self._inc("video_connects")
            log.info("link: video connected to %s", where)
            last_data = time.monotonic()
            reason = ""
            while self._running.is_set():
                try:
                    data = sock.recv(65536)
                except socket.timeout:
                    if time.monotonic() - last_data > VIDEO_IDLE_S:
                        reason = f"no video for {VIDEO_IDLE_S:g} s"
                        break
                    continue
                except OSError as exc:
                    reason = f"video socket error: {exc.strerror or exc}"
                    break
                if not data:
                    reason = "the drone closed the video connection"
                    break
                last_data = t_arrival = time.monotonic()
                self._emit(self._core_call(self.core.on_video, data, t_arrival, default=[]))
            sock.close()
            self._video_connected = False
            if self._running.is_set():
                self._trouble("video_dropped", f"{reason} ({where}); reconnecting in "
                              f"{self.settings.link.reconnect_s:g} s", "warning")
                self._sleep(self.settings.link.reconnect_s)

    # ------------------------------------------------------------------ control

    def _control_loop(self) -> None:
        d = self.settings.drone
        where = f"{d.host}:{d.control_port}"
        reported = False
        while self._running.is_set():
            try:
                sock = socket.create_connection((d.host, d.control_port), timeout=1.0)
            except OSError as exc:
                if not reported:
                    reported = True
                    self._trouble("control_connect_failed", f"cannot connect to the config port {where}: "
                                  f"{exc.strerror or exc}; the configuration will not be read back", "info")
                self._sleep(self.settings.link.reconnect_s)
                continue
            sock.settimeout(RECV_TIMEOUT_S)
            self._inc("control_connects")
            while self._running.is_set():
                try:
                    data = sock.recv(65536)
                except socket.timeout:
                    continue
                except OSError:
                    break
                if not data:
                    break
                self._emit(self._core_call(self.core.on_control, data, time.monotonic(), default=[]))
            sock.close()
            self._sleep(self.settings.link.reconnect_s)

"""The supervisor: the daemon's parent process that owns the bus and the stage processes.

Called by `dronehold daemon` (and `dronehold demo`, tests). It

- runs the bus: an XSUB (stages publish into `bus_sub`) / XPUB (stages
  subscribe on `bus_pub`) proxy in a thread (`zmq.proxy_steerable`, in C).
  Why a proxy and not per-stage PUB sockets: every process, local or
  remote, needs only the two bus addresses; a restarted stage reconnects to
  the same place with no rewiring; the daemon sees all traffic in one spot.
  The price is one extra hop (≈ 0.1 ms here);
- starts one process per stage with multiprocessing's "forkserver" context:
  the fork server is a fresh interpreter that only imports the stage modules
  (STAGE_MODULES: numpy, OpenCV, SciPy, PyAV) and then forks a child per start,
  so no zmq context crosses a fork and a restart does not pay those imports
  again (seconds on a loaded 2-core computer; the restarted stage's gap is the
  flight's), watches their Heartbeats on the bus and their
  exit codes, and restarts a crashed stage — or kills and restarts one that
  went silent for `stage_hung_s` — after `restart_backoff_s`, doubling per
  restart up to `restart_backoff_max_s` (reset after a stable minute);
- publishes its own Heartbeat (stage "supervisor") whose info holds every
  stage's state and restart count, so the api's status and telemetry show them;
- on SIGTERM/SIGINT: if navdata says the drone is flying, publishes a land
  request (to the controller and the link) and waits up to `land_timeout_s`
  for ctrl_state "landed"; then stops every stage (SIGTERM, then SIGKILL);
- starts a restarted stage with `StageSpec.restart` = its restart count, so it
  resumes instead of starting empty (docs/restart.md), and gives the stages a
  checkpoint folder (`[runtime] checkpoint_dir`, default runtime_dir/checkpoint)
  that it empties at start: checkpoints serve restarts within one daemon run;
- talks to systemd (READY=1 once every stage has sent a heartbeat,
  WATCHDOG=1 at half WatchdogSec, STATUS=one line).
"""

from __future__ import annotations

import dataclasses
import errno
import fcntl
import logging
import multiprocessing as mp
import os
import shutil
import signal
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zmq

from dronehold.config import Settings
from dronehold.errors import ConfigError, DroneholdError, MessageError
from dronehold.messages import Heartbeat, Navdata, OperatorRequest, event
from dronehold.transport import bus as busmod
from dronehold.transport import endpoints as paths
from dronehold.transport.curve import secure_server, stop_authenticator
from dronehold.transport.endpoints import bind
from dronehold.runtime.notify import Notifier
from dronehold.runtime.process import StageSpec, run_stage

log = logging.getLogger(__name__)

# imported once by the fork server (see the module docstring); a module missing here only costs time
STAGE_MODULES = ("dronehold.runtime.process", "dronehold.api.server", "dronehold.link.io", "dronehold.tracker.stage",
                 "dronehold.mapper.stage", "dronehold.ekf.stage", "dronehold.controller.stage", "dronehold.api.stage",
                 "dronehold.recorder.stage")
STARTUP_GRACE_S = 30.0      # first heartbeat may take this long (imports: opencv, scipy, PyAV on 2 cores)
STABLE_S = 60.0             # a stage up this long gets its backoff reset
FLYING_MAJORS = (3, 4, 6, 7, 9)   # flying, hovering, taking off, go-to-fix, looping
LANDED_MAJOR = 2


@dataclass
class Child:
    spec: StageSpec
    backoff_s: float
    process: mp.process.BaseProcess | None = None
    state: str = "stopped"          # starting | running | backoff | stopped
    restarts: int = 0
    started_at: float = 0.0
    restart_at: float = 0.0
    last_heartbeat: float = -1.0    # supervisor clock at receipt
    heartbeat: Heartbeat | None = None
    exitcode: int | None = None
    reasons: list[str] = field(default_factory=list)

    @property
    def pid(self) -> int:
        return (self.process.pid or 0) if self.process is not None else 0


class _Proxy:
    """XSUB/XPUB forwarder in a thread; TERMINATE on the control socket stops it."""

    def __init__(self, ctx: zmq.Context, eps: dict[str, str], keys_dir: str) -> None:
        self.ctx = ctx
        self.xsub = ctx.socket(zmq.XSUB)
        self.xpub = ctx.socket(zmq.XPUB)
        for s, key in ((self.xsub, "bus_sub"), (self.xpub, "bus_pub")):
            s.setsockopt(zmq.LINGER, 0)
            s.setsockopt(zmq.SNDHWM, busmod.BUS_HWM)
            s.setsockopt(zmq.RCVHWM, busmod.BUS_HWM)
            secure_server(ctx, s, eps[key], keys_dir, "runtime.bus_endpoint")
            bind(s, eps[key], "runtime.bus_endpoint")
        self._ctl_addr = f"inproc://bus-control-{id(self)}"
        self._ctl = ctx.socket(zmq.PAIR)
        self._ctl.bind(self._ctl_addr)
        self.thread = threading.Thread(target=self._run, name="bus-proxy", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        ctl = self.ctx.socket(zmq.PAIR)
        ctl.connect(self._ctl_addr)
        try:
            zmq.proxy_steerable(self.xsub, self.xpub, None, ctl)
        except zmq.ZMQError as exc:
            if exc.errno != zmq.ETERM:
                log.error("bus proxy stopped: %s", exc)
        finally:
            ctl.close(0)

    def stop(self) -> None:
        if self.thread.is_alive():
            self._ctl.send(b"TERMINATE")
            self.thread.join(2.0)
        for s in (self._ctl, self.xsub, self.xpub):
            s.close(0)


def check_free(endpoint: str, key: str) -> None:
    """A clear start-up error when a tcp endpoint is taken (the api process binds later)."""
    hp = paths.tcp_host_port(endpoint)
    if hp is None:
        return
    host, port = hp
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind((host, port))
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                raise DroneholdError(f"{key} {endpoint}: address already in use (is another daemon running?)") from None
            raise DroneholdError(f"{key} {endpoint}: cannot bind: {exc.strerror}") from None


def check_security(settings: Settings, eps: dict[str, str]) -> None:
    """Every network endpoint needs CURVE keys; present keys must load."""
    from dronehold.transport import curve as curve_keys
    keys_dir = settings.runtime.curve_keys_dir
    for key, ep in eps.items():
        if ep.startswith("tcp://") and not keys_dir and not paths.is_loopback(ep):
            raise ConfigError(f"runtime endpoint {key} {ep} is a network endpoint: set [runtime] curve_keys_dir "
                              f"(generate keys with `dronehold keys --dir DIR`)")
    if keys_dir and any(ep.startswith("tcp://") for ep in eps.values()):
        curve_keys.server_keys(keys_dir)


class Supervisor:
    def __init__(self, settings: Settings, specs: list[StageSpec], notifier: Notifier | None = None) -> None:
        if not settings.runtime.checkpoint_dir:
            settings = settings.replace(runtime={"checkpoint_dir": str(paths.runtime_dir(settings) / "checkpoint")})
        self.settings = settings
        self.endpoints = paths.endpoints(settings)
        check_security(settings, self.endpoints)
        self.children = {s.name: Child(s, settings.runtime.restart_backoff_s) for s in specs}
        self.notifier = notifier or Notifier()
        self.mp = mp.get_context("forkserver")
        self.mp.set_forkserver_preload(list(STAGE_MODULES))
        self.ctx: zmq.Context | None = None
        self.proxy: _Proxy | None = None
        self.stop_requested = False
        self.force_stop = False
        self.navdata: Navdata | None = None
        self.nav_sub: zmq.Socket | None = None
        self.ready_sent = False
        self.started = 0.0
        self._lock_fd: int | None = None
        self._hb_seq = 0
        self._next_hb = 0.0
        self._next_watchdog = 0.0
        self._next_status = 0.0

    # ------------------------------------------------------------- start-up
    def _lock(self) -> None:
        path = paths.runtime_dir(self.settings) / "daemon.lock"
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            other = Path(path).read_text().strip() or "?"
            os.close(fd)
            raise DroneholdError(f"another dronehold daemon (pid {other}) is running in {path.parent}") from None
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
        self._lock_fd = fd
        # a previous run's checkpoints describe another flight: a first start is fresh
        shutil.rmtree(self.settings.runtime.checkpoint_dir, ignore_errors=True)

    def start(self) -> None:
        self._lock()
        try:
            check_free(self.endpoints["api"], "runtime.api_endpoint")
            check_free(self.endpoints["telemetry"], "runtime.telemetry_endpoint")
            self.ctx = zmq.Context()
            self.proxy = _Proxy(self.ctx, self.endpoints, self.settings.runtime.curve_keys_dir)
            # the supervisor is a bus client like a stage: on a CURVE bus it needs the client keys too
            keys_dir = self.settings.runtime.curve_keys_dir
            self.pub = busmod.bus_socket(self.ctx, zmq.PUB, self.endpoints["bus_sub"], keys_dir)
            self.pub.connect(self.endpoints["bus_sub"])
            self.hb_sub = busmod.bus_socket(self.ctx, zmq.SUB, self.endpoints["bus_pub"], keys_dir)
            self.hb_sub.setsockopt(zmq.SUBSCRIBE, busmod.topic(Heartbeat))
            self.hb_sub.connect(self.endpoints["bus_pub"])
            self.nav_sub = busmod.bus_socket(self.ctx, zmq.SUB, self.endpoints["bus_pub"], keys_dir)
            self.nav_sub.setsockopt(zmq.CONFLATE, 1)
            self.nav_sub.setsockopt(zmq.SUBSCRIBE, busmod.topic(Navdata))
            self.nav_sub.connect(self.endpoints["bus_pub"])
        except BaseException:
            self.close()
            raise
        self.started = time.monotonic()
        for child in self.children.values():
            self._spawn(child)
        self.notifier.status(f"starting {len(self.children)} stages")

    def _spawn(self, child: Child) -> None:
        spec = dataclasses.replace(child.spec, restart=child.restarts)
        child.process = self.mp.Process(target=run_stage, name=f"dronehold-{child.spec.name}",
                                        args=(spec, self.settings, self.endpoints, os.getpid()), daemon=False)
        child.process.start()
        child.state = "starting"
        child.started_at = time.monotonic()
        child.heartbeat = None
        child.exitcode = None
        log.info("started %s (pid %d)", child.spec.name, child.pid)

    # ---------------------------------------------------------------- watch
    def _receive(self) -> None:
        now = time.monotonic()
        for _ in range(1000):
            try:
                frame = self.hb_sub.recv(zmq.NOBLOCK)
            except zmq.Again:
                break
            try:
                hb = busmod.unpack(frame)
            except MessageError:
                continue
            child = self.children.get(hb.stage) if isinstance(hb, Heartbeat) else None
            if child is None or child.process is None or hb.pid != child.process.pid:
                continue        # the supervisor's own, a remote stage's, or a stale process's
            child.heartbeat = hb
            child.last_heartbeat = now
            if child.state == "starting":
                child.state = "running"
                if child.restarts:
                    self._stage_event(child.spec.name, True, f"running again (restart {child.restarts})")
                log.info("%s is up (first heartbeat %.1f s after start)", child.spec.name, now - child.started_at)

    def _newest_navdata(self) -> Navdata | None:
        """The newest navdata, read when asked: its CONFLATE SUB is not polled (200 Hz of
        wake-ups and decodes for the few questions a second flying/landed/status ask)."""
        if self.nav_sub is not None and self.ctx is not None:
            try:
                msg = busmod.unpack(self.nav_sub.recv(zmq.NOBLOCK))
                if isinstance(msg, Navdata):
                    self.navdata = msg
            except (zmq.ZMQError, MessageError):      # nothing new (Again), or a bad frame
                pass
        return self.navdata

    def _stage_event(self, name: str, up: bool, text: str) -> None:
        """Event(kind="stage"): the controller hovers at once when a stage it
        needs goes down, without waiting for the heartbeat timeout."""
        self._hb_seq += 1
        ev = event("supervisor", time.monotonic(), name, f"{name} {text}", kind="stage", active=up,
                   severity="info" if up else "warning").replace(seq=self._hb_seq)
        try:
            self.pub.send(busmod.pack(ev), zmq.NOBLOCK)
        except zmq.ZMQError:
            pass

    def _fail(self, child: Child, why: str, now: float) -> None:
        child.reasons = (child.reasons + [why])[-5:]
        self._stage_event(child.spec.name, False, why)
        if self.stop_requested:
            child.state = "stopped"
            return
        if now - child.started_at > STABLE_S:
            child.backoff_s = self.settings.runtime.restart_backoff_s
        child.state = "backoff"
        child.restart_at = now + child.backoff_s
        log.warning("%s %s; restart %d in %.1f s", child.spec.name, why, child.restarts + 1, child.backoff_s)
        child.backoff_s = min(max(child.backoff_s * 2, 0.05), self.settings.runtime.restart_backoff_max_s)

    def _check_children(self) -> None:
        now = time.monotonic()
        hung_s = self.settings.runtime.stage_hung_s
        for child in self.children.values():
            p = child.process
            if child.state in ("starting", "running") and p is not None:
                if p.exitcode is not None:
                    child.exitcode = p.exitcode
                    p.join(0)
                    self._fail(child, f"exited with code {p.exitcode}", now)
                elif child.state == "running" and now - child.last_heartbeat > hung_s:
                    self._kill(p)
                    child.exitcode = p.exitcode
                    self._fail(child, f"silent for {now - child.last_heartbeat:.1f} s (hung), killed", now)
                elif child.state == "starting" and now - child.started_at > STARTUP_GRACE_S:
                    self._kill(p)
                    self._fail(child, f"sent no heartbeat within {STARTUP_GRACE_S:.0f} s of starting, killed", now)
            elif child.state == "backoff" and now >= child.restart_at and not self.stop_requested:
                child.restarts += 1
                self._spawn(child)

    @staticmethod
    def _kill(p: mp.process.BaseProcess) -> None:
        p.kill()
        p.join(2.0)

    def flying(self) -> bool:
        nd = self._newest_navdata()
        if nd is None or time.monotonic() - (nd.t_arrival or nd.t) > 2.0:
            return False
        return (nd.ctrl_state >> 16) in FLYING_MAJORS or bool(nd.state & 1)

    def landed(self) -> bool:
        nd = self._newest_navdata()
        return nd is None or (nd.ctrl_state >> 16) == LANDED_MAJOR

    def stage_table(self) -> dict:
        now = time.monotonic()
        return {name: {"state": c.state, "restarts": c.restarts, "pid": c.pid,
                       "exitcode": c.exitcode if c.exitcode is not None else 0,
                       "uptime_s": now - c.started_at if c.state == "running" else 0.0,
                       "last_failure": c.reasons[-1] if c.reasons else ""}
                for name, c in self.children.items()}

    def status_line(self) -> str:
        running = sum(c.state == "running" for c in self.children.values())
        restarts = sum(c.restarts for c in self.children.values())
        down = [n for n, c in self.children.items() if c.state != "running"]
        text = f"{running}/{len(self.children)} stages running, {restarts} restarts"
        if down:
            text += f"; waiting for {', '.join(down)}"
        if self._newest_navdata() is not None:
            text += f"; drone {'flying' if self.flying() else 'on the ground'}, battery {self.navdata.battery_pct}%"
        return text

    def _periodic(self) -> None:
        now = time.monotonic()
        if now >= self._next_hb:
            self._next_hb = now + self.settings.runtime.heartbeat_s
            self._hb_seq += 1
            hb = Heartbeat(t=now, seq=self._hb_seq, stage="supervisor", pid=os.getpid(), cpu_s=time.process_time(),
                           info={"stages": self.stage_table(), "flying": self.flying()})
            self.pub.send(busmod.pack(hb), zmq.NOBLOCK)
        if not self.ready_sent and (all(c.state == "running" for c in self.children.values())
                                    or now - self.started > STARTUP_GRACE_S):
            self.ready_sent = True
            self.notifier.ready()
            self._next_status = now       # say at once what is running
            log.info("daemon ready: %s", self.status_line())
        if self.notifier.watchdog_period_s and now >= self._next_watchdog:
            self._next_watchdog = now + self.notifier.watchdog_period_s
            self.notifier.watchdog()
        if now >= self._next_status:
            self._next_status = now + 1.0
            self.notifier.status(self.status_line())

    def poll(self, timeout_s: float = 0.05) -> None:
        """One round of supervision: heartbeats in, children checked, heartbeat out."""
        zmq.select([self.hb_sub], [], [], timeout_s)
        self._receive()
        self._check_children()
        self._periodic()

    def wait_running(self, timeout_s: float, names: list[str] | None = None) -> bool:
        """Supervise until the named (default: all) stages are running."""
        deadline = time.monotonic() + timeout_s
        want = names or list(self.children)
        while time.monotonic() < deadline:
            self.poll(0.05)
            if all(self.children[n].state == "running" for n in want):
                return True
        return False

    # ------------------------------------------------------------- shutdown
    def request_stop(self, *_args) -> None:
        if self.stop_requested:
            self.force_stop = True       # a second Ctrl-C: stop without waiting for the landing
        self.stop_requested = True

    def install_signals(self) -> None:
        signal.signal(signal.SIGTERM, self.request_stop)
        signal.signal(signal.SIGINT, self.request_stop)

    def run(self, seconds: float | None = None) -> None:
        """Supervise until SIGTERM/SIGINT (or `seconds`), then land and stop."""
        end = time.monotonic() + seconds if seconds else float("inf")
        while not self.stop_requested and time.monotonic() < end:
            self.poll(0.05)
        self.shutdown()

    def land_first(self) -> bool:
        """Ask for a landing and wait up to land_timeout_s; True when landed."""
        if not self.flying():
            return True
        self.notifier.status("landing before stopping")
        log.info("drone is flying: landing before stopping (up to %.0f s)", self.settings.runtime.land_timeout_s)
        deadline = time.monotonic() + self.settings.runtime.land_timeout_s
        n = 0
        next_send = 0.0
        while time.monotonic() < deadline and not self.force_stop:
            if time.monotonic() >= next_send:
                n += 1
                next_send = time.monotonic() + 0.5      # repeated: a restarting controller must get one too
                req = OperatorRequest(t=time.monotonic(), seq=n, request_id=f"supervisor-land-{n}",
                                      client="supervisor", action="land")
                self.pub.send(busmod.pack(req), zmq.NOBLOCK)
            self.poll(0.05)
            if self.landed():
                log.info("landed")
                return True
        log.warning("not landed after %.1f s; stopping anyway", self.settings.runtime.land_timeout_s)
        return False

    def shutdown(self) -> None:
        self.stop_requested = True
        self.notifier.stopping()
        if self.ctx is not None:
            self.land_first()
        for child in self.children.values():
            if child.process is not None and child.process.exitcode is None:
                child.process.terminate()
        deadline = time.monotonic() + 3.0
        for child in self.children.values():
            p = child.process
            if p is not None:
                p.join(max(0.0, deadline - time.monotonic()))
                if p.exitcode is None:
                    log.warning("%s did not stop on SIGTERM: killed", child.spec.name)
                    self._kill(p)
            child.state = "stopped"
        self.close()
        log.info("daemon stopped")

    def close(self) -> None:
        if self.proxy is not None:
            self.proxy.stop()
            self.proxy = None
        if self.ctx is not None:
            stop_authenticator(self.ctx)
            self.ctx.destroy(linger=0)
            self.ctx = None
        self.notifier.close()
        if self._lock_fd is not None:
            os.close(self._lock_fd)
            self._lock_fd = None

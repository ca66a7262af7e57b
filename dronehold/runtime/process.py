"""The process runtime: runs one stage in its own OS process on the ZeroMQ bus.

The supervisor (`dronehold.runtime.supervisor`) starts `run_stage(spec,
settings, endpoints)` in a child made by multiprocessing's "forkserver" context
(a zmq context must never cross a fork: the fork server never opens one). A remote host runs the same function
in the foreground (`dronehold daemon --join mapper`).

`StageRunner` is the loop around a `dronehold.stage.Stage`: it subscribes to
exactly the stage's `inputs` (a CONFLATE SUB per `latest_only` type), feeds
each decoded message to `handle`, publishes what comes back, calls `tick(now)`
at `tick_hz` on the host monotonic clock and sends a `Heartbeat` every
`runtime.heartbeat_s` (CPU time, messages in/out, dropped = malformed input +
`DroneholdError`s from `handle` + sequence gaps on inputs where every message
counts). An exception other than DroneholdError is a bug: the process exits
and the supervisor restarts it.

A stage may also declare `side_inputs` ({endpoint: message classes}): PUB
sockets outside the bus whose frames are plain `messages.encode` bytes — the
simulator's ground truth for the recorder (`[recorder] truth_endpoint`). What
comes in there goes to that stage's `handle` only and is never put on the bus,
so no pipeline stage can consume it.

The runner is the publisher, so it stamps `seq` per message type; a jump in
the seq of a single-publisher input (navdata, commands, states, ...) means the
bus dropped messages on the way (high-water mark), and counts as dropped.

`LinkRunner` wraps `LinkIO` instead of a Stage: `poll()` output is published;
bus Commands / OperatorRequests and the dedicated emergency socket (a PULL the
api process PUSHes to, so emergency never waits behind the bus) go to
`submit()`. Latency from frame / navdata arrival to the command, at hand-off
and on the wire, is measured by the link core's own meter
(`dronehold.link.latency.LatencyMeter`, `LinkCore.latency`) and published in
the heartbeat as `info["latency_ms"]`; a core without one (a test's fake) is
metered here at hand-off.

Restart as resume (docs/restart.md): the supervisor starts a restarted stage
with `StageSpec.restart` > 0. Its runner then publishes `StageJoined` (every
JOIN_REPEAT_S) and waits, reading nothing else, for a `Snapshot` from each
stage in the stage's `resume_from` and for its own StageJoined to come back
(then its PUB is connected: a message sent earlier could be lost, and the
resume Event and outputs must arrive), at most RESUME_WAIT_S; then it calls
`stage.resume` with what came and publishes the one Event that says what the
stage resumed from (`stage.resume_event`). Its inputs queue meanwhile (the
CONFLATE ones keep their newest). Every runner answers a StageJoined that
names its stage with `stage.snapshot(joiner)`; the snapshot SUB exists only
while joining, so a snapshot (the whole map for the tracker) costs nothing to
the stages that do not wait for it.

Children ignore SIGINT (Ctrl-C reaches the whole process group, and the
supervisor must be able to land the drone first), stop on SIGTERM and exit
when their parent is gone.
"""

from __future__ import annotations

import logging
import os
import resource
import signal
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import zmq

from dronehold.config import Settings
from dronehold.errors import DroneholdError, MessageError
from dronehold.link.latency import LatencyMeter
from dronehold.messages import decode as decode_message
from dronehold.messages import (Command, Event, Heartbeat, Keyframe, LinkBytes, MapUpdate, Message, Navdata,
                                OperatorRequest, PredictedState, Snapshot, StageJoined, State, VisualPose)
from dronehold.runtime.lifeline import die_with_parent
from dronehold.transport import bus as busmod
from dronehold.stage import JOIN_REPEAT_S, RESUME_WAIT_S, LinkStage, Resumed, Stage, load_class, resume_event

log = logging.getLogger(__name__)

# types only one stage publishes: a seq gap on them is a loss on the bus
SINGLE_PUBLISHER = (Navdata, Command, State, PredictedState, VisualPose, Keyframe, MapUpdate, LinkBytes)
MAX_BATCH = 500          # messages drained from one socket before ticks/heartbeats get a turn
DEFERRED_MAX_S = 0.25    # deferred inputs are read at least this often (a quiet stage's queue stays short)


@dataclass(frozen=True)
class StageSpec:
    """What one stage process runs. The composition (which stages form the daemon)
    is the caller's (`dronehold.app.daemon`); the runtime only builds what it names."""
    name: str
    target: str                  # "module:Class" of the stage (the link: its core)
    runner: str = "dronehold.runtime.process:StageRunner"   # "module:Class" whose build(spec, ...) makes the runner
    replay_file: str = ""        # link only: feed this recording instead of talking to a drone
    replay_slowdown: float = 0.0  # with replay_file: real time x this (0 = [application] slowdown_times)
    restart: int = 0             # how many times the supervisor restarted this stage (> 0: resume)


class _Stop:
    """SIGTERM -> a flag the loop checks; SIGINT ignored (the supervisor decides)."""

    def __init__(self) -> None:
        self.requested = False

    def install(self) -> None:
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, lambda *_: setattr(self, "requested", True))


class StageRunner:
    @classmethod
    def build(cls, spec: "StageSpec", settings: Settings, endpoints: dict[str, str]) -> "StageRunner":
        return cls(spec.name, load_class(spec.target)(settings), settings, endpoints, resuming=spec.restart > 0)

    def __init__(self, name: str, stage: Stage, settings: Settings, endpoints: dict[str, str],
                 ctx: zmq.Context | None = None, inputs: tuple | None = None, latest_only: tuple | None = None,
                 resuming: bool = False) -> None:
        self.name = name
        self.stage = stage
        self.settings = settings
        self.endpoints = endpoints
        self.ctx = ctx or zmq.Context()
        self.stop = _Stop()
        self.parent_pid = os.getppid()
        self.inputs = tuple(inputs if inputs is not None else stage.inputs)
        latest = tuple(latest_only if latest_only is not None else stage.latest_only)
        deferred = tuple(c for c in stage.deferred if c in self.inputs)
        # every runner hears StageJoined: it may own what a restarted stage needs
        self.bus = busmod.BusSockets(self.ctx, endpoints["bus_sub"], endpoints["bus_pub"], (*self.inputs, StageJoined),
                                     latest, curve_dir=settings.runtime.curve_keys_dir, deferred=deferred)
        self.poller = zmq.Poller()
        for s in self.bus.subs:
            self.poller.register(s, zmq.POLLIN)
        self._deferred_socks = list(self.bus.deferred_subs)   # read in take_deferred, never polled
        self._urgent: set[zmq.Socket] = set()      # drained before the deferred inputs (the api's requests)
        self._passthrough = bool(stage.passthrough)
        self._side: dict[zmq.Socket, tuple] = {}      # side-input SUB -> the message classes it may carry
        for endpoint, types in dict(stage.side_inputs).items():
            self._add_side_input(endpoint, tuple(types))
        self._gap_types = {c.TYPE for c in self.inputs if c in SINGLE_PUBLISHER and c not in latest}
        self._last_seq: dict[str, int] = {}
        self._out_seq: dict[str, int] = {}
        self.msgs_in = self.msgs_out = 0
        self.malformed = self.handle_errors = self.gaps = self.send_drops = 0
        self._last_error_log = -1e9
        self._hb_seq = 0
        tick_hz = float(stage.tick_hz or 0.0)
        self.tick_period_s = 1.0 / tick_hz if tick_hz > 0 else 0.0
        now = time.monotonic()
        self.next_tick = now + self.tick_period_s if self.tick_period_s else float("inf")
        self.next_heartbeat = now      # first heartbeat at once: the supervisor waits for it
        self.next_deferred = now + DEFERRED_MAX_S if self._deferred_socks else float("inf")
        # joining (a restart): the snapshot SUB, what came, until when, next StageJoined
        self._join_sub: zmq.Socket | None = None
        self._snapshots: dict[str, dict] = {}
        self._join_deadline = self._next_join = 0.0
        self._heard_self = False             # our own StageJoined came back through the bus
        self._resume_pending = resuming      # started in the first periodic(), once subclasses are set up

    # ---------------------------------------------------------------- resume
    @property
    def joining(self) -> bool:
        return self._join_sub is not None

    def _start_join(self, now: float) -> None:
        self._join_sub = self.bus.open_sub(self.ctx, (Snapshot, StageJoined))
        self._join_deadline = now + RESUME_WAIT_S
        self._next_join = now

    def _join_step(self, now: float) -> None:
        """Repeat StageJoined until every source answered and it came back, or the wait is over."""
        missing = [s for s in self.stage.resume_from if s not in self._snapshots]
        if (not missing and self._heard_self) or now >= self._join_deadline:
            self._resume(now)
        elif now >= self._next_join:
            self._next_join = now + JOIN_REPEAT_S
            self.send_bus(StageJoined(t=now, stage=self.name, pid=os.getpid(), sources=missing))

    def _take_snapshots(self) -> None:
        for _ in range(MAX_BATCH):
            try:
                frame = self._join_sub.recv(zmq.NOBLOCK)
            except zmq.Again:
                return
            msg = self.receive(frame)
            mine = isinstance(msg, (Snapshot, StageJoined)) and msg.stage == self.name and msg.pid == os.getpid()
            if mine and isinstance(msg, Snapshot):
                self._snapshots.setdefault(msg.source, msg.state)
            elif mine:
                self._heard_self = True

    def _resume(self, now: float) -> None:
        if self._join_sub is not None:
            self._join_sub.close(0)
            self._join_sub = None
        missing = tuple(s for s in self.stage.resume_from if s not in self._snapshots)
        try:
            resumed = self.stage.resume(self._snapshots, now)
        except DroneholdError as exc:      # an unusable snapshot: today's fresh start
            resumed = Resumed(f"snapshot unusable ({exc}): started fresh", fresh=True)
        self._snapshots = {}
        self.publish([*resumed.out, resume_event(self.name, resumed, now, missing)])
        log.info("%s: %s", self.name, resumed.text)

    def answer_join(self, joined: StageJoined) -> None:
        if self.name not in joined.sources:
            return
        try:
            state = self.stage.snapshot(joined.stage)
        except DroneholdError as exc:
            self._error(f"no snapshot for {joined.stage}: {exc}")
            return
        if state is not None:
            self.send_bus(Snapshot(t=time.monotonic(), stage=joined.stage, pid=joined.pid, source=self.name,
                                   state=state))

    # ---------------------------------------------------------------- output
    def publish(self, msgs: list[Message]) -> None:
        for msg in msgs:
            self.route(msg)

    def route(self, msg: Message) -> None:
        """Where an output goes; the api/link runners add their own sockets."""
        self.send_bus(msg)

    def send_bus(self, msg: Message) -> None:
        n = self._out_seq.get(msg.TYPE, 0) + 1
        self._out_seq[msg.TYPE] = n
        try:
            ok = self.bus.publish(msg, seq=n)
        except MessageError as exc:      # a stage produced an unencodable message: a bug, but keep flying
            self._error(f"output {msg.TYPE} not sent: {exc}")
            return
        if ok:
            self.msgs_out += 1
        else:
            self.send_drops += 1

    # ----------------------------------------------------------------- input
    def _add_side_input(self, endpoint: str, types: tuple) -> None:
        sub = self.ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.LINGER, 0)
        sub.setsockopt(zmq.RCVHWM, busmod.BUS_HWM)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.connect(endpoint)       # a publisher that is not up yet is reached when it binds
        self._side[sub] = types
        if all(t in self.stage.deferred for t in types):
            self._deferred_socks.append(sub)
        else:
            self.poller.register(sub, zmq.POLLIN)
        log.info("%s: side input %s (%s)", self.name, endpoint, ", ".join(t.TYPE for t in types))

    def receive_side(self, frame: bytes, types: tuple) -> Message | None:
        """One side-input frame (no bus prefix); anything but the declared types counts as malformed."""
        try:
            msg = decode_message(frame)
        except MessageError as exc:
            msg, why = None, str(exc)
        else:
            why = f"unexpected {msg.TYPE} on a side input"
        if msg is None or not isinstance(msg, types):
            self.malformed += 1
            self._error(f"side input message dropped: {why}")
            return None
        self.msgs_in += 1
        return msg

    def _error(self, text: str) -> None:
        now = time.monotonic()
        if now - self._last_error_log > 1.0:       # one log line a second at most
            self._last_error_log = now
            log.warning("%s: %s", self.name, text)

    def receive(self, frame: bytes) -> Message | None:
        try:
            msg = busmod.unpack(frame)
        except MessageError as exc:
            self.malformed += 1
            self._error(f"malformed bus message dropped: {exc}")
            return None
        self.msgs_in += 1
        self._count_gap(msg.TYPE, msg.seq)
        return msg

    def _count_gap(self, type_name: str, seq: int) -> None:
        if type_name in self._gap_types:
            last = self._last_seq.get(type_name)
            if last is not None and seq > last + 1:
                self.gaps += seq - last - 1
            self._last_seq[type_name] = seq

    def receive_encoded(self, frame: bytes) -> tuple[str, float, int, bytes] | None:
        """A pass-through stage's bus frame: (type, t, seq, payload), not decoded (see `receive`)."""
        try:
            type_name, t, seq, payload = busmod.unpack_header(frame)
        except MessageError as exc:
            self.malformed += 1
            self._error(f"malformed bus message dropped: {exc}")
            return None
        self.msgs_in += 1
        self._count_gap(type_name, seq)
        return type_name, t, seq, payload

    def deliver_encoded(self, type_name: str, t: float, seq: int, payload: bytes) -> None:
        try:
            out = self.stage.handle_encoded(type_name, t, seq, payload)
        except DroneholdError as exc:
            self.handle_errors += 1
            self._error(f"handle_encoded({type_name}) refused: {exc}")
            return
        self.publish(out or [])

    def deliver(self, msg: Message) -> None:
        try:
            out = self.stage.handle(msg)
        except DroneholdError as exc:
            self.handle_errors += 1
            self._error(f"handle({msg.TYPE}) refused: {exc}")
            if isinstance(msg, OperatorRequest):
                # the api already acknowledged the request: tell the operator it was refused here
                self.send_bus(Event(t=time.monotonic(), source=self.name, kind="error", name="request_refused",
                                    text=f"{msg.action} ({msg.request_id}): {exc}", severity="warning"))
            return
        self.publish(out or [])

    def drain(self, sock: zmq.Socket, batch: int = MAX_BATCH) -> None:
        side = self._side.get(sock)
        for _ in range(batch):
            try:
                frame = sock.recv(zmq.NOBLOCK)
            except zmq.Again:
                return
            if side is None and self._passthrough and not frame.startswith(self._joined_prefix):
                got = self.receive_encoded(frame)
                if got is not None:
                    self.deliver_encoded(*got)
                continue
            msg = self.receive(frame) if side is None else self.receive_side(frame, side)
            if isinstance(msg, StageJoined):
                self.answer_join(msg)
            elif msg is not None:
                self.deliver(msg)

    _joined_prefix = busmod.topic(StageJoined)      # decoded even by a pass-through stage: it is answered

    def take_deferred(self) -> None:
        """What queued on the deferred inputs' sockets, all of it (a CONFLATE one holds the newest)."""
        if not self._deferred_socks:
            return
        self.next_deferred = time.monotonic() + DEFERRED_MAX_S
        for sock in self._deferred_socks:
            self.drain(sock, busmod.BUS_HWM)

    # --------------------------------------------------------------- periodic
    @property
    def dropped(self) -> int:
        return self.malformed + self.handle_errors + self.gaps + self.send_drops

    def heartbeat_info(self) -> dict:
        try:
            info = dict(self.stage.info() or {})
        except DroneholdError as exc:
            info = {"info_error": str(exc)}
        info.update({"malformed": self.malformed, "handle_errors": self.handle_errors, "bus_gaps": self.gaps,
                     "send_drops": self.send_drops,
                     "rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0})
        return info

    def heartbeat(self, now: float) -> None:
        self._hb_seq += 1
        hb = Heartbeat(t=now, stage=self.name, pid=os.getpid(), cpu_s=time.process_time(),
                       msgs_in=self.msgs_in, msgs_out=self.msgs_out, dropped=self.dropped,
                       info=self.heartbeat_info())
        self.send_bus(hb)

    def periodic(self) -> float:
        """Run due ticks and heartbeats; return seconds until the next one."""
        now = time.monotonic()
        if self._resume_pending:
            self._resume_pending = False
            self._start_join(now)
        if self.joining:
            self._join_step(now)
        if now >= self.next_tick and not self.joining:
            self.next_tick = max(self.next_tick + self.tick_period_s, now)   # no burst after a stall
            self.take_deferred()
            self.publish(self.stage.tick(now) or [])
        if now >= self.next_deferred and not self.joining:
            self.take_deferred()
        if now >= self.next_heartbeat:
            self.next_heartbeat = now + self.settings.runtime.heartbeat_s
            self.heartbeat(now)
            if os.getppid() != self.parent_pid:
                log.warning("%s: parent process gone, stopping", self.name)
                self.stop.requested = True
        due = min(self.next_tick, self.next_heartbeat, self._next_join if self.joining else self.next_deferred)
        return max(0.0, due - time.monotonic())

    def step(self, timeout_s: float) -> None:
        if self.joining:
            # nothing but snapshots until the stage resumed: its inputs wait in their queues
            if self._join_sub.poll(int(timeout_s * 1000) + 1 if timeout_s > 0 else 0):
                self._take_snapshots()
            return
        ready = [sock for sock, _ in self.poller.poll(int(timeout_s * 1000) + 1 if timeout_s > 0 else 0)]
        for sock in ready:
            if sock in self._urgent:
                self.drain(sock)
        rest = [sock for sock in ready if sock not in self._urgent]
        if rest:
            self.take_deferred()       # what the woken inputs may need (a frame's prior States) comes first
        for sock in rest:
            self.drain(sock)

    def run(self) -> None:
        self.stop.install()
        try:
            while not self.stop.requested:
                self.step(self.periodic())
        finally:
            self.close()

    def close(self) -> None:
        try:
            self.stage.close()
        finally:
            if self._join_sub is not None:
                self._join_sub.close(0)
            self.bus.close()
            for sub in self._side:
                sub.close(0)
            self.ctx.destroy(linger=0)


class LinkRunner(StageRunner):
    """The link process: LinkIO's sockets to the drone, the bus and the emergency PULL."""

    POLL_S = 0.004     # LinkIO.poll slice: bounds how long a bus command waits

    @classmethod
    def build(cls, spec: "StageSpec", settings: Settings, endpoints: dict[str, str]) -> "LinkRunner":
        core = load_class(spec.target)(settings)
        io = cls.make_io(spec, settings, core)      # started by run(), after a restarted core resumed
        return cls(spec.name, io, core, settings, endpoints, resuming=spec.restart > 0)

    @staticmethod
    def make_io(spec: "StageSpec", settings: Settings, core: Any) -> Any:
        """The drone's sockets; a replay runner feeds a recording instead."""
        from dronehold.link.io import LinkIO
        return LinkIO(settings, core)

    def __init__(self, name: str, io: Any, core: LinkStage, settings: Settings, endpoints: dict[str, str],
                 ctx: zmq.Context | None = None, resuming: bool = False) -> None:
        self.io = io
        self.core = core
        super().__init__(name, core, settings, endpoints, ctx, inputs=tuple(core.inputs), latest_only=(),
                         resuming=resuming)
        self.emergency = self.ctx.socket(zmq.PULL)
        self.emergency.setsockopt(zmq.LINGER, 0)
        self.emergency.bind(endpoints["emergency"])
        self.poller.register(self.emergency, zmq.POLLIN)
        self._meter_here = core.latency is None    # a core without its own meter: hand-off only
        self.latency = LatencyMeter() if self._meter_here else core.latency
        self._emergency_ids: deque[str] = deque(maxlen=32)
        self.next_tick = float("inf")     # LinkIO keeps its own send cadence
        self._io_fd = -1
        self._watch_io()

    def _watch_io(self) -> None:
        """LinkIO's wake pipe in the same poll as the bus: a bus command is submitted the
        moment it arrives (an IO without one, or not started yet, is polled in POLL_S slices)."""
        wake = getattr(self.io, "wake_fd", None)
        fd = wake() if callable(wake) else -1
        if fd >= 0 and self._io_fd < 0:
            self._io_fd = fd
            self.poller.register(fd, zmq.POLLIN)

    def deliver(self, msg: Message) -> None:
        if isinstance(msg, OperatorRequest) and msg.action == "emergency":
            if msg.request_id and msg.request_id in self._emergency_ids:
                return          # the same request came by the direct socket and the bus
            self._emergency_ids.append(msg.request_id)
        if isinstance(msg, Command) and self._meter_here:
            self.latency.command(msg, time.monotonic())
        try:
            self.io.submit(msg)
        except DroneholdError as exc:
            self.handle_errors += 1
            self._error(f"submit({msg.TYPE}) refused: {exc}")

    def route(self, msg: Message) -> None:
        if isinstance(msg, Navdata) and self._meter_here:
            self.latency.navdata(msg)
        self.send_bus(msg)

    def heartbeat_info(self) -> dict:
        info = super().heartbeat_info()
        try:
            stats = self.io.stats() or {}
        except DroneholdError as exc:
            stats = {"stats_error": str(exc)}
        info.update({k: v for k, v in stats.items() if isinstance(v, (int, float, str, bool))})
        # the core's summary comes through io.stats() (under the IO's lock: its threads feed the meter)
        lat = stats.get("latency_ms")
        info["latency_ms"] = lat if isinstance(lat, dict) and not self._meter_here else self.latency.summary()
        new = self.latency.take_new() if self._meter_here else stats.get("latency_samples_ms")
        if isinstance(new, dict) and new:
            info["latency_samples_ms"] = new      # every sample since the last heartbeat (bench latency)
        return info

    def step(self, timeout_s: float) -> None:
        if self.joining:                   # the IO has not started: only the join's snapshots and echo count
            super().step(timeout_s)
            return
        if self._io_fd < 0:
            self.publish(self.io.poll(min(timeout_s, self.POLL_S)) or [])
            for sock, _ in self.poller.poll(0):
                self.drain(sock)
            return
        ready = self.poller.poll(int(timeout_s * 1000) + 1 if timeout_s > 0 else 0)
        for sock, _ in ready:              # commands first: they are what waits
            if sock != self._io_fd:
                self.drain(sock)
        self.publish(self.io.poll(0) or [])

    def run(self) -> None:
        # the IO's threads talk to the drone at once: a restarted core must have resumed
        # before (a REF sent before the take-over could land a flying drone)
        self.periodic()
        while self.joining and not self.stop.requested:
            self.step(self.periodic())
        self.io.start()
        self._watch_io()
        super().run()

    def close(self) -> None:
        try:
            self.io.stop()
        finally:
            self.emergency.close(0)
            super().close()


def _setup_logging(name: str) -> None:
    from dronehold import logs
    logs.setup(name)


def build_runner(spec: StageSpec, settings: Settings, endpoints: dict[str, str]) -> StageRunner:
    return load_class(spec.runner).build(spec, settings, endpoints)


def run_stage(spec: StageSpec, settings: Settings, endpoints: dict[str, str], parent_pid: int | None = None) -> None:
    """Entry point of a stage process (multiprocessing target, or `--join`). With
    `parent_pid` (the supervisor's) the stage stops when the supervisor dies."""
    if parent_pid is not None:
        # our parent is the supervisor's fork server, which exits when the supervisor does
        die_with_parent(os.getppid())
        try:
            os.kill(parent_pid, 0)          # the supervisor died before we were armed: stop now
        except ProcessLookupError:
            raise SystemExit(0) from None
        except PermissionError:
            pass
    _setup_logging(spec.name)
    try:
        runner = build_runner(spec, settings, endpoints)
    except DroneholdError as exc:
        log.error("%s: cannot start: %s", spec.name, exc)
        raise SystemExit(3) from None
    except zmq.ZMQError as exc:
        log.error("%s: cannot open its sockets: %s", spec.name, exc)
        raise SystemExit(3) from None
    log.info("%s: running (pid %d)", spec.name, os.getpid())
    profile_dir = os.environ.get("DRONEHOLD_PROFILE_DIR", "")
    if profile_dir:            # where a stage's CPU goes (docs/runtime.md, "CPU budget"): cProfile of its loop
        import cProfile
        prof = cProfile.Profile(time.thread_time)    # CPU of the loop, not wall time (a loaded machine)
        try:
            prof.runcall(runner.run)
        finally:
            prof.dump_stats(os.path.join(profile_dir, f"{spec.name}.prof"))
    else:
        runner.run()
    log.info("%s: stopped", spec.name)

"""The lockstep runtime: every stage in one process on simulated time.

Used by tests, `dronehold bench hold`, and fast replay (`dronehold replay
--fast`). Deterministic: no sockets, no threads, no wall clock in the loop —
the same source, seed and requests give the same message stream.

A **source** is the drone's side of the link: `dronehold.sim.core.SimDrone` or
`dronehold.recorder.replay.ReplaySource`, both with `advance(t)`,
`receive_at(datagram, t)`, `receive_navdata_init(t)` and `take_outgoing(t) ->
[Outgoing(channel, t_deliver, data)]`. The link runs as its pure protocol core,
`dronehold.link.core.LinkCore`: the source's outgoing bytes are fed to
`on_navdata` / `on_video` / `on_control` at their `t_deliver`, and every
`[link] send_period_s` the core's `datagrams_due(now)` go to
`source.receive_at`. Everything the link decodes is routed to the stages.

Routing is by exact message type: a message goes to every stage whose `inputs`
contain its class (a PredictedState only to stages listing PredictedState),
breadth-first, all at the current simulated time. Stage ticks run at each
stage's `tick_hz`; the runtime emits a `Heartbeat` per stage (and "link") every
`[runtime] heartbeat_s`, as the process runtime does. Operator requests enter
through the ApiStage exactly as from the API socket (`request`).

Restarts: `restart(name)` replaces a stage (or the link) by a new instance as
the supervisor does after a crash, and runs the resume handshake at once: the
stages in its `resume_from` give `snapshot(name)`, the new instance gets
`resume(...)`, its Event and outputs are routed (docs/restart.md).

Compute time: `time.perf_counter()` around each handle/tick, per stage
(`compute_stats()`); in lockstep every latency is zero by construction, so that
is the figure worth reporting.
"""

from __future__ import annotations

import heapq
import logging
import time
from collections import deque
from typing import Any, Callable, Iterable

from dronehold.config import Settings
from dronehold.errors import DroneholdError
from dronehold.messages import Frame, Heartbeat, Message, OperatorReply, OperatorRequest, Truth
from dronehold.stage import LinkStage, Stage, load_class, resume_event

log = logging.getLogger(__name__)

# The pipeline's stages in lockstep; the link is driven separately (LinkCore).
DEFAULT_STAGES = (
    "dronehold.tracker.stage:TrackerStage",
    "dronehold.mapper.stage:MapperStage",
    "dronehold.ekf.stage:EkfStage",
    "dronehold.controller.stage:ControllerStage",
    "dronehold.api.stage:ApiStage",
)
LINK_CORE = "dronehold.link.core:LinkCore"


class _StageSlot:
    """A stage with its counters and the time of its next tick."""

    def __init__(self, stage: Stage, name: str) -> None:
        self.stage = stage
        self.name = name
        self.inputs = tuple(stage.inputs)
        self.msgs_in = 0
        self.msgs_out = 0
        self.dropped = 0
        self.compute_s = 0.0               # perf_counter (wall) inside handle/tick
        self.cpu_s = 0.0                   # thread CPU time inside handle/tick (immune to a loaded machine)
        self.calls = 0
        self.max_call_s = 0.0

    def timed(self, fn: Callable, *args: Any) -> list[Message]:
        t0 = time.perf_counter()
        c0 = time.thread_time()
        try:
            out = fn(*args)
        except DroneholdError as exc:
            # a stage never dies of bad input: count it and go on (as the process runtime does)
            self.dropped += 1
            log.debug("%s dropped input: %s", self.name, exc)
            out = []
        dt = time.perf_counter() - t0
        self.cpu_s += time.thread_time() - c0
        self.compute_s += dt
        self.calls += 1
        self.max_call_s = max(self.max_call_s, dt)
        out = list(out or [])
        self.msgs_out += len(out)
        return out


class Lockstep:
    """All stages + a LinkCore + a source, on the source's simulated clock.

    stages: stage classes, 'module:Class' paths or ready instances (None = the
    full pipeline, DEFAULT_STAGES). link: a LinkCore instance (None = a new one).
    max_step_s: the longest the source is advanced in one go; deliveries are
    processed at most this late (their timestamps stay exact).
    truth_hz: route the source's ground truth as `Truth` messages at this rate
    (for the recorder; no pipeline stage consumes Truth), 0 = off.
    """

    def __init__(self, settings: Settings, source: Any, stages: Iterable[Any] | None = None, *,
                 link: LinkStage | None = None, max_step_s: float = 0.005, truth_hz: float = 0.0, t0: float = 0.0) -> None:
        if max_step_s <= 0:
            raise DroneholdError(f"lockstep: max_step_s must be positive, got {max_step_s}")
        self.settings = settings
        self.source = source
        self.now = float(t0)
        self.max_step_s = float(max_step_s)
        self.link = link if link is not None else load_class(LINK_CORE)(settings)
        self.slots: list[_StageSlot] = []
        for spec in (DEFAULT_STAGES if stages is None else stages):
            if isinstance(spec, str):
                spec = load_class(spec)
            stage = spec(settings) if isinstance(spec, type) else spec
            self.slots.append(_StageSlot(stage, stage.name or type(stage).__name__))
        self.link_slot = _StageSlot(self.link, "link")
        self._routes: dict[type, list[_StageSlot]] = {}
        self._subscribers: list[Callable[[Message], None]] = []
        self._queue: deque[Message] = deque()
        self._timers: list[tuple[float, int, str, Any, int]] = []   # (due, order, kind, slot, k)
        self._order = 0
        self.request_seq = 0
        self.frames = 0
        self.messages = 0
        self.control_bytes = 0
        self._last_navdata_t = self.now
        self._truth_period_s = 1.0 / truth_hz if truth_hz > 0 else 0.0
        self._t0 = self.now
        self._schedule(0, "send", None)
        self._schedule(0, "heartbeat", None)
        if self._truth_period_s:
            self._schedule(0, "truth", None)
        for slot in self.slots:
            if self._period(slot) > 0:
                self._schedule(1, "tick", slot)
        self.source.receive_navdata_init(self.now)

    # ---------------------------------------------------------------- public
    def stage(self, name: str) -> Any:
        """The stage instance named `name` ("link" = the LinkCore)."""
        if name == "link":
            return self.link
        for slot in self.slots:
            if slot.name == name:
                return slot.stage
        raise DroneholdError(f"lockstep: no stage named {name!r} (have {', '.join(s.name for s in self.slots)})")

    def subscribe(self, callback: Callable[[Message], None]) -> None:
        """Call `callback(msg)` for every message the pipeline produces or the link decodes."""
        self._subscribers.append(callback)

    def truth(self) -> Any:
        """The simulator's ground truth now (SimDrone sources only)."""
        fn = getattr(self.source, "truth", None)
        if fn is None:
            raise DroneholdError(f"lockstep: the source {type(self.source).__name__} has no ground truth")
        return fn()

    def request(self, action: str, **args: Any) -> OperatorReply:
        """Inject an operator request exactly as the API would and return the reply."""
        self.request_seq += 1
        req = OperatorRequest(t=self.now, seq=self.request_seq, request_id=f"lockstep-{self.request_seq}",
                              client="lockstep", action=action, args=dict(args))
        api = next((s for s in self.slots if s.name == "api"), None)
        reply: OperatorReply | None = None
        if api is not None:
            out = api.timed(api.stage.handle, req)
            for msg in out:
                if isinstance(msg, OperatorReply) and reply is None:
                    reply = msg
                self._emit(msg)
        else:
            self._emit(req)
            reply = OperatorReply(t=self.now, request_id=req.request_id, ok=True)
        self._drain()
        return reply if reply is not None else OperatorReply(t=self.now, request_id=req.request_id, ok=False,
                                                             error="the API stage gave no reply")

    def run_until(self, t_end: float) -> None:
        """Advance simulated time to t_end, processing everything due on the way."""
        while self.now < t_end - 1e-12:
            t_next = min(t_end, self.now + self.max_step_s, self._timers[0][0] if self._timers else t_end)
            t_next = max(t_next, self.now)
            self.source.advance(t_next)
            deliveries = sorted(self.source.take_outgoing(t_next), key=lambda o: o.t_deliver)
            for out in deliveries:
                self.now = max(self.now, min(t_next, out.t_deliver))
                self._deliver(out)
            self.now = t_next
            while self._timers and self._timers[0][0] <= self.now + 1e-12:
                _, _, kind, slot, k = heapq.heappop(self._timers)
                self._fire(kind, slot)
                self._schedule(k + 1, kind, slot)
            self._drain()

    def restart(self, name: str, stage: Stage | None = None) -> Stage:
        """Replace stage `name` ("link" = the LinkCore) by `stage` (default: a new
        instance of its class) as after a crash: nothing of the old one survives
        but what its sources' snapshots and its own checkpoints give back."""
        slot = self.link_slot if name == "link" else next((s for s in self.slots if s.name == name), None)
        if slot is None:
            raise DroneholdError(f"lockstep: no stage named {name!r} to restart")
        new = stage if stage is not None else type(slot.stage)(self.settings)
        sources = {s.name: s for s in self.slots}
        snapshots = {}
        for src in new.resume_from:
            state = sources[src].stage.snapshot(name) if src in sources else None
            if state is not None:
                snapshots[src] = state
        slot.stage = new
        if slot is self.link_slot:
            self.link = new
        resumed = new.resume(snapshots, self.now)
        missing = tuple(s for s in new.resume_from if s not in snapshots)
        for msg in [*resumed.out, resume_event(name, resumed, self.now, missing)]:
            self._emit(msg)
        self._drain()
        return new

    def compute_stats(self) -> dict[str, dict[str, float]]:
        """Per stage: calls, total compute ms (perf_counter), ms per video frame, its
        CPU-time counterpart (thread_time: the same figure without the time the
        process was descheduled on a busy machine), max ms per call."""
        frames = max(1, self.frames)
        stats = {}
        for slot in [self.link_slot, *self.slots]:
            stats[slot.name] = {"calls": slot.calls, "total_ms": slot.compute_s * 1e3,
                                "ms_per_frame": slot.compute_s * 1e3 / frames, "max_call_ms": slot.max_call_s * 1e3,
                                "cpu_ms_per_frame": slot.cpu_s * 1e3 / frames,
                                "msgs_in": slot.msgs_in, "msgs_out": slot.msgs_out, "dropped": slot.dropped}
        stats["pipeline"] = {"frames": self.frames,
                             "ms_per_frame": sum(v["ms_per_frame"] for v in stats.values()),
                             "cpu_ms_per_frame": sum(v["cpu_ms_per_frame"] for v in stats.values())}
        return stats

    def close(self) -> None:
        for slot in self.slots:
            slot.stage.close()

    # -------------------------------------------------------------- internals
    def _period(self, slot: Any) -> float:
        hz = float(slot.stage.tick_hz or 0.0)
        return 1.0 / hz if hz > 0 else 0.0

    def _schedule(self, k: int, kind: str, slot: Any) -> None:
        """The k-th firing of a periodic timer, at t0 + k * period (no drift from summing)."""
        period = {"send": self.settings.link.send_period_s, "heartbeat": self.settings.runtime.heartbeat_s,
                  "truth": self._truth_period_s}.get(kind) or self._period(slot)
        self._order += 1
        heapq.heappush(self._timers, (self._t0 + k * period, self._order, kind, slot, k))

    def _deliver(self, out: Any) -> None:
        slot = self.link_slot
        slot.msgs_in += 1
        if out.channel == "navdata":
            self._last_navdata_t = out.t_deliver
            msgs = slot.timed(self.link.on_navdata, out.data, out.t_deliver)
        elif out.channel == "video":
            msgs = slot.timed(self.link.on_video, out.data, out.t_deliver)
        elif out.channel == "control":
            self.control_bytes += len(out.data)        # TCP 5559: the config dump after AT*CTRL=4
            msgs = slot.timed(self.link.on_control, out.data, out.t_deliver)
        else:
            raise DroneholdError(f"lockstep: unknown source channel {out.channel!r}")
        for msg in msgs:
            self._emit(msg)
        for msg in slot.timed(self.link.drain_outputs):
            self._emit(msg)
        self._drain()

    def _send(self, now: float) -> None:
        for datagram in self.link_slot.timed(self.link.datagrams_due, now):
            self.source.receive_at(datagram, now)
        for msg in self.link_slot.timed(self.link.drain_outputs):
            self._emit(msg)

    def _fire(self, kind: str, slot: Any) -> None:
        now = self.now
        if kind == "send":
            self._send(now)
            # a silent navdata stream is restarted the way LinkIO does: resend the init bytes
            if now - self._last_navdata_t > self.settings.link.navdata_timeout_s:
                self.source.receive_navdata_init(now)
                self._last_navdata_t = now
        elif kind == "tick":
            for msg in slot.timed(slot.stage.tick, now):
                self._emit(msg)
        elif kind == "heartbeat":
            for s in [self.link_slot, *self.slots]:
                self._emit(Heartbeat(t=now, stage=s.name, cpu_s=s.compute_s, msgs_in=s.msgs_in,
                                     msgs_out=s.msgs_out, dropped=s.dropped))
        elif kind == "truth":
            tr = self.truth()
            self._emit((tr if isinstance(tr, Truth) else tr.to_message()).replace(t=now))
        self._drain()

    def _emit(self, msg: Message) -> None:
        self._queue.append(msg)

    def _route(self, tp: type) -> list[_StageSlot]:
        if tp not in self._routes:
            targets = [s for s in self.slots if tp in s.inputs]
            if tp in self.link.inputs:
                targets.insert(0, self.link_slot)   # emergency reaches the link before anything else
            self._routes[tp] = targets
        return self._routes[tp]

    def _link_message(self, msg: Message) -> list[Message]:
        out = list(self.link.on_message(msg, now=self.now) or [])
        if self.link.urgent:
            # an emergency goes out now, not at the next send period
            self._send(self.now)
        return out + list(self.link.drain_outputs() or [])

    def _drain(self) -> None:
        while self._queue:
            msg = self._queue.popleft()
            self.messages += 1
            if type(msg) is Frame:
                self.frames += 1
            for cb in self._subscribers:
                cb(msg)
            for slot in self._route(type(msg)):
                slot.msgs_in += 1
                if slot is self.link_slot:
                    out = slot.timed(self._link_message, msg)
                else:
                    out = slot.timed(slot.stage.handle, msg)
                self._queue.extend(out)

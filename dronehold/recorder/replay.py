"""Replay: a recording fed back into the pipeline in place of the drone.

`ReplaySource` is a lockstep source (the same four methods as the simulated
drone: advance, receive_at, receive_navdata_init, take_outgoing): it hands the
recorded navdata datagrams and PaVE records to the link at their recorded
arrival times, shifted so the recording starts at `t0`, and keeps the AT
datagrams the pipeline sends now so they can be compared with the recorded ones.

`ReplayLinkIO` has the interface of `dronehold.link.io.LinkIO` (start, stop,
poll, submit, stats) and paces the same bytes through a LinkCore in real time ×
slowdown, for the process runtime.

`replay_lockstep` runs the lockstep runtime on a ReplaySource as fast as possible
and compares the commands computed now with the recorded ones; the command
(`dronehold replay`) is `dronehold.app.replay`.
"""

from __future__ import annotations

import bisect
import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from dronehold import config
from dronehold import messages as m
from dronehold.progress import Progress
from dronehold.recorder.mcapfile import RecordingError, count_messages, read_messages
from dronehold.runtime.process import LinkRunner, StageSpec

log = logging.getLogger(__name__)

INBOUND_CHANNELS = ("navdata", "video", "control")
DECODED_TOPICS = (m.LinkBytes.TYPE, m.OperatorRequest.TYPE, m.Truth.TYPE)
PIPELINE_WAIT_S = 20.0     # process replay: longest wait for the stages to come up
PROGRESS_MIN_S = 5.0       # fast replay: a progress bar for recordings longer than this


@dataclass(frozen=True)
class ReplayPacket:
    """One inbound record, shaped like the simulator's Outgoing."""
    channel: str
    t_deliver: float
    data: bytes


@dataclass
class Recording:
    """The parts of a recording replay needs, loaded once."""
    inbound: list[ReplayPacket]            # navdata + video, recorded arrival order, original times
    at_sent: list[m.LinkBytes]             # AT datagrams the original flight sent
    outputs: dict[str, int]                # recorded pipeline outputs: how many of each type (command, state, ...)
    requests: list[m.OperatorRequest]
    truth: list[m.Truth]
    bad: int = 0

    @property
    def t_first(self) -> float:
        return self.inbound[0].t_deliver if self.inbound else 0.0

    @property
    def t_last(self) -> float:
        return self.inbound[-1].t_deliver if self.inbound else 0.0


def load_recording(path: str | Path) -> Recording:
    rec = Recording([], [], {}, [], [])

    def bad(_exc: Exception) -> None:
        rec.bad += 1

    # only what is replayed is decoded; the pipeline outputs, recomputed by the
    # replay, are merely counted (decoding them was a third of the replay's start)
    for msg in read_messages(path, topics=list(DECODED_TOPICS), on_bad=bad):
        if isinstance(msg, m.LinkBytes):
            if msg.channel in INBOUND_CHANNELS:
                rec.inbound.append(ReplayPacket(msg.channel, msg.t, msg.data))
            elif msg.channel == "at":
                rec.at_sent.append(msg)
        elif isinstance(msg, m.OperatorRequest):
            rec.requests.append(msg)
        elif isinstance(msg, m.Truth):
            rec.truth.append(msg)
    rec.outputs = {k: n for k, n in sorted(count_messages(path).items()) if k not in DECODED_TOPICS}
    rec.inbound.sort(key=lambda p: p.t_deliver)
    if not rec.inbound:
        raise RecordingError(f"{path}: no navdata or video records to replay")
    return rec


class ReplaySource:
    """Lockstep source over a recording; times shifted by `offset` = t0 - first arrival."""

    def __init__(self, recording: Recording, t0: float = 0.0) -> None:
        self.recording = recording
        self.offset = t0 - recording.t_first
        self._times = [p.t_deliver + self.offset for p in recording.inbound]
        self._next = 0
        self.time = t0
        self.at_received: list[tuple[float, bytes]] = []

    @classmethod
    def from_file(cls, path: str | Path, t0: float = 0.0) -> "ReplaySource":
        return cls(load_recording(path), t0)

    @property
    def t_end(self) -> float:
        return self.recording.t_last + self.offset

    @property
    def done(self) -> bool:
        return self._next >= len(self._times)

    @property
    def progress(self) -> float:
        return self._next / max(1, len(self._times))

    def advance(self, t: float) -> None:
        self.time = max(self.time, t)

    def receive_at(self, datagram: bytes, t: float) -> None:
        self.at_received.append((t, datagram))

    def receive_navdata_init(self, t: float) -> None:
        """A recording always streams: the init bytes change nothing."""

    def take_outgoing(self, t: float) -> list[ReplayPacket]:
        end = bisect.bisect_right(self._times, t, lo=self._next)
        out = [ReplayPacket(p.channel, p.t_deliver + self.offset, p.data)
               for p in self.recording.inbound[self._next:end]]
        self._next = end
        return out


class ReplayLinkIO:
    """The LinkIO interface over a recording, paced at real time × slowdown."""

    def __init__(self, settings: config.Settings, core, path: str | Path, slowdown: float | None = None) -> None:
        self.settings = settings
        self.core = core
        self.recording = load_recording(path)
        self.slowdown = float(slowdown if slowdown is not None else settings.application.slowdown_times)
        self._out: list[m.Message] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.sent = 0
        self.finished = threading.Event()
        self._pipeline_up = threading.Event()

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="replay-link", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        # start when the pipeline answers (the first command reaches the link), so the
        # stages still starting up do not miss the beginning of the flight
        if not self._pipeline_up.wait(PIPELINE_WAIT_S):
            log.warning("replay: no command from the pipeline after %.0f s; replaying anyway", PIPELINE_WAIT_S)
        log.info("replay: %d records over %.1f s at real time x %g", len(self.recording.inbound),
                 self.recording.t_last - self.recording.t_first, self.slowdown)
        start_wall = time.monotonic()
        first = self.recording.t_first
        next_send = start_wall
        # the operator's requests of the flight go onto the bus at their times too
        # (init_map, keyframe, hold ...), so the replayed pipeline builds its map as the flight did
        requests = sorted(self.recording.requests, key=lambda r: r.t)
        ri = 0
        for p in self.recording.inbound:
            while ri < len(requests) and requests[ri].t <= p.t_deliver:
                with self._lock:
                    self._out.append(requests[ri].replace(t=start_wall + (requests[ri].t - first) * self.slowdown))
                ri += 1
            due = start_wall + (p.t_deliver - first) * self.slowdown
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= next_send:
                    # the pipeline's commands go nowhere, but the core's send loop runs as live
                    with self._lock:
                        self.sent += len(self.core.datagrams_due(now))
                    next_send += self.settings.link.send_period_s
                wait = min(due, next_send) - now
                if wait <= 0 and now >= due:
                    break
                time.sleep(max(0.0, min(wait, 0.01)))
            if self._stop.is_set():
                return
            now = time.monotonic()
            with self._lock:
                feed = {"navdata": self.core.on_navdata, "video": self.core.on_video,
                        "control": self.core.on_control}[p.channel]
                self._out.extend(feed(p.data, now))
                self._out.extend(self.core.drain_outputs())
        self.finished.set()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def poll(self, timeout_s: float) -> list[m.Message]:
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                if self._out:
                    out, self._out = self._out, []
                    return out
            if time.monotonic() >= deadline or self.finished.is_set():
                return []
            time.sleep(min(0.002, timeout_s))

    def submit(self, msg: m.Message) -> None:
        if not isinstance(msg, (m.Command, m.OperatorRequest)):
            return
        self._pipeline_up.set()
        with self._lock:
            self._out.extend(self.core.on_message(msg, now=time.monotonic()))

    def stats(self) -> dict:
        s = dict(self.core.stats())
        s.update(replay=True, slowdown=self.slowdown)
        return s


class ReplayLinkRunner(LinkRunner):
    """The link process of `dronehold daemon --replay`: a recording instead of the drone."""

    @staticmethod
    def make_io(spec: StageSpec, settings: config.Settings, core) -> ReplayLinkIO:
        return ReplayLinkIO(settings, core, spec.replay_file, spec.replay_slowdown or None)


def replay_lockstep(path: str | Path, settings: config.Settings, show_progress: bool = True) -> dict:
    """Replay as fast as possible in lockstep; returns outputs computed now and a comparison."""
    from dronehold.runtime.lockstep import Lockstep

    source = ReplaySource.from_file(path)
    rec = source.recording
    runtime = Lockstep(settings, source)
    computed: dict[str, list[m.Message]] = {}
    runtime.subscribe(lambda msg: computed.setdefault(msg.TYPE, []).append(msg)
                      if msg.TYPE in ("command", "state", "predicted_state", "visual_pose") else None)
    # operator requests of the original flight are replayed at their times too
    requests = sorted(rec.requests, key=lambda r: r.t)
    wall0 = time.perf_counter()
    cpu0 = time.process_time()
    step = 0.5
    t = 0.0
    ri = 0
    # a bar only where there is time to watch one
    bar = Progress("replay", enabled=show_progress and source.t_end - source.time > PROGRESS_MIN_S)
    while t < source.t_end + 0.2:
        t += step
        while ri < len(requests) and requests[ri].t + source.offset <= t:
            r = requests[ri]
            runtime.run_until(r.t + source.offset)
            runtime.request(r.action, **r.args)
            ri += 1
        runtime.run_until(t)
        bar.update(source.progress, f"{min(t, source.t_end):.1f} of {source.t_end:.1f} s")
    bar.close()
    wall = time.perf_counter() - wall0
    cpu = time.process_time() - cpu0
    compute = runtime.compute_stats()
    runtime.close()
    duration = source.t_end - 0.0
    return {
        "file": str(path),
        "duration_s": duration,
        "wall_s": wall,
        "speed_x_realtime": duration / wall if wall > 0 else float("inf"),
        # the same on CPU time: what the machine's load does not change (a shared machine's wall clock does)
        "cpu_s": cpu,
        "speed_x_realtime_cpu": duration / cpu if cpu > 0 else float("inf"),
        "inbound_records": len(rec.inbound),
        "bad_records": rec.bad,
        "computed": {k: len(v) for k, v in computed.items()},
        "recorded": dict(rec.outputs),
        "at_datagrams_now": len(source.at_received),
        "at_datagrams_recorded": len(rec.at_sent),
        "cpu_ms_per_frame": {k: round(v.get("cpu_ms_per_frame", 0.0), 2) for k, v in compute.items()},
        "_computed": computed,
    }

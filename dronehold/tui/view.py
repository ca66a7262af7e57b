"""What the operator currently knows, independent of how it is drawn.

`OperatorView` folds the daemon's Telemetry and Event messages into the latest
picture plus an event log (and MapView summaries into `map`, a MapScene, with
the drone's 3D trail in `trail3d` for the map view), and decides when that picture is stale (no telemetry
for `settings.tui.no_telemetry_s` -> disconnected: the TUI must then blank its
indicators instead of showing an old picture that looks alive). The textual TUI
(`dronehold.tui.app`) and the raw teleop (`dronehold.tui.teleop`) both use it;
it holds no sockets and reads no clock: callers pass `now` (their monotonic
clock) so tests drive time by hand.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Callable

from dronehold.mapview import MapScene
from dronehold.messages import Event, MapView, Telemetry


TRAIL3D_POINTS = 600      # the map view's trail: 60 s of telemetry at 10 Hz


@dataclass(frozen=True)
class LogEntry:
    t_s: float          # operator clock, seconds since the view was created
    severity: str       # info | warning | error | critical
    source: str
    text: str


def _event_text(kind: str, name: str, active: bool, text: str) -> str:
    if kind == "failsafe":
        head = f"failsafe {name} {'ON' if active else 'off'}"
        return f"{head}: {text}" if text else head
    parts = [p for p in (kind, name) if p]
    head = " ".join(parts)
    return f"{head}: {text}" if text and head else (text or head)


class OperatorView:
    def __init__(self, no_telemetry_s: float, now: float, log_lines: int = 200,
                 sink: Callable[[LogEntry], None] | None = None) -> None:
        self.no_telemetry_s = no_telemetry_s
        self.sink = sink                              # also gets every entry (the TUI's --log file)
        self.t0 = now
        self.telemetry: Telemetry | None = None
        self.t_received: float | None = None          # operator clock at the last telemetry
        self.n_telemetry = 0
        self.log: deque[LogEntry] = deque(maxlen=log_lines)
        self.n_logged = 0                             # entries ever logged (consumers track what they showed)
        self._seen_events: deque[tuple] = deque(maxlen=256)   # telemetry repeats its newest events
        self._was_connected = False
        self._rate_times: deque[float] = deque(maxlen=21)
        self.map = MapScene()
        self.trail3d: deque[tuple[float, float, float]] = deque(maxlen=TRAIL3D_POINTS)

    # ---------------------------------------------------------------- inputs

    def on_message(self, msg: object, now: float) -> None:
        if isinstance(msg, Telemetry):
            self.on_telemetry(msg, now)
        elif isinstance(msg, Event):
            self.on_event(msg.t, msg.source, msg.kind, msg.name, msg.active, msg.text, msg.severity, now)
        elif isinstance(msg, MapView):
            self.map.apply(msg)

    def on_telemetry(self, tel: Telemetry, now: float) -> None:
        if not self._was_connected:
            self.add_log(now, "info", "tui", "telemetry received: connected" if self.n_telemetry == 0
                         else "telemetry back: reconnected")
            self._was_connected = True
        self.telemetry = tel
        self.t_received = now
        self.n_telemetry += 1
        self._rate_times.append(now)
        if isinstance(tel.state, dict) and tel.state:
            self.trail3d.append((state_value(tel, "x"), state_value(tel, "y"), state_value(tel, "z")))
        for ev in tel.events:
            if isinstance(ev, dict):
                self.on_event(_num(ev.get("t")), str(ev.get("source", "")), str(ev.get("kind", "")),
                              str(ev.get("name", "")), bool(ev.get("active", True)), str(ev.get("text", "")),
                              str(ev.get("severity", "info")), now)

    def on_event(self, t: float, source: str, kind: str, name: str, active: bool, text: str,
                 severity: str, now: float) -> None:
        key = (t, source, kind, name, active, text)
        if key in self._seen_events:
            return
        self._seen_events.append(key)
        self.add_log(now, severity, source or "daemon", _event_text(kind, name, active, text))

    def add_log(self, now: float, severity: str, source: str, text: str) -> None:
        entry = LogEntry(now - self.t0, severity, source, text)
        self.log.append(entry)
        self.n_logged += 1
        if self.sink is not None:
            self.sink(entry)

    def check(self, now: float) -> bool:
        """Call periodically; logs the moment the telemetry goes silent. Returns connected."""
        ok = self.connected(now)
        if self._was_connected and not ok:
            self._was_connected = False
            self.add_log(now, "error", "tui", f"no telemetry for {self.no_telemetry_s:g} s: DISCONNECTED")
        return ok

    # ---------------------------------------------------------------- queries

    def connected(self, now: float) -> bool:
        return self.t_received is not None and now - self.t_received <= self.no_telemetry_s

    def age_s(self, now: float) -> float | None:
        return None if self.t_received is None else now - self.t_received

    def rate_hz(self) -> float:
        if len(self._rate_times) < 2:
            return 0.0
        span = self._rate_times[-1] - self._rate_times[0]
        return (len(self._rate_times) - 1) / span if span > 0 else 0.0

    def live(self, now: float) -> Telemetry | None:
        """The telemetry to draw, or None when it is stale (never draw a stale picture)."""
        return self.telemetry if self.connected(now) else None


def _num(v: object, default: float = 0.0) -> float:
    """A finite float, or `default`: a NaN or a string must never reach the drawing code."""
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        f = float(v)
        if math.isfinite(f):
            return f
    return default


def state_value(tel: Telemetry, key: str, default: float = 0.0) -> float:
    """A number from Telemetry.state (a State's fields as a dict), tolerating gaps."""
    v = tel.state.get(key, default) if isinstance(tel.state, dict) else default
    return _num(v, default)


def finite_pairs(flat: list[float]) -> list[tuple[float, float]]:
    """x0, y0, x1, y1, ... -> [(x, y)], dropping an odd tail and non-finite pairs."""
    out = []
    for i in range(0, len(flat) - 1, 2):
        x, y = flat[i], flat[i + 1]
        if math.isfinite(x) and math.isfinite(y):
            out.append((float(x), float(y)))
    return out

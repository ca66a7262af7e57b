"""ApiStage: the operator API's logic — request validation, status, telemetry.

Driven by the api process (`dronehold.api.server`, which owns the ROUTER and
PUB sockets) and by the lockstep runtime (`Lockstep.request`). It has no
sockets and no clock of its own.

- `handle(OperatorRequest)` validates the action and its args and returns the
  `OperatorReply` first, then — for a valid request other than status/ping —
  the normalised request itself, which the runtime puts on the bus for the
  stages (controller, link, tracker, mapper). OperatorRequest is *not* in
  `inputs`: requests enter only from operators, so a forwarded request never
  loops back into this stage.
- every other input is aggregated: the newest State/PredictedState/VisualPose/
  Navdata/Frame, Events (failsafes on/off), Heartbeats (per-stage CPU, rates,
  drops; the supervisor's heartbeat adds restarts; the link's adds latency),
  MapUpdate counts. `tick(now)` at telemetry_hz emits one `Telemetry`, and
  a `MapView` when the map summary (dronehold.mapview, for the TUI's map
  view) is due.
- "status" answers from the same aggregate (`status(now)`).

Restart as resume (docs/restart.md): the aggregate is the api's whole state and
refills from the bus, so a restarted api only says so (operators' sockets
reconnect by themselves). As a source it gives a restarted controller the mode
and target of the newest Command and the gains of its last heartbeat, and a
restarted recorder the file its predecessor wrote.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from dronehold.config import Settings
from dronehold.mapview import MapSummarizer
from dronehold.messages import (REQUEST_ACTIONS, Command, Event, Frame, Heartbeat, MapUpdate, Message,
                                Navdata, OperatorReply, OperatorRequest, PredictedState, State, Telemetry,
                                VisualPose)
from dronehold.stage import Resumed, Stage

# ctrl_state major -> name (ardrone2-protocol.md)
FLIGHT_STATES = {0: "default", 1: "init", 2: "landed", 3: "flying", 4: "hovering", 5: "test",
                 6: "taking_off", 7: "goto_fix", 8: "landing", 9: "looping"}

THUMB_STEP = 8            # 640x360 -> 80x45 thumbnail
TRAJECTORY_POINTS = 600   # x, y pairs kept (60 s at 10 Hz)
EVENTS_KEPT = 20


def _number(args: dict, key: str, lo: float = -math.inf, hi: float = math.inf, default: float | None = None) -> float:
    if key not in args:
        if default is None:
            raise ValueError(f"missing argument {key!r}")
        return default
    v = args[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"argument {key!r} must be a finite number, got {v!r}")
    if not lo <= v <= hi:
        raise ValueError(f"argument {key!r} = {v} outside [{lo:g}, {hi:g}]")
    return float(v)


def _no_extra(args: dict, allowed: tuple[str, ...]) -> None:
    extra = sorted(set(args) - set(allowed))
    if extra:
        raise ValueError(f"unknown argument {extra[0]!r}" + (f" (expected {', '.join(allowed)})" if allowed else " (takes none)"))


def validate(action: Any, args: Any) -> dict:
    """Check one request's action and args; return the normalised args or raise
    ValueError with the operator-facing reason."""
    if not isinstance(action, str) or action not in REQUEST_ACTIONS:
        raise ValueError(f"unknown action {action!r} (known: {', '.join(REQUEST_ACTIONS)})")
    if not isinstance(args, dict):
        raise ValueError("args must be a map")
    if action == "hold":
        _no_extra(args, ("on",))
        if not isinstance(args.get("on"), bool):
            raise ValueError("hold needs {'on': true|false}")
        return {"on": args["on"]}
    if action == "goto":
        _no_extra(args, ("x", "y", "z", "yaw_deg"))
        return {"x": _number(args, "x", -1000, 1000), "y": _number(args, "y", -1000, 1000),
                "z": _number(args, "z", 0, 100), "yaw_deg": _number(args, "yaw_deg", -360, 360)}
    if action == "teleop":
        _no_extra(args, ("roll", "pitch", "gaz", "yaw"))
        # a key press sends only the axes it moves: the rest are zero
        return {k: _number(args, k, -1, 1, default=0.0) for k in ("roll", "pitch", "gaz", "yaw")}
    if action == "set_gains":
        _no_extra(args, ("axis", "pid"))
        if args.get("axis") not in ("xy", "z", "yaw"):
            raise ValueError("set_gains axis must be 'xy', 'z' or 'yaw'")
        pid = args.get("pid")
        if not isinstance(pid, list) or len(pid) != 3:
            raise ValueError("set_gains pid must be [P, I, D]")
        gains = {str(i): g for i, g in enumerate(pid)}
        return {"axis": args["axis"], "pid": [_number(gains, str(i), 0, 100) for i in range(3)]}
    _no_extra(args, ())
    return {}


def _percentile(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=float), q)) if values else 0.0


class ApiStage(Stage):
    name = "api"
    inputs = (State, PredictedState, VisualPose, Navdata, Event, Heartbeat, MapUpdate, Frame, Command)
    # only the newest of these matters for a 10 Hz picture: CONFLATE them in the
    # process runtime (saves the api process ~400 decodes a second)
    latest_only = (Frame, PredictedState, State, Navdata, VisualPose, Command)
    # all but Events (forwarded to the operators at once) are read at the 10 Hz
    # telemetry tick (or every DEFERRED_MAX_S), not as they come: the api process
    # wakes ~15 times a second instead of hundreds; requests never wait for them
    deferred = (State, PredictedState, VisualPose, Navdata, Heartbeat, MapUpdate, Frame, Command)
    LOCAL_ACTIONS = ("status", "ping")

    def __init__(self, settings: Settings) -> None:
        super().__init__(settings)
        self.tick_hz = settings.runtime.telemetry_hz
        self._seq = 0
        self.state: State | None = None
        self.predicted: PredictedState | None = None
        self.pose: VisualPose | None = None
        self.navdata: Navdata | None = None
        self.navdata_t = -math.inf          # receipt clock of the newest navdata (msg.t_arrival)
        self.frame: Frame | None = None
        self.command: Command | None = None
        self.mode = "MANUAL"
        self.events: deque[dict] = deque(maxlen=EVENTS_KEPT)
        self.failsafe_log: deque[dict] = deque(maxlen=EVENTS_KEPT)
        self.failsafes: dict[str, dict] = {}     # active: name -> event dict
        self.heartbeats: dict[str, Heartbeat] = {}
        self.rates: dict[str, dict] = {}         # stage -> cpu_pct, rate_in_hz, rate_out_hz
        self.trajectory: deque[tuple[float, float]] = deque(maxlen=TRAJECTORY_POINTS)
        self._traj_t = -math.inf
        self.hold_history: list[float] = []
        self.recording: tuple[str, float] | None = None    # the recorder's newest file and when it said so
        self.map_updates = 0
        self.map_summary = MapSummarizer(settings.runtime.map_view_points, settings.runtime.map_view_hz)
        self.requests = 0
        self.rejected = 0
        self._last_now = 0.0

    # ---------------------------------------------------------------- inputs
    def handle(self, msg: Message) -> list[Message]:
        if isinstance(msg, OperatorRequest):
            return self._request(msg)
        if isinstance(msg, PredictedState):
            self.predicted = msg
        elif isinstance(msg, State):
            self.state = msg
            self.map_summary.set_scale(msg.scale)
            if msg.t - self._traj_t >= 1.0 / self.settings.runtime.telemetry_hz:
                self._traj_t = msg.t
                self.trajectory.append((msg.x, msg.y))
        elif isinstance(msg, VisualPose):
            self.pose = msg
        elif isinstance(msg, Navdata):
            self.navdata = msg
            self.navdata_t = max(self.navdata_t, msg.t_arrival or msg.t)
        elif isinstance(msg, Frame):
            self.frame = msg
        elif isinstance(msg, Command):
            self.command = msg
            self.mode = msg.mode
        elif isinstance(msg, MapUpdate):
            self.map_updates += 1
            self.map_summary.apply(msg)
        elif isinstance(msg, Event):
            self._event(msg)
        elif isinstance(msg, Heartbeat):
            self._heartbeat(msg)
        return []

    def _event(self, ev: Event) -> None:
        d = {"t": ev.t, "source": ev.source, "kind": ev.kind, "name": ev.name, "active": ev.active,
             "text": ev.text, "severity": ev.severity}
        self.events.append(d)
        if ev.kind == "failsafe":
            self.failsafe_log.append(d)
            if ev.active:
                self.failsafes[ev.name] = d
            else:
                self.failsafes.pop(ev.name, None)

    def _heartbeat(self, hb: Heartbeat) -> None:
        prev = self.heartbeats.get(hb.stage)
        if prev is not None and hb.pid == prev.pid and hb.t > prev.t:
            dt = hb.t - prev.t
            self.rates[hb.stage] = {"cpu_pct": 100.0 * max(0.0, hb.cpu_s - prev.cpu_s) / dt,
                                    "rate_in_hz": max(0, hb.msgs_in - prev.msgs_in) / dt,
                                    "rate_out_hz": max(0, hb.msgs_out - prev.msgs_out) / dt}
        elif prev is None or hb.pid != prev.pid:
            self.rates[hb.stage] = {"cpu_pct": 0.0, "rate_in_hz": 0.0, "rate_out_hz": 0.0}
        self.heartbeats[hb.stage] = hb
        path = hb.info.get("path") if hb.stage == "recorder" else None
        if isinstance(path, str) and path:       # a restarted recorder says none until it resumed
            self.recording = (path, hb.t)
        hold = self._hold_point(hb.info) if hb.stage == "controller" else None
        if isinstance(hold, list) and len(hold) >= 2 and all(isinstance(v, (int, float)) for v in hold[:2]):
            xy = [float(hold[0]), float(hold[1])]
            if self.hold_history[-2:] != xy:
                self.hold_history += xy

    # -------------------------------------------------------------- requests
    def _request(self, req: OperatorRequest) -> list[Message]:
        self.requests += 1
        try:
            args = validate(req.action, req.args)
        except ValueError as exc:
            self.rejected += 1
            return [OperatorReply(t=req.t, seq=self._next(), request_id=req.request_id, ok=False, error=str(exc))]
        if req.action == "status":
            return [OperatorReply(t=req.t, seq=self._next(), request_id=req.request_id, result=self.status(max(self._last_now, req.t)))]
        if req.action == "ping":
            return [OperatorReply(t=req.t, seq=self._next(), request_id=req.request_id, result={"pong": True, "t": req.t})]
        forwarded = req.replace(args=args)
        return [OperatorReply(t=req.t, seq=self._next(), request_id=req.request_id, result={"forwarded": req.action}),
                forwarded]

    def _next(self) -> int:
        self._seq += 1
        return self._seq

    # ------------------------------------------------------------- aggregate
    def stages(self, now: float) -> dict:
        dead_s = self.settings.failsafe.stage_dead_s
        sup = self.heartbeats.get("supervisor")
        sup_info = sup.info.get("stages", {}) if sup is not None else {}
        out: dict[str, dict] = {}
        for name, hb in self.heartbeats.items():
            if name == "supervisor":
                continue
            info = {k: v for k, v in hb.info.items() if isinstance(v, (int, float, str, bool))}
            out[name] = {"alive": now - hb.t < dead_s, "pid": hb.pid, "cpu_s": hb.cpu_s, "msgs_in": hb.msgs_in,
                         "msgs_out": hb.msgs_out, "dropped": hb.dropped, "age_s": now - hb.t,
                         **self.rates.get(name, {}), "info": info}
        for name, st in sup_info.items():
            if isinstance(st, dict):
                entry = out.setdefault(name, {"alive": False, "pid": 0, "dropped": 0})
                entry["restarts"] = int(st.get("restarts", 0))
                entry["supervised"] = st.get("state", "")
        return out

    def latency_ms(self) -> dict:
        link = self.heartbeats.get("link")
        lat = link.info.get("latency_ms", {}) if link is not None else {}
        return {k: float(v) for k, v in lat.items() if isinstance(v, (int, float))} if isinstance(lat, dict) else {}

    def flight_state(self) -> str:
        if self.navdata is None:
            return "unknown"
        return FLIGHT_STATES.get(self.navdata.ctrl_state >> 16, f"state{self.navdata.ctrl_state >> 16}")

    def link_ok(self, now: float) -> bool:
        return (now - self.navdata_t) < self.settings.failsafe.link_lost_s and "link_lost" not in self.failsafes

    @staticmethod
    def _hold_point(info: dict) -> list:
        """The controller's heartbeat says its mode and the setpoint it steers to
        ("target": x, y, z, yaw_deg): in HOLD that is the hold point."""
        target = info.get("target")
        if info.get("mode") == "HOLD" and isinstance(target, list) and all(isinstance(v, (int, float)) for v in target):
            return [float(v) for v in target]
        return []

    @staticmethod
    def _waypoint(info: dict) -> list:
        target = info.get("target")
        if info.get("mode") == "GOTO" and isinstance(target, list) and all(isinstance(v, (int, float)) for v in target):
            return [float(v) for v in target]
        return []

    def _controller_info(self) -> dict:
        hb = self.heartbeats.get("controller")
        return hb.info if hb is not None else {}

    def status(self, now: float) -> dict:
        ctrl = self._controller_info()
        return {"mode": ctrl.get("mode", self.mode), "flight_state": self.flight_state(), "link_ok": self.link_ok(now),
                "battery_pct": self.navdata.battery_pct if self.navdata else 0,
                "quality": self.pose.quality if self.pose else "lost",
                "map_points": self.pose.map_points if self.pose else 0,
                "keyframes": self.pose.keyframes if self.pose else 0,
                "map_updates": self.map_updates,
                "stages": self.stages(now), "latency_ms": self.latency_ms(),
                "failsafes": sorted(self.failsafes), "last_failsafes": list(self.failsafe_log),
                "requests": self.requests, "rejected": self.rejected}

    def _thumbnail(self) -> tuple[bytes, list[int]]:
        f = self.frame
        if f is None or f.width <= 0 or f.height <= 0 or len(f.image) != f.width * f.height:
            return b"", []
        img = np.frombuffer(f.image, dtype=np.uint8).reshape(f.height, f.width)[::THUMB_STEP, ::THUMB_STEP]
        return img.tobytes(), [int(img.shape[1]), int(img.shape[0])]

    def telemetry(self, now: float) -> Telemetry:
        ctrl = self._controller_info()
        st = self.state
        state = {k: v for k, v in st.to_dict().items() if k not in ("covariance", "type", "v")} if st else {}
        thumb, size = self._thumbnail()
        pose = self.pose
        hold = self._hold_point(ctrl)
        wp = self._waypoint(ctrl)
        active = set(self.failsafes)
        if isinstance(ctrl.get("failsafes"), list):
            active |= {str(n) for n in ctrl["failsafes"]}
        return Telemetry(
            t=now, seq=self._next(), mode=str(ctrl.get("mode", self.mode)), flight_state=self.flight_state(),
            state=state, hold_point=hold,
            hold_history=list(self.hold_history[-200:]),
            waypoint=wp,
            trajectory=[c for xy in self.trajectory for c in xy],
            quality=pose.quality if pose else "lost",
            map_points=pose.map_points if pose else 0, keyframes=pose.keyframes if pose else 0,
            points_2d=[float(v) for v in pose.points_2d] if pose and thumb else [],   # full-image pixels, as the tracker reports them
            battery_pct=self.navdata.battery_pct if self.navdata else 0,
            link_ok=self.link_ok(now), latency_ms=self.latency_ms(), failsafes=sorted(active),
            events=list(self.events)[-10:], thumbnail=thumb, thumbnail_size=size,
            stages={n: {k: v for k, v in s.items() if k != "info"} for n, s in self.stages(now).items()},
        )

    def tick(self, now: float) -> list[Message]:
        self._last_now = now
        view = self.map_summary.summary(now)
        return [self.telemetry(now)] + ([view] if view is not None else [])

    def snapshot(self, joiner: str) -> dict | None:
        if joiner == "controller":
            out: dict = {}
            if self.command is not None:
                out.update(mode=self.command.mode, target=list(self.command.target), t=self.command.t)
            gains = self._controller_info().get("gains")
            if isinstance(gains, dict):
                out["gains"] = gains
            return out
        if joiner == "recorder":
            return {"path": self.recording[0], "t": self.recording[1]} if self.recording else {}
        return None

    def resume(self, snapshots: dict, now: float) -> Resumed:
        return Resumed("status and telemetry rebuilt from the bus; clients reconnect by themselves")

    def info(self) -> dict:
        return {"requests": self.requests, "rejected": self.rejected, "clients_events": len(self.events)}

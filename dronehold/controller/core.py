"""The controller's core: mode machine + failsafes + position PIDs, no I/O.

`dronehold.controller.stage.ControllerStage` feeds it messages and asks it for a
command every `[control] command_period_s`. It keeps the newest steering state
(PredictedState by default — the pose when the next command takes effect; the
latest State with `steer_on = "state"`, the way of the reference thesis, Škoda 2014), the flight status from
navdata, the teleop input, and the current `modes.Mode`. Each step: the mode says
what it wants, the failsafes may override it (hover / land), and one `Command`
comes out with the mode, the failsafe names as `cause` and the target.

Vision-paced commands: a good/bad VisualPose is folded into the steering state
by the EKF, which publishes right after fusing it, the state naming the frame
(`State.pose_t_arrival`); a steering state naming a frame newer than the one
in use holds a new pose. A pose the EKF did not fuse (gated) reaches no state
by name: then the first steering state made from a navdata newer than every
navdata seen when the pose arrived is taken to include it (exact in lockstep,
where messages are handled in order; in the process runtime a state it misses
by one navdata is 5 ms later). `vision_in_state` then reports True once, the
stage steps at once with `send_now`, and every command carries that frame's
arrival as `frame_t_arrival` (the frame whose pose is in its state, not merely
the newest one seen).

Operator requests handled here: takeoff, land, emergency, ftrim, hold, goto,
teleop, set_gains. Emergency produces its command immediately, never waiting for
the next period. A malformed request gives an error Event, never an exception.
"""

from __future__ import annotations

import math

from dronehold.config import Settings
from dronehold.controller import modes
from dronehold.controller.disturbance import DisturbanceObserver
from dronehold.controller.failsafe import Failsafes
from dronehold.controller.manoeuvre import ScaleManoeuvre
from dronehold.controller.position import PositionController, Target
from dronehold.errors import DroneholdError
from dronehold.messages import Command, Event, Heartbeat, Message, Navdata, OperatorRequest, PredictedState, State, VisualPose, event

# ctrl_state major values (ardrone2-protocol.md)
CTRL_LANDED = 2
CTRL_AIRBORNE = (3, 4, 7, 9)          # flying, hovering, go-to-fix, looping
CTRL_TAKING_OFF = 6
CTRL_LANDING = 8


def _number(args: dict, key: str, default: float | None = None, lo: float = -math.inf, hi: float = math.inf) -> float:
    v = args.get(key, default)
    if v is None:
        raise DroneholdError(f"missing argument {key!r}")
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise DroneholdError(f"argument {key!r} must be a finite number, got {v!r}")
    if not lo <= v <= hi:
        raise DroneholdError(f"argument {key!r} = {v} outside [{lo}, {hi}]")
    return float(v)


class Controller:
    def __init__(self, settings: Settings, needed_stages: tuple[str, ...] = ("link", "ekf")) -> None:
        self.settings = settings
        self.control = settings.control
        self.position = PositionController(settings.control, settings.drone.euler_angle_max_rad)
        # the horizontal disturbance (wind, lean, trim) HOLD and GOTO cancel; None = off
        self.disturbance = (DisturbanceObserver(settings.ekf.model_c, settings.drone.euler_angle_max_rad,
                                                settings.delays.control_s, self.control.disturbance_bandwidth_rad_s)
                            if self.control.disturbance_observer else None)
        self.failsafes = Failsafes(settings.failsafe, needed_stages)
        self.mode: modes.Mode = modes.Manual()
        self.mode_entered_t = 0.0
        self.now = 0.0                      # newest time seen (messages or ticks)
        self.steer: State | None = None     # what the PIDs act on
        self.predicted: PredictedState | None = None
        self.latest: State | None = None
        self.teleop_input: modes.Teleop | None = None
        self.ctrl_major: int | None = None  # from navdata; None before the first packet
        self.frame_t_arrival = 0.0          # arrival of the frame whose pose is in the steering state
        self._pose_frame_t = 0.0            # arrival of a newer pose not yet in a steering state (0: none)
        self._pose_after_nav_t = -math.inf  # newest navdata capture time seen when that pose arrived
        self._nav_t = -math.inf             # newest navdata capture time seen
        self._vision_new = False            # a steering state just took in a new pose (vision_in_state)
        self._map_id: int | None = None     # the map of the newest good pose
        self._scale_manoeuvre_due = False   # a new map: the next HOLD starts with the scale manoeuvre
        self.last_step_t: float | None = None
        self.dt_s = 0.0
        self.override: str | None = None    # failsafe action applied at the last step
        self.commands = 0

    # ------------------------------------------------------------- flight status
    @property
    def flying(self) -> bool:
        if self.ctrl_major is not None:
            return self.ctrl_major in CTRL_AIRBORNE
        return bool(self.latest and self.latest.flying)

    @property
    def landed(self) -> bool:
        if self.ctrl_major is not None:
            return self.ctrl_major == CTRL_LANDED
        return bool(self.latest) and not self.latest.flying

    @property
    def teleop(self) -> modes.Teleop | None:
        t = self.teleop_input
        if t is None or self.now - t.t > self.control.teleop_expiry_s:
            return None
        return t

    def _state_fresh_t(self, state_t: float) -> float:
        """The host time a State could first exist: its t is the navdata capture time
        (arrival - delays.navdata_s), so measured from t a state is already that old
        when its navdata arrives, and stale_state would fire on bus delay of only
        stale_state_s - navdata_s. The age that is ours is from the arrival on."""
        return state_t + self.settings.delays.navdata_s

    def _advance(self, t: float) -> None:
        self.now = max(self.now, t)

    # --------------------------------------------------------------------- inputs
    def on_message(self, msg: Message) -> list[Message]:
        """Fold one input in; returns anything that must go out at once."""
        if isinstance(msg, PredictedState):
            produced_t = msg.t - msg.horizon_s
            self._advance(produced_t)
            self.predicted = msg
            if self.control.steer_on == "predicted":
                self.steer = msg
                self.failsafes.on_state(self._state_fresh_t(produced_t), msg.vision, msg.covariance)
                self._take_pose(produced_t, msg.pose_t_arrival)
        elif isinstance(msg, State):
            self._advance(msg.t)
            self.latest = msg
            if self.disturbance is not None:
                self.disturbance.update(msg)
            if self.control.steer_on == "state":
                self.steer = msg
                self.failsafes.on_state(self._state_fresh_t(msg.t), msg.vision, msg.covariance)
                self._take_pose(msg.t, msg.pose_t_arrival)
        elif isinstance(msg, Navdata):
            self._advance(msg.t_arrival)
            self.ctrl_major = msg.ctrl_state >> 16
            self._nav_t = max(self._nav_t, msg.t)
            self.failsafes.on_navdata(msg.t_arrival, msg.battery_pct)
        elif isinstance(msg, VisualPose):
            # a lost pose is not fused: no state ever holds it
            if msg.quality == "good" and msg.map_id != self._map_id:
                self._map_id = msg.map_id
                self._scale_manoeuvre_due = self.settings.mapper.scale_manoeuvre
            if msg.quality in ("good", "bad") and msg.t_arrival > max(self.frame_t_arrival, self._pose_frame_t):
                if not self._pose_frame_t:
                    self._pose_after_nav_t = self._nav_t
                self._pose_frame_t = msg.t_arrival
        elif isinstance(msg, Heartbeat):
            self._advance(msg.t)
            self.failsafes.on_heartbeat(msg.stage, msg.t)
        elif isinstance(msg, Event):
            # the supervisor reports a stage going down / coming up as kind "stage"
            if msg.kind == "stage" and msg.name:
                if msg.active:
                    self.failsafes.on_stage_up(msg.name)
                else:
                    self.failsafes.on_stage_down(msg.name)
        elif isinstance(msg, OperatorRequest):
            self._advance(msg.t)
            try:
                return self._request(msg)
            except DroneholdError as exc:
                # same shape as the process runtime's report of a stage refusing a request
                return [event("controller", self.now, "request_refused", f"{msg.action} ({msg.request_id or '?'}): {exc}",
                              kind="error", severity="warning")]
        return []

    def _take_pose(self, state_nav_t: float, state_frame_t: float) -> None:
        """A steering state from navdata captured at state_nav_t, holding the pose of
        the frame that arrived at state_frame_t, arrived: it holds a new pose if it
        names a newer frame, or (a pose it does not name) if that navdata is newer than
        all seen when the pending pose came."""
        if state_frame_t > self.frame_t_arrival:
            self.frame_t_arrival = state_frame_t
            if self._pose_frame_t <= state_frame_t:
                self._pose_frame_t = 0.0
            self._vision_new = True
        elif self._pose_frame_t and state_nav_t > self._pose_after_nav_t:
            self.frame_t_arrival = self._pose_frame_t
            self._pose_frame_t = 0.0
            self._vision_new = True

    def vision_in_state(self) -> bool:
        """True once after a steering state took in a new visual pose (see the module
        docstring); the stage then commands at once when `command_on_vision` is on."""
        new, self._vision_new = self._vision_new, False
        return new

    # ------------------------------------------------------------------ requests
    def _request(self, req: OperatorRequest) -> list[Message]:
        a, args = req.action, req.args
        if a == "emergency":
            out = self._switch(modes.Emergency(), f"request {req.request_id}")
            return out + [self._command("emergency", cause=f"request {req.request_id}")]
        if a == "takeoff":
            if "low_battery" in self.failsafes.active:
                raise DroneholdError(f"battery {self.failsafes.battery_pct} % is below {self.settings.failsafe.low_battery_pct} %")
            return self._switch(modes.Takeoff(), f"request {req.request_id}")
        if a == "land":
            return self._switch(modes.Land(), f"request {req.request_id}")
        if a == "ftrim":
            if self.flying:
                raise DroneholdError("flat trim only on the ground")
            return [self._command("ftrim", cause=f"request {req.request_id}")]
        if a == "hold":
            on = args.get("on", True)
            if not isinstance(on, bool):
                raise DroneholdError(f"argument 'on' must be true or false, got {on!r}")
            if not on:
                return self._switch(modes.Manual(), f"request {req.request_id}") if self.mode.name == "HOLD" else []
            # the hold point: the pose the controller steers on, at the moment X was pressed
            # (the predicted pose by default; the latest State with steer_on = "state")
            p = self.steer or self.predicted
            if p is None:
                raise DroneholdError("no state estimate yet to hold")
            manoeuvre = None
            if self._scale_manoeuvre_due:
                # the first HOLD on a new map climbs and descends first: the sonar fixes the scale
                self._scale_manoeuvre_due = False
                manoeuvre = ScaleManoeuvre(self.settings.mapper.scale_manoeuvre_m)
            return self._switch(modes.Hold(Target(p.x, p.y, p.z, p.yaw_deg), manoeuvre),
                                f"request {req.request_id}" + (" (with the scale manoeuvre)" if manoeuvre else ""))
        if a == "goto":
            cur = self.predicted or self.steer
            if cur is None:
                raise DroneholdError("no state estimate yet to fly from")
            target = Target(_number(args, "x"), _number(args, "y"), _number(args, "z", cur.z, 0.0, 20.0),
                            _number(args, "yaw_deg", cur.yaw_deg, -360.0, 360.0))
            return self._switch(modes.Goto(target), f"request {req.request_id}")
        if a == "teleop":
            unknown = set(args) - {"roll", "pitch", "gaz", "yaw"}
            if unknown:
                raise DroneholdError(f"unknown teleop argument {sorted(unknown)[0]!r}")
            tele = modes.Teleop(*(_number(args, k, 0.0, -1.0, 1.0) for k in ("roll", "pitch", "gaz", "yaw")), t=self.now)
            self.teleop_input = tele
            if tele.tilts and self.mode.name in ("HOLD", "GOTO"):
                return self._switch(modes.Manual(), f"teleop tilt (request {req.request_id})")
            return []
        if a == "set_gains":
            pid = args.get("pid")
            if not isinstance(pid, list) or len(pid) != 3:
                raise DroneholdError(f"argument 'pid' must be [P, I, D], got {pid!r}")
            try:
                self.position.set_gains(args.get("axis"), pid)
            except DroneholdError:
                raise
            except Exception as exc:
                raise DroneholdError(str(exc)) from None
            return [event("controller", self.now, str(args.get("axis")), f"gains now {self.position.gains()}", kind="gains")]
        return []           # keyframe, init_map, status, ping: other stages' business

    # -------------------------------------------------------------------- resume
    def resume(self, mode: str, target: list, gains: dict) -> str:
        """Take up the mode (with its HOLD point / GOTO target) and the gains a killed
        controller had; returns what was restored. DroneholdError on a bad record."""
        if mode in ("HOLD", "GOTO"):
            if not (isinstance(target, list) and len(target) == 4):
                raise DroneholdError(f"{mode} without its target x, y, z, yaw_deg")
            goal = Target(*(_number({"v": v}, "v") for v in target))
            self.mode = modes.Hold(goal) if mode == "HOLD" else modes.Goto(goal)
        else:
            known = {"MANUAL": modes.Manual, "TAKEOFF": modes.Takeoff, "LAND": modes.Land, "EMERGENCY": modes.Emergency}
            if mode not in known:
                raise DroneholdError(f"unknown mode {mode!r}")
            self.mode = known[mode]()
        self.mode_entered_t = self.now
        self.mode.enter(self)
        for axis, pid in (gains or {}).items():
            self.position.set_gains(axis, pid)
        target_now = self.mode.target()
        return (f"mode {self.mode.name}" + (f" target {[round(v, 3) for v in target_now.as_list()]}" if target_now else "")
                + (f", gains {self.position.gains()}" if gains else ""))

    # --------------------------------------------------------------------- modes
    def _switch(self, mode: modes.Mode, why: str) -> list[Message]:
        old = self.mode.name
        self.mode = mode
        self.mode_entered_t = self.now
        mode.enter(self)
        target = mode.target()
        text = f"{old} -> {mode.name}: {why}" + (f" target {[round(v, 3) for v in target.as_list()]}" if target else "")
        return [event("controller", self.now, mode.name, text, kind="mode")]

    def _command(self, kind: str, roll: float = 0.0, pitch: float = 0.0, gaz: float = 0.0, yaw: float = 0.0,
                 cause: str = "", send_now: bool = False) -> Command:
        self.commands += 1
        if self.disturbance is not None:
            self.disturbance.on_command(self.now, kind, roll, pitch)
        target = self.mode.target()
        s = self.steer
        # state_t: the filter time the state was computed at (for a PredictedState its
        # navdata's capture time, not t = that + horizon), so the link's latency meter
        # finds the navdata behind the command and not a newer one
        state_t = 0.0 if s is None else s.t - s.horizon_s if isinstance(s, PredictedState) else s.t
        return Command(t=self.now, kind=kind, roll=roll, pitch=pitch, gaz=gaz, yaw=yaw,
                       mode=self.mode.name, cause=cause, state_t=state_t,
                       frame_t_arrival=self.frame_t_arrival, target=target.as_list() if target else [],
                       send_now=send_now)

    # ---------------------------------------------------------------------- step
    def due(self, now: float) -> bool:
        return self.last_step_t is None or now - self.last_step_t >= self.control.command_period_s - 1e-9

    def step(self, now: float, send_now: bool = False) -> list[Message]:
        """One command period: the mode's wish, overridden by the failsafes.
        send_now: made on a fresh visual pose, the link sends it at once."""
        self._advance(now)
        now = self.now
        self.dt_s = 0.0 if self.last_step_t is None else min(0.2, now - self.last_step_t)
        self.last_step_t = now
        out: list[Message] = []
        verdict, events = self.failsafes.evaluate(now, self.mode.name, self.mode_entered_t, self.flying)
        out += events
        if verdict.action == "land" and self.mode.name not in ("LAND", "EMERGENCY") and (self.flying or self.mode.name == "TAKEOFF"):
            out += self._switch(modes.Land(), f"failsafe {verdict.cause}")
        if verdict.action == "hover" and self.mode.name in ("HOLD", "GOTO", "MANUAL"):
            self.override = "hover"
            out.append(self._command("hover", cause=verdict.cause, send_now=send_now))
            return out
        if self.override == "hover":
            self.position.reset()       # integrals from before the override are stale
            self.position.limit_error(self.settings.failsafe.resume_max_error_m)   # a slow return, no lurch
        self.override = verdict.action
        wish = self.mode.step(self, now)
        out += wish.events
        if wish.kind is not None:
            out.append(self._command(wish.kind, wish.roll, wish.pitch, wish.gaz, wish.yaw, cause=verdict.cause,
                                     send_now=send_now))
        if wish.next is not None:
            out += self._switch(wish.next, f"{self.mode.name} done")
        return out

    def info(self) -> dict:
        target = self.mode.target()
        return {"mode": self.mode.name, "target": target.as_list() if target else [],
                "failsafes": list(self.failsafes.active), "gains": self.position.gains(), "commands": self.commands}

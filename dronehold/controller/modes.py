"""The controller's flight modes as small behaviour classes, one job each
(tum_ardrone's KI* shape): Manual, Hold, Goto, Takeoff, Land, Emergency.

`dronehold.controller.core.Controller` owns the current mode and asks it once per
command period what to send: `mode.step(ctx, now) -> Output`. A mode reads what
it needs from the `ModeContext` (steering state, teleop input, the position
controller, flight status) and may name the mode to switch to (`Output.next`);
it never touches failsafes — the controller applies those on top of what the
mode asks for. Operator requests that change mode (hold, goto, teleop, ...)
are decided in the controller; modes only describe their own behaviour.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar, Protocol

from dronehold.config import ControlSettings
from dronehold.controller.disturbance import DisturbanceObserver
from dronehold.controller.manoeuvre import ScaleManoeuvre
from dronehold.controller.position import PositionController, Target
from dronehold.geometry import wrap_deg
from dronehold.messages import Event, State, event


@dataclass(frozen=True)
class Teleop:
    """The operator's stick input, fractions in [-1, 1] (the TUI's keys)."""
    roll: float = 0.0
    pitch: float = 0.0
    gaz: float = 0.0
    yaw: float = 0.0
    t: float = 0.0              # when it was (last) received

    @property
    def tilts(self) -> bool:
        return self.roll != 0.0 or self.pitch != 0.0


@dataclass
class Output:
    """What a mode wants sent this period. kind None = send nothing."""
    kind: str | None = "hover"
    roll: float = 0.0
    pitch: float = 0.0
    gaz: float = 0.0
    yaw: float = 0.0
    next: "Mode | None" = None          # switch to this mode after this step
    events: list[Event] = field(default_factory=list)


class ModeContext(Protocol):
    control: ControlSettings
    position: PositionController
    disturbance: DisturbanceObserver | None    # the estimated wind/lean the PIDs' feed-forward cancels
    steer: State | None                 # the state to steer on (predicted or latest)
    teleop: Teleop | None               # fresh teleop input, None once expired
    flying: bool                        # airborne (flying, hovering, go-to-fix)
    landed: bool
    dt_s: float                         # time since the previous step


class Mode:
    name: ClassVar[str] = ""

    def target(self) -> Target | None:
        return None

    def enter(self, ctx: ModeContext) -> None:
        """Called once when the controller switches to this mode."""

    def step(self, ctx: ModeContext, now: float) -> Output:
        return Output("hover")

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.target()})"


def teleop_output(ctx: ModeContext, teleop: Teleop) -> Output:
    """Stick input -> PCMD: tilt scaled by teleop_tilt, all clipped to the limits."""
    c = ctx.control
    tilt = c.teleop_tilt
    roll = max(-c.max_tilt, min(c.max_tilt, teleop.roll * tilt))
    pitch = max(-c.max_tilt, min(c.max_tilt, teleop.pitch * tilt))
    gaz = max(-c.max_gaz_down, min(c.max_gaz_up, teleop.gaz))
    yaw = max(-c.max_yaw, min(c.max_yaw, teleop.yaw))
    return Output("move", roll, pitch, gaz, yaw)


class Manual(Mode):
    """Teleop: send the operator's input while it is fresh, else let the firmware hover."""
    name = "MANUAL"

    def step(self, ctx: ModeContext, now: float) -> Output:
        if ctx.teleop is None or not ctx.flying:
            return Output("hover")
        return teleop_output(ctx, ctx.teleop)


class _SteerTo(Mode):
    """A mode that steers the four PIDs to one fixed target (HOLD, GOTO)."""

    def __init__(self, target: Target) -> None:
        self.goal = target

    def target(self) -> Target:
        return self.goal

    def enter(self, ctx: ModeContext) -> None:
        ctx.position.reset()

    def _steer(self, ctx: ModeContext) -> Output:
        """The PID output toward the goal; hover while there is no steering state."""
        if ctx.steer is None:
            return Output("hover")
        move = ctx.position.step(self.goal, ctx.steer, ctx.dt_s, ctx.disturbance)
        return Output("move", move.roll, move.pitch, move.gaz, move.yaw)


class Hold(_SteerTo):
    """Hold a fixed pose with the four PIDs on the steering state.

    Vertical and yaw teleop (no tilt) override those two axes and carry the hold
    point's height / heading along, so the operator can adjust height in HOLD;
    tilt input leaves HOLD (the controller switches to MANUAL, the reference thesis (Škoda 2014) §6.2)."""
    name = "HOLD"

    def __init__(self, target: Target, manoeuvre: ScaleManoeuvre | None = None) -> None:
        super().__init__(target)
        self.manoeuvre = manoeuvre      # the scale manoeuvre, while it runs

    def step(self, ctx: ModeContext, now: float) -> Output:
        m = self.manoeuvre
        if m is not None and tele_overrides(ctx):
            self.manoeuvre = m = None       # the operator takes the height: no manoeuvre against them
        if m is not None and ctx.steer is not None:
            h = self.goal
            dz = m.z_offset(now, ctx.steer.z, h.z)
            if m.done:
                self.manoeuvre = None
            self.goal = Target(h.x, h.y, h.z + dz, h.yaw_deg)
            try:
                out = self._steer(ctx)
            finally:
                self.goal = h
            if m.done:
                out.events.append(event("controller", now, "scale_manoeuvre",
                                        f"scale manoeuvre done: climbed {m.height_m:.2f} m and back"))
            return out
        out = self._steer(ctx)
        s, tele = ctx.steer, ctx.teleop
        if s is not None and tele is not None and (tele.gaz or tele.yaw):
            manual = teleop_output(ctx, tele)
            h = self.goal
            if tele.gaz:
                out.gaz = manual.gaz
                self.goal = h = Target(h.x, h.y, s.z, h.yaw_deg)
            if tele.yaw:
                out.yaw = manual.yaw
                self.goal = Target(h.x, h.y, h.z, s.yaw_deg)
        return out


def tele_overrides(ctx: ModeContext) -> bool:
    """Vertical or yaw teleop input is present (it overrides those HOLD axes)."""
    tele = ctx.teleop
    return ctx.steer is not None and tele is not None and bool(tele.gaz or tele.yaw)


class Goto(_SteerTo):
    """Fly to a waypoint with the position PIDs; within goto_tolerance_m and
    goto_tolerance_deg it reports `Event(kind="goto", name="reached")` and holds there."""
    name = "GOTO"

    def step(self, ctx: ModeContext, now: float) -> Output:
        out = self._steer(ctx)
        s, w = ctx.steer, self.goal
        if s is None:
            return out
        dist_m = math.sqrt((w.x - s.x) ** 2 + (w.y - s.y) ** 2 + (w.z - s.z) ** 2)
        dyaw_deg = abs(wrap_deg(w.yaw_deg - s.yaw_deg))
        if dist_m <= ctx.control.goto_tolerance_m and dyaw_deg <= ctx.control.goto_tolerance_deg:
            out.events.append(event("controller", now, "reached",
                                    f"waypoint {w.as_list()} reached: {dist_m:.3f} m, {dyaw_deg:.1f} deg off", kind="goto"))
            out.next = Hold(w)
        return out


class Takeoff(Mode):
    """Ask for take-off until the drone reports it is airborne, then hover (MANUAL)."""
    name = "TAKEOFF"

    def step(self, ctx: ModeContext, now: float) -> Output:
        if ctx.flying:
            return Output("hover", next=Manual())
        return Output("takeoff")


class Land(Mode):
    """Ask for landing until the drone reports it is on the ground, then MANUAL."""
    name = "LAND"

    def step(self, ctx: ModeContext, now: float) -> Output:
        if ctx.landed:
            return Output("hover", next=Manual())
        return Output("land")


class Emergency(Mode):
    """Motors off. The controller sends the emergency command the moment the
    request arrives (not at the next period); afterwards nothing is sent, so no
    later command can restart anything. Leaving it takes a takeoff request."""
    name = "EMERGENCY"

    def step(self, ctx: ModeContext, now: float) -> Output:
        return Output(None)

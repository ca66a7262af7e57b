"""Disturbance observer: the horizontal acceleration that the flight model does not
explain — a steady wind, its gusts, a leaning airframe, a bad trim — estimated from
the EKF's velocity and the tilt the controller itself commanded, so the position
controller can cancel it with a feed-forward tilt (`PositionController.step`).

Why an observer and not only the position PID's integral: the integral learns the
wind from the position error, so it must first be blown off the point, and with
`[control] pid` it settles in ~4 s (its pole at Ki/Kp ~ 0.2 rad/s): slower than the
gusts (the simulator's are Ornstein-Uhlenbeck with tau 2 s, 0.5 rad/s), which then
swing the drone by the full P stiffness (docs/disturbance.md). The velocity shows the
disturbance a whole integration earlier: a force changes the acceleration at once.
PX4 gets the same effect from the integral of its *velocity* loop (an acceleration
estimate); here the velocity comes from the EKF and the control is a tilt, so the
estimate is made explicit against the flight model instead.

Why the commanded tilt and not the measured one: the command is what the firmware is
asked to fly, so everything between it and the motion — wind, a lean, a trim or
attitude-sensor bias — lands in the estimate, and the feed-forward of the estimate
cancels exactly what it measured (the model gain cancels between the two). The
command acts `[delays] control_s` after it was made and the attitude follows it with
the model's c3 lag.

What it learns from: only a velocity that sees the world (`sees_world`): a visual
pose fused less than VISION_FRESH_S before the State, and the EKF's optical-flow
check not finding the flow unlocked, nor suspecting it before its verdict (State.flow
"locked" or "unverified": over the room's textured floor the hold moves too little for
a verdict, so "locked" alone would never learn there). Otherwise the EKF's horizontal velocity is
something the observer must not explain with a force: coasting without vision it is
the optical flow's alone (over a plain floor a flow without lock reads ~0 whatever
the drone does), and with an unlocked flow it is the visual positions' rate, which
a map scale the EKF has not found yet shrinks (the corridor: 1.0 m/unit used, ~1.7
true, every move seen at 0.6x). Either would be read as a force against every
command — the feed-forward then adds tilt along the command, positive feedback (it
drove a covered-camera coast 0.86 m off and made a corridor hold diverge). When the
gate closes, what was learnt since the newest fused pose is taken back (that
stretch of velocity was already dead-reckoning), the estimate is held for HOLD_S
(a short occlusion: the air has not changed) and then decays with DECAY_S, so a
stale estimate fades to the integral-only hold instead of steering for ever. While
the firmware flies its own hover (PCMD flag 0, failsafes, take-off) its tilt is
unknown: the same hold and decay, and the observer re-starts from the measured
attitude when our commands act again on a velocity it can trust.

Why not a state in the EKF: the design card's 10-state EKF is shared by the
delay compensator, the snapshots and the recorder; the estimate needs only the
EKF's output and the controller's own commands, so it lives where it is used.
The EKF's prediction to now + control delay does not know the disturbance; the
position controller adds what it does over that horizon (d*h, d*h^2/2).

Model (flight-model.md, the EKF's constants c1, c2 and c3; world x right, y forward):

    tilt' = c3 * (euler_angle_max * u(t - control_s) - tilt)       roll and pitch
    F     = (cos psi sin phi cos theta - sin psi sin theta, -sin psi sin phi cos theta - cos psi sin theta)
    v'    = c1 * (c2 * F - v) + d

per world axis a Luenberger observer on (v, d) with both poles at -bandwidth:

    e = v_ekf - v_hat;   v_hat' = c1 (c2 F - v_hat) + d + 2 w e;   d' = w^2 e

Gains. Both poles at -w (critically damped, no overshoot of the estimate): it
follows a step of the disturbance within ~2/w. `[control] disturbance_bandwidth_rad_s`
= 5: 2/w = 0.4 s is about the command-to-tilt lag (control_s + 2/c3 = 0.1 + 0.29 s),
so a faster observer would learn gusts the airframe cannot be tilted against in
time, and it is ten times the gusts' 0.5 rad/s corner, so it follows them. PX4's
multicopter position controller holds wind with the integral of its velocity loop
(MPC_XY_VEL_I_ACC, an acceleration-level integrator like d here) with tracking
anti-windup (its integrator input is reduced by 2/Kp times the thrust the tilt
limit cut off) and a horizontal thrust limited to what the tilt limit and the
vertical demand leave. Here the integrator cannot wind up: it is driven by the
velocity error against the command that was really sent (clipped), not by a
command it wishes for; |d| is capped at what the full tilt range can cancel
(D_MAX_TILT_FRACTION of c1 c2 sin(euler_angle_max)), a larger estimate is the model
failing, not air; and the feed-forward is capped (`[control] disturbance_max_tilt`,
in `PositionController.feedforward`) so the PIDs keep authority against gusts.

Mode changes: the PIDs' integrals reset on entering HOLD/GOTO (`PositionController.
reset`, a new target's error history); the observer does not (it estimates the air,
not a mode's error history; with it the integrals stay near zero, so their reset
costs nothing). It starts from zero when the drone is on the ground.
"""

from __future__ import annotations

import math
from collections import deque

from dronehold.messages import State

MAX_GAP_S = 0.1            # states further apart than this: re-start the velocity (keep d)
COMMAND_HISTORY = 64       # commands kept to find the one acting at a state's time (>= control_s / period)
# a visual pose fused this recently (capture time) means vision is in the EKF's velocity:
# poses reach the EKF 0.1-0.2 s after capture (video delay + tracking; 30 fps), so a
# gap beyond 0.3 s is lost frames, and the velocity since is dead-reckoned
VISION_FRESH_S = 0.3
HOLD_S = 1.0               # not learning: hold the estimate this long ([failsafe] vision_coast_s, a coast's length)
DECAY_S = 2.0              # ... then let it decay with this time constant (the gusts decorrelate in ~2 s; the
                           # steady part is re-learnt in ~2/w once the observer sees the world again)
D_MAX_TILT_FRACTION = 1.0  # |d| at most what the full tilt range (PCMD 1.0) can cancel
ROLLBACK_S = 1.0           # estimates kept to take back what was learnt after the newest fused pose


def sees_world(state: State) -> bool:
    """The State's horizontal velocity rests on the world: a visual pose fused recently
    and an optical flow the EKF's check has not found (or suspected) unlocked (module docstring)."""
    return (state.vision != "lost" and state.vision_fused_t > 0.0
            and state.t - state.vision_fused_t <= VISION_FRESH_S and state.flow in ("locked", "unverified"))


class DisturbanceObserver:
    def __init__(self, model_c: tuple[float, ...], euler_angle_max_rad: float, control_delay_s: float,
                 bandwidth_rad_s: float) -> None:
        self.c1, self.c2, self.c3 = float(model_c[0]), float(model_c[1]), float(model_c[2])
        self.tilt_per_command_rad = float(euler_angle_max_rad)
        self.control_delay_s = float(control_delay_s)
        self.w = float(bandwidth_rad_s)
        self.d_max = D_MAX_TILT_FRACTION * self.c1 * self.c2 * math.sin(self.tilt_per_command_rad)
        self._commands: deque[tuple[float, bool, float, float]] = deque(maxlen=COMMAND_HISTORY)
        self.reset()

    def reset(self) -> None:
        self.d = [0.0, 0.0]                 # world x, y disturbance acceleration, m/s^2
        self._v_hat: list[float] | None = None
        self._tilt: list[float] | None = None   # modelled roll, pitch (rad)
        self._t: float | None = None
        self._history: deque[tuple[float, float, float]] = deque()   # (t, dx, dy) while learning
        self._idle_s = 0.0                  # time since the observer last learnt
        self._d_start = [0.0, 0.0]          # d when learning last began
        self.tracking = False               # our commands act and the estimate is being updated

    def on_command(self, t: float, kind: str, roll: float, pitch: float) -> None:
        """A command the controller made at host time t (kind "move": a tilt we chose)."""
        self._commands.append((t, kind == "move", float(roll), float(pitch)))

    def _acting(self, t: float) -> tuple[bool, float, float] | None:
        """The command acting on the airframe at time t (made before t - control_s)."""
        t_made = t - self.control_delay_s
        for tc, move, r, p in reversed(self._commands):
            if tc <= t_made:
                return move, r, p
        return None

    def _stop_learning(self, state: State, dt: float | None, blind: bool) -> None:
        """Follow the EKF (velocity, measured attitude), hold and then decay the estimate;
        blind (the velocity stopped seeing the world): first take back what was learnt
        after the newest fused pose (module docstring)."""
        if self.tracking and blind:
            kept = [h for h in self._history if h[0] <= state.vision_fused_t]
            self.d = [kept[-1][1], kept[-1][2]] if kept else list(self._d_start)
        if self.tracking:
            self._history.clear()
        self._v_hat = [state.vx, state.vy]
        self._tilt = [math.radians(state.roll_deg), math.radians(state.pitch_deg)]
        self.tracking = False
        if dt is not None and dt > 0.0:
            self._idle_s += dt
            if self._idle_s > HOLD_S:
                k = math.exp(-min(dt, self._idle_s - HOLD_S) / DECAY_S)
                self.d = [self.d[0] * k, self.d[1] * k]

    def update(self, state: State) -> None:
        """Fold one EKF State in (its t is the navdata capture time)."""
        if not state.flying:
            self.reset()
            return
        t, v = state.t, (state.vx, state.vy)
        dt = None if self._t is None else t - self._t
        if dt is not None and dt <= 0.0:
            return
        self._t = t
        acting = self._acting(t)
        blind = not sees_world(state)
        if dt is None or dt > MAX_GAP_S or acting is None or not acting[0] or blind or self._v_hat is None:
            self._stop_learning(state, dt, blind)
            return
        if not self.tracking:
            self._d_start = list(self.d)
        _, u_roll, u_pitch = acting
        m, c1, c2, c3, w = self.tilt_per_command_rad, self.c1, self.c2, self.c3, self.w
        k = min(1.0, dt * c3)
        phi = self._tilt[0] + k * (m * u_roll - self._tilt[0])
        theta = self._tilt[1] + k * (m * u_pitch - self._tilt[1])
        self._tilt = [phi, theta]
        psi = math.radians(state.yaw_deg)
        sp, cp, st, ct = math.sin(phi), math.cos(phi), math.sin(theta), math.cos(theta)
        ss, cs = math.sin(psi), math.cos(psi)
        force = (cs * sp * ct - ss * st, -ss * sp * ct - cs * st)
        for i in (0, 1):
            e = v[i] - self._v_hat[i]
            self._v_hat[i] += dt * (c1 * (c2 * force[i] - self._v_hat[i]) + self.d[i] + 2.0 * w * e)
            self.d[i] += dt * w * w * e
        size = math.hypot(self.d[0], self.d[1])
        if size > self.d_max:
            self.d = [self.d[0] * self.d_max / size, self.d[1] * self.d_max / size]
        self._history.append((t, self.d[0], self.d[1]))
        while self._history and t - self._history[0][0] > ROLLBACK_S:
            self._history.popleft()
        self._idle_s = 0.0
        self.tracking = True

    def cancelling_tilt(self) -> tuple[float, float]:
        """The world-frame (Fx, Fy) of the tilt whose model acceleration cancels d."""
        g = self.c1 * self.c2
        return -self.d[0] / g, -self.d[1] / g

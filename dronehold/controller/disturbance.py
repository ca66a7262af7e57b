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
the model's c3 lag. While the firmware flies its own hover (PCMD flag 0, failsafes,
take-off) its tilt is unknown, and while vision is lost the EKF's velocity is
the optical flow's alone (over a plain floor a flow without lock reads ~0): in both
cases the observer holds its estimate and re-starts from the measured attitude when
our commands act again on a velocity it can trust.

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

It is not reset on mode changes (it estimates the air, not a mode's error history);
it starts from zero when the drone is on the ground.
"""

from __future__ import annotations

import math
from collections import deque

from dronehold.messages import State

MAX_GAP_S = 0.1            # states further apart than this: re-start the velocity (keep d)
COMMAND_HISTORY = 64       # commands kept to find the one acting at a state's time (>= control_s / period)


class DisturbanceObserver:
    def __init__(self, model_c: tuple[float, ...], euler_angle_max_rad: float, control_delay_s: float,
                 bandwidth_rad_s: float) -> None:
        self.c1, self.c2, self.c3 = float(model_c[0]), float(model_c[1]), float(model_c[2])
        self.tilt_per_command_rad = float(euler_angle_max_rad)
        self.control_delay_s = float(control_delay_s)
        self.w = float(bandwidth_rad_s)
        self._commands: deque[tuple[float, bool, float, float]] = deque(maxlen=COMMAND_HISTORY)
        self.reset()

    def reset(self) -> None:
        self.d = [0.0, 0.0]                 # world x, y disturbance acceleration, m/s^2
        self._v_hat: list[float] | None = None
        self._tilt: list[float] | None = None   # modelled roll, pitch (rad)
        self._t: float | None = None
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
        if dt is None or dt > MAX_GAP_S or acting is None or not acting[0] or state.vision == "lost":
            # no usable model input, or a velocity the EKF has from the optical flow alone (a
            # flow that cannot lock reads ~0 and would teach a fake force against every
            # command): follow the EKF and hold the estimate
            self._v_hat = list(v)
            self._tilt = [math.radians(state.roll_deg), math.radians(state.pitch_deg)]
            self.tracking = False
            return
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
        self.tracking = True

    def cancelling_tilt(self) -> tuple[float, float]:
        """The world-frame (Fx, Fy) of the tilt whose model acceleration cancels d."""
        g = self.c1 * self.c2
        return -self.d[0] / g, -self.d[1] / g

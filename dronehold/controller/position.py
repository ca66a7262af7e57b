"""Four PID loops that steer the body toward a target pose: the controller's
"autopilot" maths, shared by the HOLD and GOTO modes (dronehold.controller.modes).

The world-frame horizontal error (x right, y forward) is rotated into the body
frame with `geometry.R_world_from_body` at the drone's yaw, because roll and
pitch act along the body's axes: roll + = right, pitch - = forward. The
derivative input is the measured body velocity (error rate = -velocity for a
fixed target). Output: PCMD fractions (roll, pitch, gaz, yaw) clipped to the
`[control]` limits. Gains come from `[control] pid` (x and y, the key of the reference thesis, Škoda 2014),
`pid_z` and `pid_yaw` (per degree) and may be changed live with `set_gains`.
`limit_error` caps the horizontal error the PIDs see (after a failsafe hover,
dronehold.controller.failsafe) until the drone is back within the cap.

With a `DisturbanceObserver` (dronehold.controller.disturbance) the step adds
the tilt that cancels the estimated disturbance as a feed-forward, capped at
`[control] disturbance_max_tilt` so that at least max_tilt minus that is left
to the PIDs against gusts and pushes, and corrects a PredictedState for what the
disturbance does over its horizon (the EKF predicts without it).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np

from dronehold.config import ControlSettings
from dronehold.controller.disturbance import DisturbanceObserver
from dronehold.controller.pid import Pid, PidTerms
from dronehold.errors import DroneholdError
from dronehold.geometry import R_world_from_body, wrap_deg
from dronehold.messages import PredictedState, State

log = logging.getLogger("dronehold.controller")

AXES = ("xy", "z", "yaw")


@dataclass(frozen=True)
class Target:
    """A pose to steer to, world frame."""
    x: float
    y: float
    z: float
    yaw_deg: float

    def as_list(self) -> list[float]:
        return [self.x, self.y, self.z, self.yaw_deg]


@dataclass(frozen=True)
class Move:
    """PCMD fractions in [-1, 1] and the terms behind them."""
    roll: float
    pitch: float
    gaz: float
    yaw: float
    terms: dict[str, PidTerms]


def world_to_body_xy(dx: float, dy: float, yaw_deg: float) -> tuple[float, float]:
    """A horizontal world vector -> (right, forward) in the body frame at this yaw."""
    R_body_from_world = R_world_from_body(0.0, 0.0, math.radians(yaw_deg)).T
    v = R_body_from_world @ np.array([dx, dy, 0.0])
    return float(v[0]), float(v[1])


class PositionController:
    def __init__(self, control: ControlSettings, tilt_per_command_rad: float = 0.21) -> None:
        self.control = control
        self.tilt_per_command_rad = tilt_per_command_rad     # [drone] euler_angle_max_rad: PCMD 1.0 -> this tilt
        tilt, lim = control.max_tilt, control.integral_limit
        self.pid_x = Pid(control.pid, -tilt, tilt, lim)        # body right -> roll
        self.pid_y = Pid(control.pid, -tilt, tilt, lim)        # body forward -> -pitch
        self.pid_z = Pid(control.pid_z, -control.max_gaz_down, control.max_gaz_up, lim)
        self.pid_yaw = Pid(control.pid_yaw, -control.max_yaw, control.max_yaw, lim)
        self.error_limit_m: float | None = None   # horizontal error cap (limit_error), None = off

    def set_gains(self, axis: str, pid: list[float] | tuple[float, ...]) -> None:
        if axis == "xy":
            self.pid_x.set_gains(pid)
            self.pid_y.set_gains(pid)
        elif axis == "z":
            self.pid_z.set_gains(pid)
        elif axis == "yaw":
            self.pid_yaw.set_gains(pid)
        else:
            raise DroneholdError(f"set_gains: axis must be one of {', '.join(AXES)}, got {axis!r}")

    def gains(self) -> dict[str, list[float]]:
        return {"xy": [self.pid_x.kp, self.pid_x.ki, self.pid_x.kd],
                "z": [self.pid_z.kp, self.pid_z.ki, self.pid_z.kd],
                "yaw": [self.pid_yaw.kp, self.pid_yaw.ki, self.pid_yaw.kd]}

    def reset(self) -> None:
        """Forget integrals (on entering a mode or after a failsafe override)."""
        for pid in (self.pid_x, self.pid_y, self.pid_z, self.pid_yaw):
            pid.reset()
        self.error_limit_m = None

    def limit_error(self, max_m: float) -> None:
        """Until the target is within max_m, steer as if it were max_m away: the P term
        stays bounded, so the return runs at about kp * max_m / kd instead of a lurch."""
        self.error_limit_m = max_m

    def feedforward(self, obs: DisturbanceObserver, yaw_deg: float) -> tuple[float, float]:
        """(roll, forward) PCMD fractions whose tilt cancels the observer's disturbance,
        the pair scaled down together to at most disturbance_max_tilt."""
        fx, fy = obs.cancelling_tilt()
        f_right, f_fwd = world_to_body_xy(fx, fy, yaw_deg)
        m = self.tilt_per_command_rad
        # F_right = sin(phi) cos(theta), F_fwd = -sin(theta) (flight-model.md); small angles
        roll = math.asin(max(-1.0, min(1.0, f_right))) / m
        fwd = math.asin(max(-1.0, min(1.0, f_fwd))) / m
        cap, size = self.control.disturbance_max_tilt, math.hypot(roll, fwd)
        if size > cap:
            roll, fwd = roll * cap / size, fwd * cap / size
        return roll, fwd

    def step(self, target: Target, state: State, dt_s: float, disturbance: DisturbanceObserver | None = None) -> Move:
        sx, sy, svx, svy = state.x, state.y, state.vx, state.vy
        ff_roll = ff_fwd = 0.0
        if disturbance is not None:
            if isinstance(state, PredictedState):
                # the EKF predicted to t + horizon with its model alone: add what the
                # disturbance does over that horizon (constant acceleration)
                h = state.horizon_s
                sx += 0.5 * disturbance.d[0] * h * h
                sy += 0.5 * disturbance.d[1] * h * h
                svx += disturbance.d[0] * h
                svy += disturbance.d[1] * h
            ff_roll, ff_fwd = self.feedforward(disturbance, state.yaw_deg)
        dx, dy = target.x - sx, target.y - sy
        if self.error_limit_m is not None:
            dist = math.hypot(dx, dy)
            if dist <= self.error_limit_m:
                self.error_limit_m = None       # back within it: the ordinary hold from here on
            else:
                dx, dy = dx * self.error_limit_m / dist, dy * self.error_limit_m / dist
        err_right, err_fwd = world_to_body_xy(dx, dy, state.yaw_deg)
        v_right, v_fwd = world_to_body_xy(svx, svy, state.yaw_deg)
        tx = self.pid_x.update(err_right, -v_right, dt_s, ff_roll)
        ty = self.pid_y.update(err_fwd, -v_fwd, dt_s, ff_fwd)
        tz = self.pid_z.update(target.z - state.z, -state.vz, dt_s)
        tyaw = self.pid_yaw.update(wrap_deg(target.yaw_deg - state.yaw_deg), -state.yaw_rate_deg_s, dt_s)
        move = Move(roll=tx.output, pitch=-ty.output, gaz=tz.output, yaw=tyaw.output,
                    terms={"x": tx, "y": ty, "z": tz, "yaw": tyaw})
        if self.control.print_control:
            log.info("control t=%.3f " + " ".join(
                f"{k}: e={v.error:+.3f} P={v.p:+.3f} I={v.i:+.3f} D={v.d:+.3f} -> {v.output:+.3f}"
                for k, v in move.terms.items()), state.t)
        return move

"""One PID loop with output limits and integral anti-windup.

Used by `dronehold.controller.modes` (four of them: body x, body y, z, yaw) on
the error between a target pose and the EKF's predicted pose. No clock and no
I/O: the caller passes the error, its rate and the time step.

    u = P*e + I*integral(e dt) + D*de/dt,   clipped to [out_min, out_max]

The derivative is taken from the measured rate the caller passes (for a fixed
target, de/dt = -velocity), not by differencing the error, so a new target or a
visual position jump gives no derivative kick. Anti-windup (tum_ardrone's): the
integral term is capped at +-integral_limit (in output units), and the integral
is reset at the first zero crossing of the error after `reset()` (a new target),
so what was wound up on the way there never pushes the drone through the target.
Later crossings keep it: against a steady wind the integral is what holds the
drone, and gusts cross zero all the time. While the output is clipped and the
error pushes further into the clip, the integral does not grow (conditional
integration). An optional feed-forward (the disturbance observer's tilt,
dronehold.controller.disturbance) is added before the clip.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from dronehold.errors import ConfigError


@dataclass(frozen=True)
class PidTerms:
    """One step's contributions, for `print_control` and tests."""
    error: float
    p: float
    i: float
    d: float
    output: float           # after clipping
    saturated: bool


class Pid:
    def __init__(self, gains: tuple[float, float, float] | list[float], out_min: float, out_max: float,
                 integral_limit: float) -> None:
        if out_min > out_max:
            raise ConfigError(f"PID output limits reversed: {out_min} > {out_max}")
        self.out_min = float(out_min)
        self.out_max = float(out_max)
        self.integral_limit = float(integral_limit)   # cap on |I * integral|, output units
        self.set_gains(gains)
        self.reset()

    def set_gains(self, gains: tuple[float, float, float] | list[float]) -> None:
        """Change P, I, D live; the integral keeps its contribution I*integral bounded."""
        if len(gains) != 3 or not all(isinstance(g, (int, float)) and math.isfinite(g) for g in gains):
            raise ConfigError(f"PID gains must be three finite numbers [P, I, D], got {list(gains)!r}")
        if any(g < 0 for g in gains):
            raise ConfigError(f"PID gains must not be negative, got {list(gains)!r}")
        self.kp, self.ki, self.kd = (float(g) for g in gains)
        self._cap_integral()

    def reset(self) -> None:
        self.integral = 0.0                 # integral of the error, error units * s
        self._last_error: float | None = None
        self._crossed = False               # the first zero crossing since reset() happened

    def _cap_integral(self) -> None:
        if self.ki > 0.0:
            cap = self.integral_limit / self.ki
            self.integral = max(-cap, min(cap, getattr(self, "integral", 0.0)))
        else:
            self.integral = 0.0

    def update(self, error: float, error_rate: float, dt_s: float, feedforward: float = 0.0) -> PidTerms:
        """feedforward (output units) is added before the clip: with it the limits and the
        anti-windup see the whole command, not the PID's share alone."""
        if not (math.isfinite(error) and math.isfinite(error_rate) and math.isfinite(dt_s) and math.isfinite(feedforward)):
            raise ValueError(f"PID input not finite: error={error}, rate={error_rate}, dt={dt_s}, ff={feedforward}")
        dt_s = max(0.0, dt_s)
        last = self._last_error
        if not self._crossed and last is not None and (last > 0.0 > error or last < 0.0 < error):
            self.integral = 0.0             # first zero crossing: drop what was wound up on the way
            self._crossed = True
        self._last_error = error
        before = self.integral
        self.integral += error * dt_s
        self._cap_integral()
        p = self.kp * error
        i = self.ki * self.integral
        d = self.kd * error_rate
        raw = p + i + d + feedforward
        out = max(self.out_min, min(self.out_max, raw))
        if (raw > self.out_max and error > 0.0) or (raw < self.out_min and error < 0.0):
            # conditional integration: a saturated command cannot use more integral, and
            # what would wind up now has to unwind later as overshoot
            self.integral = before
            i = self.ki * before
        return PidTerms(error=error, p=p, i=i, d=d, output=out, saturated=out != raw)

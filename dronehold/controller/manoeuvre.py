"""The scale manoeuvre: a climb of a few tens of cm and back, at the start of the
first HOLD after a map initialisation (`[mapper] scale_manoeuvre`).

Why: the map's metric scale comes from the init move as the EKF measured it on
navdata alone (tens of % off), and afterwards the horizontal odometry is the
optical flow, whose own scale error of a few % never averages away. The
ultrasonic altitude has no such error; a vertical move of 0.3 m against mm-level
sonar noise fixes the scale to about a per cent within seconds (tum_ardrone's
users fly the same climb by hand; see `dronehold.ekf.scale`). The hold point's
x, y and yaw are held throughout; only the z goal moves.
"""

from __future__ import annotations

from dataclasses import dataclass

REACHED_M = 0.03            # a leg is done within this of its height (as estimated) ...
LEG_TIMEOUT_S = 4.0         # ... or after this long (a climb the drone cannot make must not hang HOLD)
DWELL_S = 0.5               # pause at the top: the sonar and vision settle


@dataclass
class ScaleManoeuvre:
    height_m: float
    phase: str = "up"       # up -> top -> down -> done
    phase_t: float | None = None

    @property
    def done(self) -> bool:
        return self.phase == "done"

    def z_offset(self, now: float, z_est: float, z_hold: float) -> float:
        """The offset to add to the hold point's z at time `now` (estimated z z_est)."""
        if self.phase_t is None:
            self.phase_t = now
        elapsed = now - self.phase_t
        if self.phase == "up":
            if abs(z_est - (z_hold + self.height_m)) <= REACHED_M or elapsed >= LEG_TIMEOUT_S:
                self.phase, self.phase_t = "top", now
            return self.height_m
        if self.phase == "top":
            if elapsed >= DWELL_S:
                self.phase, self.phase_t = "down", now
            return self.height_m
        if self.phase == "down":
            if abs(z_est - z_hold) <= REACHED_M or elapsed >= LEG_TIMEOUT_S:
                self.phase, self.phase_t = "done", now
        return 0.0

"""Consistency of vision with the ultrasonic altitude: a map or anchor that puts
the drone at a height the sonar contradicts is rejected.

`SonarCheck` is used by the EKF stage (`dronehold.ekf.stage`) alone: before a
visual pose goes to the filter, and when a MapUpdate brings a new anchor for
the map in use. It keeps the *sonar reference*, the world-frame height the
ultrasonic implies:

    z_sonar(t) = navdata odometry z(t) + offset

The odometry z (`DelayedFusion.odometry_at`) integrates ultrasonic increments
without the floor steps the filter detected; the offset starts at the first
packet's altitude (where the filter puts world z = 0 + altitude) and follows
the accepted visual heights at most `sonar_follow_m_s`, so a floor slope under
the drone or a scale still converging moves it slowly, while a wrong anchor or a
wrong map (a jump) is never absorbed: rejected poses do not move it.

A visual body height z_v is consistent when |z_v - z_sonar| <= bound:

    bound = sonar_gate_m                       sonar noise, floor steps below floor_step_m,
                                               tracker z noise at good tracking
          + 3 sqrt(R_zz)                       the pose's own z noise (bad tracking, few points)
          + (3 sigma_scale + |scale - scale_est|) * |dz_map|

dz_map is the pose's vertical distance from the anchor point in nominal map
metres: a scale error e moves z_v by e * dz_map, so a bound that grows with the
scale's uncertainty (and with the rate-limited scale still catching up with its
estimate) never rejects a true climb while the scale converges. The check says
nothing (accepts) outside the ultrasonic's range or on the ground.

`sonar_reinit_after` rejections in a row mean the map (or its anchor) is wrong,
not one pose: the caller raises an event that suggests re-initialising the map.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass
class SonarVerdict:
    ok: bool
    checked: bool            # False: no sonar to compare with (out of range, on the ground)
    z_sonar_m: float = 0.0
    bound_m: float = 0.0
    residual_m: float = 0.0  # z_visual - z_sonar


class SonarCheck:
    def __init__(self, gate_m: float, follow_m_s: float, reinit_after: int,
                 min_range_m: float, max_range_m: float) -> None:
        self.gate_m = gate_m
        self.follow_m_s = follow_m_s
        self.reinit_after = reinit_after
        self.min_range_m = min_range_m
        self.max_range_m = max_range_m
        self.offset_m: float | None = None    # world z of odometry z = 0
        self._t_follow: float | None = None
        self.rejected = 0                     # poses rejected in total
        self.streak = 0                       # consecutive rejections
        self.anchors_rejected = 0

    def start(self, first_altitude_m: float) -> None:
        """The first navdata: the filter's world z starts at its ultrasonic altitude."""
        if self.offset_m is None:
            self.offset_m = float(first_altitude_m)

    def bound(self, R_zz: float, dz_map_m: float, scale_sigma: float, scale_lag: float) -> float:
        return self.gate_m + 3.0 * math.sqrt(max(R_zz, 0.0)) + (3.0 * scale_sigma + abs(scale_lag)) * abs(dz_map_m)

    def compare(self, z_visual_m: float, odometry_z_m: float | None, altitude_m: float | None, flying: bool,
                bound_m: float) -> SonarVerdict:
        """Is this visual height consistent with the sonar? No counting (see `record`)."""
        if (self.offset_m is None or odometry_z_m is None or altitude_m is None or not flying
                or not self.min_range_m <= altitude_m < self.max_range_m):
            return SonarVerdict(True, False)
        z_sonar = odometry_z_m + self.offset_m
        residual = z_visual_m - z_sonar
        return SonarVerdict(abs(residual) <= bound_m, True, z_sonar, bound_m, residual)

    def record(self, t: float, verdict: SonarVerdict) -> None:
        """Count a pose's verdict; an accepted one moves the reference towards it
        (rate-limited, see the module docstring)."""
        if not verdict.checked:
            return
        if not verdict.ok:
            self.rejected += 1
            self.streak += 1
            return
        self.streak = 0
        if self._t_follow is not None and t > self._t_follow and self.offset_m is not None:
            step = self.follow_m_s * min(t - self._t_follow, 1.0)
            self.offset_m += max(-step, min(step, verdict.residual_m))
        self._t_follow = t if self._t_follow is None else max(self._t_follow, t)

    @property
    def map_suspect(self) -> bool:
        """Exactly at the reinit_after-th rejection in a row (one event per streak)."""
        return self.streak == self.reinit_after

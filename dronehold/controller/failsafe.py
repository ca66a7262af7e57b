"""The controller's failsafes: watchdogs that override what the current mode asks for.

`Failsafes` is fed by `dronehold.controller.core.Controller` with the arrival
times of states, navdata, heartbeats and the vision quality, and evaluated once
per command period. Each failsafe is a named condition with an action:

  stale_state     no fresh state for failsafe.stale_state_s (steering modes) -> hover
  vision_coast    vision lost in HOLD/GOTO: keep steering on the filter's dead
                  reckoning for failsafe.vision_coast_s (failsafe.dead_reckoning_s
                  before vision was ever good: the init move of the reference thesis (Škoda 2014) flies that way) ...
  vision_lost     ... then hover until vision returns; HOLD then resumes
  position_uncertain  HOLD/GOTO once vision has been good: the steering state's
                  horizontal 1-sigma (largest eigenvalue of the EKF's x/y
                  covariance) above failsafe.max_position_sigma_m -> hover (PCMD
                  flag 0, the firmware's own hover) instead of steering on an
                  estimate that says it may be off by that much; latched until
                  the sigma is below failsafe.resume_position_sigma_m with vision
                  usable again. The EKF grows that sigma while it coasts on an
                  optical flow it could not verify (or knows dead), so this cuts
                  the vision_coast short exactly when the coast is worth little
  link_lost       navdata silent for failsafe.link_lost_s -> hover
  link_lost_land  ... still silent after failsafe.link_lost_land_s -> land
  low_battery     battery below failsafe.low_battery_pct while airborne -> land
  stage_dead      no Heartbeat for failsafe.stage_dead_s from a stage the
                  controller needs -> hover while the supervisor restarts it

Every change is reported as `Event(kind="failsafe", name, active, text=cause)`,
and the active names go into the Command's `cause`. Watchdogs arm on the first
message of their kind (before the first navdata the link is not connected, not
lost). The strongest active action wins: land > hover > coast.

After a hover override the controller resets the PID integrators and lets the
PIDs see at most failsafe.resume_max_error_m of horizontal error until the
drone is back within it (`PositionController.limit_error`): the estimate may
have moved by decimetres when vision came back, and the full error would tilt
the drone to its limit (a lurch).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from dronehold.config import FailsafeSettings
from dronehold.messages import Event, event

ACTION_RANK = {"coast": 1, "hover": 2, "land": 3}
STEERING_MODES = ("HOLD", "GOTO")           # modes that steer on the state
STATE_MODES = ("MANUAL", "HOLD", "GOTO")    # modes in which a stale state matters


@dataclass(frozen=True)
class Verdict:
    action: str | None          # None | "coast" | "hover" | "land"
    active: tuple[str, ...]     # names of the active failsafes, in FAILSAFES order

    @property
    def cause(self) -> str:
        return ",".join(self.active)


FAILSAFES: dict[str, str] = {
    "stale_state": "hover", "vision_coast": "coast", "vision_lost": "hover",
    "link_lost": "hover", "link_lost_land": "land", "low_battery": "land", "stage_dead": "hover",
    "position_uncertain": "hover",
}


def horizontal_sigma_m(covariance: list[float] | tuple[float, ...] | None) -> float | None:
    """1-sigma of the horizontal position along its worst direction: the square root of
    the larger eigenvalue of the x/y block of a row-major 10x10 State covariance (None
    when the state carries none or it is not finite)."""
    if not covariance or len(covariance) != 100:
        return None
    a, b, d = covariance[0], 0.5 * (covariance[1] + covariance[10]), covariance[11]
    if not all(math.isfinite(v) for v in (a, b, d)):
        return None
    lam = 0.5 * (a + d) + math.sqrt(max(0.0, 0.25 * (a - d) ** 2 + b * b))
    return math.sqrt(max(0.0, lam))


class Failsafes:
    def __init__(self, settings: FailsafeSettings, needed_stages: tuple[str, ...] = ("link", "ekf")) -> None:
        self.s = settings
        self.needed_stages = tuple(needed_stages)
        self.last_state_t: float | None = None      # when the newest state was produced
        self.last_navdata_t: float | None = None    # arrival of the newest navdata
        self.battery_pct: int | None = None
        self.vision_good_t: float | None = None     # last time vision was usable
        self.vision_ok = True
        self.sigma_xy_m: float | None = None        # horizontal 1-sigma of the newest steering state
        self.uncertain = False                      # position_uncertain latched
        self.heartbeat_t: dict[str, float] = {}     # stage -> last heartbeat time
        self.stage_down: set[str] = set()           # stages reported dead by an Event
        self.active: dict[str, str] = {}            # name -> cause text

    # ------------------------------------------------------------------ inputs
    def on_state(self, produced_t: float, vision: str, covariance: list[float] | None = None) -> None:
        self.last_state_t = produced_t if self.last_state_t is None else max(self.last_state_t, produced_t)
        self.vision_ok = vision in ("good", "bad")
        self.sigma_xy_m = horizontal_sigma_m(covariance)
        if self.vision_ok:
            self.vision_good_t = produced_t

    def on_navdata(self, arrival_t: float, battery_pct: int) -> None:
        self.last_navdata_t = arrival_t if self.last_navdata_t is None else max(self.last_navdata_t, arrival_t)
        self.battery_pct = battery_pct

    def on_heartbeat(self, stage: str, t: float) -> None:
        self.heartbeat_t[stage] = max(t, self.heartbeat_t.get(stage, t))
        self.stage_down.discard(stage)

    def on_stage_up(self, stage: str) -> None:
        """Restarted: the failsafe still waits for its first heartbeat (stage_dead_s)."""
        self.stage_down.discard(stage)

    def on_stage_down(self, stage: str) -> None:
        """The supervisor reported the stage dead (before its heartbeat times out)."""
        if stage in self.needed_stages:
            self.stage_down.add(stage)

    # -------------------------------------------------------------- evaluation
    def _conditions(self, now: float, mode: str, mode_entered_t: float, flying: bool) -> dict[str, str]:
        s, on = self.s, {}
        if mode in STATE_MODES and self.last_state_t is not None and now - self.last_state_t > s.stale_state_s:
            on["stale_state"] = f"no state for {now - self.last_state_t:.3f} s (> {s.stale_state_s} s)"
        if mode in STEERING_MODES and not self.vision_ok and self.last_state_t is not None:
            # coast from the later of: vision last usable, the steering mode entered.
            # Before vision was ever usable (no map yet) the filter is navdata-only by
            # design — the thesis's ~10 cm init move is flown that way — so the allowance
            # is the longer dead_reckoning_s; past it, a HOLD on navdata alone would
            # fly off on the optical flow's bias (metres in the corridor scene).
            if self.vision_good_t is None:
                since, allowance = mode_entered_t, s.dead_reckoning_s
            else:
                since, allowance = max(self.vision_good_t, mode_entered_t), s.vision_coast_s
            lost_s = now - since
            if lost_s > allowance:
                on["vision_lost"] = f"vision lost for {lost_s:.2f} s (> {allowance} s without it)"
            else:
                on["vision_coast"] = f"vision lost {lost_s:.2f} s ago, coasting on the filter"
        sigma = self.sigma_xy_m
        if mode in STEERING_MODES and self.vision_good_t is not None and sigma is not None:
            # before vision was ever good the filter is navdata-only by design (dead_reckoning_s)
            if sigma > s.max_position_sigma_m:
                self.uncertain = True
            elif sigma < s.resume_position_sigma_m and self.vision_ok:
                self.uncertain = False
        else:
            self.uncertain = False
        if self.uncertain:
            on["position_uncertain"] = (f"position sigma {sigma:.3f} m (> {s.max_position_sigma_m} m, resumes below "
                                        f"{s.resume_position_sigma_m} m with vision): not steering on the estimate")
        if self.last_navdata_t is not None:
            silent_s = now - self.last_navdata_t
            if silent_s > s.link_lost_s:
                on["link_lost"] = f"no navdata for {silent_s:.2f} s (> {s.link_lost_s} s)"
            if silent_s > s.link_lost_land_s and flying:
                on["link_lost_land"] = f"no navdata for {silent_s:.2f} s (> {s.link_lost_land_s} s)"
        if self.battery_pct is not None and self.battery_pct < s.low_battery_pct:
            on["low_battery"] = f"battery {self.battery_pct} % (< {s.low_battery_pct} %)"
        dead = []
        for stage in self.needed_stages:
            last = self.heartbeat_t.get(stage)
            if stage in self.stage_down or (last is not None and now - last > s.stage_dead_s):
                dead.append(stage)
        if dead:
            on["stage_dead"] = "no heartbeat from " + ", ".join(dead)
        return on

    def evaluate(self, now: float, mode: str, mode_entered_t: float, flying: bool) -> tuple[Verdict, list[Event]]:
        """mode_entered_t: when the current mode began (the vision coast never
        starts before HOLD/GOTO does)."""
        on = self._conditions(now, mode, mode_entered_t, flying)
        events = []
        for name in FAILSAFES:
            was, now_on = name in self.active, name in on
            if now_on and not was:
                events.append(event("controller", now, name, on[name], kind="failsafe",
                                    severity="warning" if FAILSAFES[name] != "land" else "error"))
            elif was and not now_on:
                events.append(event("controller", now, name, f"cleared ({self.active[name]})", kind="failsafe",
                                    active=False))
        self.active = on
        names = tuple(n for n in FAILSAFES if n in on)
        action = None
        for n in names:
            a = FAILSAFES[n]
            if n == "low_battery" and not flying:
                continue            # on the ground it only blocks take-off
            if action is None or ACTION_RANK[a] > ACTION_RANK[action]:
                action = a
        return Verdict(action, names), events

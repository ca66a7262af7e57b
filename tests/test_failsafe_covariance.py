"""The covariance-driven failsafe: HOLD stops steering on an estimate whose
horizontal sigma passed failsafe.max_position_sigma_m (hover command, an Event,
the name in the Command's cause), resumes once vision is back and the sigma
small, with integrators reset and the return rate-limited. Synthetic state
streams through a ControllerStage at 100 Hz."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dronehold.config import Settings
from dronehold.controller.failsafe import horizontal_sigma_m
from dronehold.controller.stage import ControllerStage
from dronehold.messages import Command, Event, Navdata, OperatorRequest, PredictedState

FLYING = 3 << 16


def covariance(sigma_x: float, sigma_y: float | None = None, rho: float = 0.0) -> list[float]:
    sy = sigma_x if sigma_y is None else sigma_y
    P = np.eye(10) * 0.01
    P[0, 0], P[1, 1] = sigma_x ** 2, sy ** 2
    P[0, 1] = P[1, 0] = rho * sigma_x * sy
    return P.ravel().tolist()


class Flight:
    def __init__(self, settings: Settings | None = None) -> None:
        self.stage = ControllerStage(settings or Settings())
        self.t = 0.0

    def run(self, duration_s: float, sigma: float = 0.03, vision: str = "good", x: float = 0.0, vx: float = 0.0):
        out = []
        end = self.t + duration_s
        while self.t < end - 1e-9:
            self.t = round(self.t + 0.01, 6)
            out += self.stage.handle(Navdata(t=self.t - 0.03, t_arrival=self.t, ctrl_state=FLYING, battery_pct=80))
            out += self.stage.handle(PredictedState(t=self.t + 0.1, horizon_s=0.1, x=x, vx=vx, z=1.0, flying=True,
                                                    vision=vision, covariance=covariance(sigma)))
            out += self.stage.tick(self.t)
        return out

    def hold(self):
        return self.stage.handle(OperatorRequest(t=self.t, request_id="x", action="hold"))


def commands(msgs) -> list[Command]:
    return [m for m in msgs if isinstance(m, Command)]


def events(msgs, name) -> list[Event]:
    return [m for m in msgs if isinstance(m, Event) and m.kind == "failsafe" and m.name == name]


def test_horizontal_sigma_is_the_worst_direction():
    assert horizontal_sigma_m(covariance(0.1, 0.2)) == pytest.approx(0.2)
    # correlated x/y: the largest eigenvalue, not the larger diagonal entry
    P = np.array(covariance(0.1, 0.1, rho=0.8)).reshape(10, 10)[:2, :2]
    assert horizontal_sigma_m(covariance(0.1, 0.1, rho=0.8)) == pytest.approx(math.sqrt(np.linalg.eigvalsh(P)[-1]))
    assert horizontal_sigma_m([]) is None and horizontal_sigma_m([0.0] * 99) is None
    assert horizontal_sigma_m([math.nan] * 100) is None


def test_growing_sigma_hovers_before_the_coast_timer_and_resumes_with_vision():
    f = Flight()
    f.run(0.2)
    f.hold()
    f.run(0.2)
    out = f.run(0.2, sigma=0.10, vision="lost")          # coasting: sigma still below the bound
    assert events(out, "vision_coast")[0].active and not events(out, "position_uncertain")
    assert commands(out)[-1].kind == "move"
    out = f.run(0.2, sigma=0.20, vision="lost")          # 0.4 s into the coast, far before vision_coast_s = 1 s
    on = events(out, "position_uncertain")
    assert len(on) == 1 and on[0].active and on[0].severity == "warning" and "0.200" in on[0].text
    assert commands(out)[-1].kind == "hover" and "position_uncertain" in commands(out)[-1].cause
    assert not events(out, "vision_lost")
    # vision back, but the sigma still between the two thresholds: latched, still hovering
    out = f.run(0.1, sigma=0.12)
    assert not events(out, "position_uncertain") and commands(out)[-1].kind == "hover"
    out = f.run(0.1, sigma=0.05)
    off = events(out, "position_uncertain")
    assert len(off) == 1 and not off[0].active
    assert commands(out)[-1].kind == "move" and commands(out)[-1].mode == "HOLD"


def test_sigma_small_but_vision_lost_does_not_resume():
    f = Flight()
    f.run(0.2)
    f.hold()
    f.run(0.2)
    f.run(0.3, sigma=0.3, vision="lost")
    out = f.run(0.1, sigma=0.03, vision="lost")     # sigma says fine, but nothing new backs it
    assert commands(out)[-1].kind == "hover" and "position_uncertain" in commands(out)[-1].cause


def test_before_vision_was_ever_good_the_sigma_does_not_stop_dead_reckoning():
    # take-off and the init move of the reference thesis (Škoda 2014) fly on navdata by design (dead_reckoning_s)
    f = Flight()
    f.run(0.2, sigma=0.5, vision="lost")
    f.hold()
    out = f.run(1.0, sigma=0.5, vision="lost")
    assert not events(out, "position_uncertain")
    assert commands(out)[-1].kind == "move"


def test_states_without_covariance_leave_the_timers_in_charge():
    f = Flight()
    f.run(0.2)
    f.hold()
    st = f.stage
    out = []
    for k in range(60):
        f.t = round(f.t + 0.01, 6)
        out += st.handle(Navdata(t=f.t - 0.03, t_arrival=f.t, ctrl_state=FLYING, battery_pct=80))
        out += st.handle(PredictedState(t=f.t + 0.1, horizon_s=0.1, z=1.0, flying=True, vision="lost"))
        out += st.tick(f.t)
    assert not events(out, "position_uncertain") and commands(out)[-1].kind == "move"


def _return_tilts(resume_max_error_m: float) -> list[float]:
    """Hover override, then vision back with the estimate 0.6 m off the hold point:
    the roll of the first commands after the resume."""
    f = Flight(Settings().replace(failsafe={"resume_max_error_m": resume_max_error_m}))
    f.run(0.2)
    f.hold()
    f.run(0.5, x=0.0)
    f.run(0.4, sigma=0.3, vision="lost", x=-0.6)
    out = f.run(0.3, sigma=0.03, x=-0.6)
    return [c.roll for c in commands(out) if c.kind == "move"]


def test_return_after_the_hover_is_rate_limited_not_a_lurch():
    slow = _return_tilts(0.15)
    full = _return_tilts(10.0)                      # no cap: the whole 0.6 m error at once
    kp = Settings().control.pid[0]
    assert slow and full
    print(f"first roll after resume: {slow[0]:.3f} with the cap, {full[0]:.3f} without")
    assert max(abs(r) for r in slow) <= kp * 0.15 + 0.02     # P on the capped error (+ the tiny I term)
    assert max(abs(r) for r in full) >= 0.45                 # near the tilt limit
    assert slow[0] > 0.0                                      # still towards the hold point (+x: right)


def test_cap_releases_once_back_within_it():
    f = Flight()
    f.run(0.2)
    f.hold()
    f.run(0.3)
    f.run(0.4, sigma=0.3, vision="lost", x=-0.6)
    f.run(0.1, sigma=0.03, x=-0.6)
    assert f.stage.core.position.error_limit_m == pytest.approx(0.15)
    f.run(0.1, sigma=0.03, x=-0.1)
    assert f.stage.core.position.error_limit_m is None
    out = f.run(0.05, sigma=0.03, x=-0.1)
    kp = Settings().control.pid[0]
    assert commands(out)[-1].roll == pytest.approx(kp * 0.1, abs=0.03)

"""Vision lost right after HOLD in the corridor, in lockstep against the
simulator's truth: the map has only just started tracking, so the optical-flow
check has no moving window yet, and the corridor's plain floor gives the flow no
lock. The EKF's position sigma must grow with the drift it cannot see, and the
controller must stop steering on it (hover, position_uncertain) before the
vision_coast_s timer would."""

from __future__ import annotations

import math

import numpy as np
import pytest

from dronehold.config import Settings
from dronehold.messages import Command, Event, PredictedState
from lockstep_flight import calm_flight, run_until, take_off_and_map

OCCLUDE_AFTER_HOLD_S = 0.2
OCCLUSION_S = 2.0


class _Tap:
    def __init__(self) -> None:
        self.predicted: PredictedState | None = None
        self.log: list[tuple[float, float]] = []        # (filter time, sigma_xy)
        self.commands: list[Command] = []
        self.events: list[Event] = []

    def __call__(self, msg) -> None:
        if isinstance(msg, PredictedState):
            self.predicted = msg
            P = np.array(msg.covariance).reshape(10, 10)
            self.log.append((msg.t - msg.horizon_s, float(np.sqrt(np.linalg.eigvalsh(P[:2, :2])[-1]))))
        elif isinstance(msg, Command):
            self.commands.append(msg)
        elif isinstance(msg, Event):
            self.events.append(msg)


@pytest.mark.slow
def test_corridor_occlusion_right_after_hold_hovers_on_the_covariance():
    settings = Settings()
    rt, drone = calm_flight(settings, "corridor")
    tap = _Tap()
    rt.subscribe(tap)
    fusion = rt.stage("ekf").fusion
    take_off_and_map(rt, lambda: tap.predicted)
    assert not fusion.flow_verified and not fusion.flow_unlocked     # the check has had no say yet
    assert rt.request("hold", on=True).ok
    t_hold = rt.now
    t_occ = t_hold + OCCLUDE_AFTER_HOLD_S
    drone.occlude(t_occ, t_occ + OCCLUSION_S)
    truth0 = rt.truth().position_m
    n_cmd = len(tap.commands)
    run_until(rt, t_occ + 1.5)

    on = [e for e in tap.events if e.kind == "failsafe" and e.name == "position_uncertain" and e.active]
    assert on, "no position_uncertain failsafe"
    coast_s = settings.failsafe.vision_coast_s
    print(f"position_uncertain {on[0].t - t_occ:.2f} s after the occlusion began ({on[0].text})")
    assert on[0].t - t_occ < coast_s          # earlier than the vision_lost timer
    after = [c for c in tap.commands[n_cmd:] if c.t > on[0].t + 0.05]
    assert after and all(c.kind == "hover" for c in after)
    assert all("position_uncertain" in c.cause for c in after)
    # the sigma the controller read is honest about the drift it could not see
    est = tap.predicted
    truth = rt.truth().position_m
    err = math.hypot(est.x - truth[0], est.y - truth[1])
    sigma = tap.log[-1][1]
    drift = math.hypot(truth[0] - truth0[0], truth[1] - truth0[1])
    print(f"1.5 s into the occlusion: drifted {drift:.2f} m, estimate off {err:.2f} m, sigma {sigma:.2f} m")
    assert sigma > 0.5 * err
    rt.close()

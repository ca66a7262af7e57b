"""The feature-poor corridor: what its hold failure is, and that losing vision there is safe.

Measured (README-level detail in the lead's report): in the corridor the tracker
keeps 100-150 of 200-350 searched points (quality "good") for as long as the
drone stays between the walls; what fails is the estimate. The simulated optical
flow has no lock on the plain floor, so the navdata velocity is a drifting
random walk near 0 m/s, and the EKF fuses it at nav_velocity_sigma_m_s = 0.4
(~200 Hz) against 15 Hz visual poses: its velocity stays ~0 while the drone
moves at up to 0.7 m/s, the position lags truth by 0.1-0.3 m, the PID's D term
has no damping and the hold oscillates with growing amplitude into the side wall,
where tracking is lost. These tests fly the corridor with the navdata velocity
de-weighted in the EKF (a settings change only): the hold then meets the reference thesis's (Škoda 2014)
bound, which places the fix in the EKF's navdata-velocity weighting, not in
vision. The occlusion profile also checks the safety side: once vision is gone
for longer than failsafe.vision_coast_s, the controller only sends hover.
"""

from __future__ import annotations

import dataclasses

import pytest

from dronehold.config import SCENES_DIR, Settings
from dronehold.messages import Command, State
from dronehold.runtime import lockstep
from dronehold.bench.hold import run_experiment
from hold_helpers import assert_held_within_seed_bound

CORRIDOR = SCENES_DIR / "corridor.toml"
# navdata velocity noise while vision is good: loose enough that the flow's
# no-lock random walk cannot override the visual poses
LOOSE_NAV_VELOCITY_SIGMA_M_S = 3.0
# the controller runs on its own tick: allow a few of them past the coast time
COAST_MARGIN_S = 0.15


def _loose_settings() -> Settings:
    s = Settings()
    return dataclasses.replace(s, ekf=dataclasses.replace(s.ekf, nav_velocity_sigma_m_s=LOOSE_NAV_VELOCITY_SIGMA_M_S))


@pytest.fixture(scope="module")
def occluded_flight():
    s = _loose_settings()
    log: list[tuple[float, str, str]] = []       # (t, "vision", quality) / (t, "command", kind)

    def record(msg):
        if isinstance(msg, State):                  # the failsafe's vision input (a PredictedState is stamped ahead)
            log.append((msg.t, "vision", msg.vision))
        elif isinstance(msg, Command):
            log.append((msg.t, "command", msg.kind))

    original_init = lockstep.Lockstep.__init__

    def init_and_record(self, *args, **kwargs):
        original_init(self, *args, **kwargs)
        self.subscribe(record)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(lockstep.Lockstep, "__init__", init_and_record)
        result, _ = run_experiment(s, CORRIDOR, "occlusion", push_m=0.2, duration_s=20.5, seed=1,
                                   variants=("dronehold",), pre_push_s=10.0)
    return s, result, log


@pytest.mark.slow
def test_corridor_holds_when_navdata_velocity_does_not_override_vision():
    result, _ = run_experiment(_loose_settings(), CORRIDOR, "calm", push_m=0.2, duration_s=20.5, seed=1,
                               variants=("dronehold",), pre_push_s=6.0)
    assert_held_within_seed_bound(result)


@pytest.mark.slow
def test_vision_lost_longer_than_coast_means_hover_only(occluded_flight):
    s, _, log = occluded_flight
    coast_s = s.failsafe.vision_coast_s
    ever_good, lost_since = False, None
    checked = 0
    for t, what, value in log:                          # in the order the pipeline produced them
        if what == "vision":
            if value in ("good", "bad"):                # what the failsafe counts as usable
                ever_good, lost_since = True, None
            elif value == "lost" and lost_since is None and ever_good:
                lost_since = t
        elif lost_since is not None and t - lost_since > coast_s + COAST_MARGIN_S:
            assert value == "hover", f"command {value!r} at t={t:.2f} s, vision lost since {lost_since:.2f} s"
            checked += 1
    assert checked > 0, "the occlusion never took vision away for longer than the coast time"

"""The chaos benchmark's bookkeeping (`dronehold bench chaos`): recovery per fault
from the telemetry that follows it, deviations from the hold point, memory and fd
growth per minute, crashes as restarts nobody caused. The flights themselves are
the benchmark (process runtime); here the scoring is fed by hand."""

import random

import pytest

from dronehold.bench import chaos
from dronehold.errors import DroneholdError
from dronehold.messages import Telemetry


class _Truth:
    def __init__(self):
        self.pos = (0.0, 0.0)

    def poll(self):
        return {"x": self.pos[0], "y": self.pos[1]}


def _chaos(kinds=()):
    c = chaos.Chaos(stack=None, client=None, truth=_Truth(), disturb_endpoint="", rng=random.Random(1),
                    kinds=kinds, every_s=(15.0, 30.0), say=lambda s: None)
    c.sample = lambda minute: c.samples.append(chaos.Sample(minute, 100.0 + minute, 50, 9))
    return c


def test_recovery_is_counted_from_the_fault_end_to_good_hold(monkeypatch):
    clock = [100.0]
    monkeypatch.setattr(chaos.time, "monotonic", lambda: clock[0])
    c = _chaos()
    hold = Telemetry(mode="HOLD", quality="good")
    c.during_hold(hold)                                          # HOLD begins at (0, 0)
    c.faults.append(chaos.Fault("stop", "ekf", 101.0, 103.0))
    c.truth.pos = (0.08, 0.0)
    clock[0] = 102.0
    c.during_hold(Telemetry(mode="HOLD", quality="good", failsafes=["stale_state"]))
    clock[0] = 103.5
    c.during_hold(Telemetry(mode="HOLD", quality="lost"))        # not good yet
    c.truth.pos = (0.02, 0.0)
    clock[0] = 104.2
    c.during_hold(hold)
    clock[0] = 170.0                                             # a minute later: a sample
    c.during_hold(hold)
    out = c.figures(restarts=0, daemon_alive=True)
    assert out["faults"] == 1 and out["hold_resumed_all"]
    assert out["median_recovery_s"] == pytest.approx(1.2)
    assert out["max_deviation_m"] == pytest.approx(0.08)
    assert out["per_fault"][0]["max_deviation_m"] == pytest.approx(0.08)
    assert [s["minute"] for s in out["per_minute"]] == [0, 1]
    assert out["crashes"] == 0


def test_unrecovered_faults_and_unexplained_restarts_are_reported(monkeypatch):
    clock = [0.0]
    monkeypatch.setattr(chaos.time, "monotonic", lambda: clock[0])
    c = _chaos()
    c.during_hold(Telemetry(mode="HOLD", quality="good"))
    c.faults.append(chaos.Fault("kill", "tracker", 1.0, 1.0))
    c.kills = 1
    clock[0] = 5.0
    c.during_hold(Telemetry(mode="MANUAL", quality="lost"))
    out = c.figures(restarts=3, daemon_alive=False)
    assert not out["hold_resumed_all"] and out["median_recovery_s"] is None
    assert out["crashes"] == 1 + 2                      # the supervisor, and two restarts we did not cause


def test_every_parses_and_rejects():
    assert chaos._parse_every("15-30") == (15.0, 30.0)
    assert chaos._parse_every("20") == (20.0, 20.0)
    with pytest.raises(DroneholdError):
        chaos._parse_every("30-15")

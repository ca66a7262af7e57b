"""Vision against the sonar: a map or anchor whose implied altitude the ultrasonic
contradicts is rejected (and a run of them suggests re-initialising the map); a
true altitude change, a floor step and a scale still converging are accepted.
Synthetic flights from dronehold.bench.ekf_scenario, figures against its truth."""

from __future__ import annotations

import pytest

from dronehold.config import Settings
from dronehold.bench import ekf_scenario as scenario
from dronehold.ekf.altitude import SonarCheck
from dronehold.messages import Event

CLIMB = [(0.0, 0.0, 1.0, 0.0), (0.3, 0.2, 2.0, 0.0), (0.0, 0.4, 2.0, 10.0), (-0.2, 0.0, 1.0, 0.0)]


def _run(settings: Settings | None = None, **kw) -> scenario.Run:
    kw.setdefault("duration_s", 10.0)
    kw.setdefault("seed", 3)
    return scenario.run_stage(scenario.generate(scenario.Scenario(**kw)), settings or Settings())


def _max_z_error(run: scenario.Run, t_from: float = 2.0) -> float:
    return max(abs(s.z - run.flight.truth.position_at(s.t)[0][2]) for s in run.states if s.t >= t_from)


class _Recorder:
    """An EkfStage wrapper that keeps every Event it emits."""

    def __init__(self, settings: Settings) -> None:
        from dronehold.ekf.stage import EkfStage
        self.stage = EkfStage(settings)
        self.events: list[Event] = []

    def handle(self, msg):
        out = self.stage.handle(msg)
        self.events += [m for m in out if isinstance(m, Event)]
        return out


def _run_events(settings: Settings | None = None, **kw) -> tuple[scenario.Run, list[Event]]:
    kw.setdefault("duration_s", 10.0)
    kw.setdefault("seed", 3)
    rec = _Recorder(settings or Settings())
    run = scenario.run_stage(scenario.generate(scenario.Scenario(**kw)), stage=rec)
    return run, rec.events


def test_map_one_metre_off_the_sonar_is_rejected_and_suggests_reinit():
    run, events = _run_events(anchor_error_m=(0.0, 0.0, 1.0))
    info = run.stage.stage.info()
    names = [e.name for e in events]
    print(f"wrong map: {info['vision_altitude_rejected']} poses rejected, {info['vision_fused']} fused, "
          f"max z error {_max_z_error(run):.3f} m")
    assert info["vision_fused"] == 0 and info["vision_reanchored"] == 0
    assert info["vision_altitude_rejected"] > 250
    assert "vision_altitude_rejected" in names
    inconsistent = [e for e in events if e.name == "map_inconsistent"]
    assert len(inconsistent) == 1 and inconsistent[0].severity == "warning" and "init_map" in inconsistent[0].text
    assert _max_z_error(run) < 0.05           # the filter stays on the sonar


def test_without_the_check_the_wrong_map_drags_the_filter_off():
    # the same flight with the check effectively off: the gate's re-anchoring accepts the map
    run = _run(Settings().replace(ekf={"sonar_gate_m": 5.0}), anchor_error_m=(0.0, 0.0, 1.0))
    assert run.stage.info()["vision_reanchored"] >= 1
    assert _max_z_error(run) > 0.8


@pytest.mark.parametrize("true_scale", [1.0, 1.3, 0.7])
def test_true_climb_of_one_metre_is_accepted_while_the_scale_converges(true_scale):
    run = _run(duration_s=12.0, waypoints=CLIMB, true_scale=true_scale)
    info = run.stage.info()
    assert info["vision_altitude_rejected"] == 0 and info["anchors_rejected"] == 0
    assert info["vision_fused"] > 300
    assert abs(info["scale"] - true_scale) < 0.05 * true_scale
    assert _max_z_error(run) < 0.15


def test_floor_step_under_the_drone_is_not_a_contradiction():
    run = _run(duration_s=12.0, floor_boxes=[(0.2, 2.0, -2.0, 2.0, 0.5)])
    info = run.stage.info()
    assert info["floor_steps"] >= 1
    assert info["vision_altitude_rejected"] == 0
    assert scenario.figures(run)["filtered"] < 0.06


def test_reanchor_that_makes_the_world_jump_in_z_is_refused():
    run, events = _run_events(reanchor_at_s=5.0, reanchor_error_m=(0.0, 0.0, 1.0))
    info = run.stage.stage.info()
    assert info["anchors_rejected"] == 1
    assert [e.name for e in events].count("anchor_rejected") == 1
    assert info["vision_altitude_rejected"] == 0      # the old anchor stayed: poses still agree
    assert _max_z_error(run) < 0.05
    assert scenario.figures(run, t_from=5.5)["filtered"] < 0.05


def test_reanchor_that_keeps_the_height_is_accepted():
    # a horizontal correction of the anchor is the mapper's business, not the sonar's
    run = _run(reanchor_at_s=5.0, reanchor_error_m=(0.3, -0.2, 0.05))
    info = run.stage.info()
    assert info["anchors_rejected"] == 0
    assert info["vision_altitude_rejected"] == 0


# ------------------------------------------------------------------ SonarCheck alone

def _check() -> SonarCheck:
    c = SonarCheck(gate_m=0.3, follow_m_s=0.05, reinit_after=3, min_range_m=0.22, max_range_m=6.0)
    c.start(1.0)
    return c


def test_bound_grows_with_noise_and_scale_uncertainty_times_height_above_anchor():
    c = _check()
    assert c.bound(0.0, 0.0, 0.3, 0.0) == pytest.approx(0.3)
    assert c.bound(0.01, 0.0, 0.0, 0.0) == pytest.approx(0.3 + 0.3)
    assert c.bound(0.0, 2.0, 0.1, 0.0) == pytest.approx(0.3 + 0.6)
    assert c.bound(0.0, -2.0, 0.1, 0.05) == pytest.approx(0.3 + 0.7)


def test_no_sonar_no_verdict():
    c = _check()
    for altitude, flying in ((0.1, True), (6.5, True), (1.0, False), (None, True)):
        v = c.compare(5.0, 0.0, altitude, flying, 0.3)
        assert v.ok and not v.checked
    fresh = SonarCheck(0.3, 0.05, 3, 0.22, 6.0)     # before the first navdata
    assert not fresh.compare(5.0, 0.0, 1.0, True, 0.3).checked


def test_reference_follows_accepted_heights_slowly_and_never_a_rejected_one():
    c = _check()
    # accepted poses 0.2 m above the reference for 2 s at 30 Hz: it moves at most 0.05 m/s
    for k in range(61):
        v = c.compare(1.2, 0.0, 1.0, True, 0.3)
        assert v.ok and v.checked
        c.record(k / 30.0, v)
    assert c.offset_m == pytest.approx(1.0 + 0.05 * 2.0, abs=1e-6)
    # a jump: rejected, counted, and the reference does not move
    before = c.offset_m
    for k in range(3):
        v = c.compare(2.5, 0.0, 1.0, True, 0.3)
        assert not v.ok and v.residual_m == pytest.approx(2.5 - before)
        c.record(2.1 + k / 30.0, v)
    assert c.offset_m == before and c.rejected == 3 and c.streak == 3 and c.map_suspect
    c.record(2.3, c.compare(before, 0.0, 1.0, True, 0.3))
    assert c.streak == 0 and not c.map_suspect

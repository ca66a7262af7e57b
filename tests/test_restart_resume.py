"""Restart as resume (docs/restart.md) in lockstep: each pipeline stage replaced by a
new instance mid-HOLD in a mapped room flight (`Lockstep.restart`, the same
snapshot -> resume handshake the process runtime runs), against the simulator's
truth; and each stage's snapshot/resume pair on its own."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from dronehold import messages
from dronehold.config import Settings
from dronehold.messages import Event, PredictedState

REPO = Path(__file__).resolve().parent.parent
RESTARTED = ("tracker", "mapper", "ekf", "controller", "link")
BETWEEN_S = 3.0              # simulated seconds of HOLD between two restarts
TRUTH_BOUND_M = 0.10         # the per-kill bound on the true deviation
ANCHOR_JUMP_M = 0.02         # the estimate may not jump more than this at a resume


class _Tap:
    def __init__(self) -> None:
        self.predicted: PredictedState | None = None
        self.events: list[Event] = []

    def __call__(self, msg) -> None:
        if isinstance(msg, PredictedState):
            self.predicted = msg
        elif isinstance(msg, Event):
            self.events.append(msg)


def _run_until(rt, t: float, cond=None) -> bool:
    while rt.now < t - 1e-9:
        rt.run_until(min(t, rt.now + 0.02))
        if cond is not None and cond():
            return True
    return cond() if cond is not None else True


@pytest.fixture(scope="module")
def held_flight(tmp_path_factory):
    """A room flight with a map, in HOLD: (runtime, drone, tap, hold target, true position at HOLD)."""
    from dronehold.runtime.lockstep import Lockstep
    from dronehold.sim.core import SimDrone
    from dronehold.sim.scene import Scene

    settings = Settings().replace(runtime={"checkpoint_dir": str(tmp_path_factory.mktemp("checkpoint"))})
    scene = Scene.load(REPO / "etc" / "scenes" / "room.toml")
    scene.disturbances = []
    drone = SimDrone(scene, settings, 1, video=True)
    rt = Lockstep(settings, drone, None)
    tap = _Tap()
    rt.subscribe(tap)
    ctl = rt.stage("controller").core

    def tracking() -> bool:
        return tap.predicted is not None and tap.predicted.vision == "good"

    rt.run_until(0.5)
    rt.request("takeoff")
    assert _run_until(rt, rt.now + 10.0, lambda: ctl.flying)
    _run_until(rt, rt.now + 2.0)
    for attempt in range(3):                  # the seed's init: keyframe, ~10 cm sideways, keyframe
        p = tap.predicted
        rt.request("init_map")
        rt.request("goto", x=p.x + (0.1 if attempt % 2 == 0 else -0.1), y=p.y, z=p.z, yaw_deg=p.yaw_deg)
        if _run_until(rt, rt.now + 5.0, tracking):
            break
        rt.request("keyframe")
        if _run_until(rt, rt.now + 4.0, tracking):
            break
    assert tracking(), "the map never started tracking"
    _run_until(rt, rt.now + 2.0)
    assert rt.request("hold", on=True).ok
    _run_until(rt, rt.now + 3.0)
    target = list(ctl.mode.target().as_list())
    yield rt, drone, tap, target, list(rt.truth().position_m)
    rt.close()


@pytest.mark.slow
def test_every_pipeline_stage_resumes_mid_hold(held_flight):
    rt, drone, tap, target, p0 = held_flight
    map_id = rt.stage("ekf").map_id
    worst = 0.0
    for name in RESTARTED:
        before = tap.predicted
        n_events = len(tap.events)
        new = rt.restart(name)
        assert new is rt.stage(name)
        (said,) = [e for e in tap.events[n_events:] if e.kind == "resume"]
        assert said.name == "resumed", said.text
        _run_until(rt, rt.now + 0.05)
        after = tap.predicted
        # the estimate goes on where it was: no jump, no new map, no re-anchoring
        assert math.dist((before.x, before.y, before.z), (after.x, after.y, after.z)) <= ANCHOR_JUMP_M + 0.05 * 0.2
        assert _run_until(rt, rt.now + 1.0, lambda: tap.predicted.vision == "good"), f"{name}: vision not back"
        t_end = rt.now + BETWEEN_S
        while rt.now < t_end:
            _run_until(rt, rt.now + 0.1)
            worst = max(worst, math.dist(p0[:2], rt.truth().position_m[:2]))
        ctl = rt.stage("controller").core
        assert ctl.mode.name == "HOLD" and ctl.mode.target().as_list() == pytest.approx(target), name
        assert rt.stage("ekf").map_id == map_id, name
        bad = [e for e in tap.events[n_events:] if e.name in ("map_changed", "vision_reanchor", "self_anchor")]
        assert not bad, (name, [e.text for e in bad])
        print(f"{name}: {said.text}; worst true deviation so far {worst * 100:.1f} cm")
    assert worst <= TRUTH_BOUND_M


# ------------------------------------------------------------------ one stage at a time

def test_tracker_resumes_the_mappers_whole_map(held_flight):
    from dronehold.tracker.stage import TrackerStage

    rt = held_flight[0]
    mapper, old = rt.stage("mapper"), rt.stage("tracker")
    snap = messages.decode(messages.encode(messages.Snapshot(stage="tracker", source="mapper",
                                                             state=mapper.snapshot("tracker"))))
    new = TrackerStage(rt.settings)
    res = new.resume({"mapper": snap.state}, rt.now)
    assert not res.fresh
    assert new.replica.map_id == old.replica.map_id and new.replica.n_points == old.replica.n_points
    assert set(new.replica.keyframes) == set(old.replica.keyframes)
    assert new.replica.world_from_map.to_list() == pytest.approx(old.replica.world_from_map.to_list())
    assert TrackerStage(rt.settings).resume({}, rt.now).fresh       # no map from the mapper: today's start


def test_mapper_resumes_from_its_checkpoint(held_flight):
    from dronehold.mapper.stage import MapperStage

    rt = held_flight[0]
    old = rt.stage("mapper")
    rt.run_until(rt.now + 2.5)               # a checkpoint is due at most every 2 s
    assert old.checkpoint.writes >= 1
    new = MapperStage(rt.settings)
    res = new.resume({}, rt.now)
    assert not res.fresh
    assert new.maker.map_id == old.maker.map_id and new.version == old.version + 1     # the whole map is the next version
    assert set(new.maker.map.keyframes) == set(old.maker.map.keyframes)
    (whole,) = res.out
    assert whole.reset and whole.map_id == old.maker.map_id
    assert whole.world_from_map == pytest.approx(old.world_from_map.to_list())
    assert MapperStage(Settings()).resume({}, rt.now).fresh            # no checkpoint folder


def test_ekf_resumes_state_anchor_and_scale(held_flight):
    from dronehold.ekf.stage import EkfStage

    rt = held_flight[0]
    old = rt.stage("ekf")
    new = EkfStage(rt.settings)
    res = new.resume({"controller": rt.stage("controller").snapshot("ekf"), "mapper": rt.stage("mapper").snapshot("ekf")},
                     rt.now)
    assert not res.fresh
    assert new.map_id == old.map_id and new.scale == pytest.approx(rt.stage("controller").core.latest.scale)
    assert new._anchors[new.map_id].to_list() == pytest.approx(old._anchors[old.map_id].to_list())
    assert EkfStage(rt.settings).resume({}, rt.now).fresh


def test_controller_resumes_hold_point_and_gains(held_flight):
    from dronehold.controller.stage import ControllerStage

    rt, _, _, target, _ = held_flight
    api = rt.stage("api")
    new = ControllerStage(rt.settings)
    res = new.resume({"api": api.snapshot("controller")}, rt.now)
    assert not res.fresh and "HOLD" in res.text
    assert new.core.mode.name == "HOLD" and new.core.mode.target().as_list() == pytest.approx(target)
    assert ControllerStage(rt.settings).resume({}, rt.now).fresh


def test_link_takes_the_session_over_without_landing_or_reconfiguring(held_flight):
    from dronehold.link.core import LinkCore
    rt, drone = held_flight[0], held_flight[1]
    new = LinkCore(rt.settings)
    new.resume({}, rt.now)
    first = b"".join(new.datagrams_due(rt.now))
    assert b"AT*REF" not in first                  # nothing that could land it before navdata
    ev = []
    for out in drone.take_outgoing(rt.now + 0.1):
        if out.channel == "navdata":
            ev += new.on_navdata(out.data, out.t_deliver)
    sent = b"".join(new.datagrams_due(rt.now + 0.1))
    assert any(getattr(e, "name", "") == "session_taken_over" for e in ev)
    assert b"AT*REF" in sent and b"AT*CONFIG=" not in sent
    assert new.stats()["flying_level"]             # the take-off level, as before the restart
    assert new.ready                               # the configuration was kept

"""Restart as resume (docs/restart.md): each stage's snapshot -> resume pair on its
own (fast), and in lockstep each pipeline stage replaced by a new instance mid-HOLD
in a mapped room flight (`Lockstep.restart`, the handshake the process runtime
runs), against the simulator's truth. The process runtime's SIGKILLs are in
tests/test_daemon_resume.py."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from dronehold import messages
from dronehold.camera import Camera
from dronehold.config import Settings
from dronehold.frames import WorldFromMap
from dronehold.bench.synthetic_map import hover_pose
from dronehold.messages import Command, Event, Heartbeat, Navdata, PredictedState, Snapshot, State
from dronehold.protocol import navdata as nd

from lockstep_flight import calm_flight, run_until, take_off_and_map
from mapper_helpers import keyframe_message

REPO = Path(__file__).resolve().parent.parent
RESTARTED = ("tracker", "mapper", "ekf", "controller", "link")
BETWEEN_S = 2.0              # simulated seconds of HOLD between two restarts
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


@pytest.fixture(scope="module")
def held_flight(tmp_path_factory):
    """A room flight with a map, in HOLD: (runtime, drone, tap, hold target, true position at HOLD)."""
    settings = Settings().replace(runtime={"checkpoint_dir": str(tmp_path_factory.mktemp("checkpoint"))})
    rt, drone = calm_flight(settings, "room")
    tap = _Tap()
    rt.subscribe(tap)
    ctl = rt.stage("controller").core
    take_off_and_map(rt, lambda: tap.predicted)
    run_until(rt, rt.now + 2.0)
    assert rt.request("hold", on=True).ok
    run_until(rt, rt.now + 3.0)             # settled on the hold point: the deviations below are the restarts'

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
        run_until(rt, rt.now + 0.05)
        after = tap.predicted
        # the estimate goes on where it was: no jump, no new map, no re-anchoring
        # (50 ms of flight at the hold's few cm/s is well inside the bound)
        assert math.dist((before.x, before.y, before.z), (after.x, after.y, after.z)) <= ANCHOR_JUMP_M, name
        assert run_until(rt, rt.now + 1.0, lambda: tap.predicted.vision == "good"), f"{name}: vision not back"
        t_end = rt.now + BETWEEN_S
        while rt.now < t_end:
            run_until(rt, rt.now + 0.1)
            worst = max(worst, math.dist(p0[:2], rt.truth().position_m[:2]))
        ctl = rt.stage("controller").core
        assert ctl.mode.name == "HOLD" and ctl.mode.target().as_list() == pytest.approx(target), name
        assert rt.stage("ekf").map_id == map_id, name
        bad = [e for e in tap.events[n_events:] if e.name in ("map_changed", "vision_reanchor", "self_anchor")]
        assert not bad, (name, [e.text for e in bad])
        print(f"{name}: {said.text}; worst true deviation so far {worst * 100:.1f} cm")
    assert worst <= TRUTH_BOUND_M


# ------------------------------------------------------------------ one stage at a time

def _wire(state: dict | None) -> dict:
    """A snapshot as the restarted stage gets it: through the bus codec."""
    assert state is not None
    return messages.decode(messages.encode(Snapshot(stage="x", source="y", state=state))).state


@pytest.fixture(scope="module")
def mapped(room_renderer, tmp_path_factory):
    """A mapper with a two-view map anchored by an EKF State, checkpointed."""
    from dronehold.mapper.stage import MapperStage

    settings = Settings().replace(runtime={"checkpoint_dir": str(tmp_path_factory.mktemp("checkpoint"))})
    st = MapperStage(settings, Camera.from_settings(settings.camera))
    st.handle(State(t=1.0, x=0.0, y=0.0, z=1.0, yaw_deg=0.0, flying=True))
    st.handle(keyframe_message(room_renderer.render(hover_pose(0.0), noise_seed=1), 1.0, "init", n=30))
    st.handle(State(t=2.0, x=0.1, y=0.0, z=1.0, yaw_deg=0.0, flying=True))
    out = st.handle(keyframe_message(room_renderer.render(hover_pose(0.1), noise_seed=2), 2.0, "init", n=60))
    assert any(getattr(m, "reset", False) for m in out), "no map"
    st.tick(3.0)                                  # the first checkpoint
    return settings, st


def test_mapper_checkpoints_and_resumes_the_same_map(mapped):
    from dronehold.mapper.stage import MapperStage

    settings, old = mapped
    assert old.checkpoint.writes == 1
    st_again = old.tick(3.5)                      # unchanged map, and not due: no second write
    assert old.checkpoint.writes == 1 and st_again == []
    new = MapperStage(settings)
    res = new.resume({}, 10.0)
    assert not res.fresh and "checkpoint" in res.text
    assert new.maker.map_id == old.maker.map_id and new.version == old.version + 1   # the whole map is the next version
    assert set(new.maker.map.keyframes) == set(old.maker.map.keyframes)
    assert set(new.maker.map.points) == set(old.maker.map.points)
    assert new.maker.map.n_observations() == old.maker.map.n_observations()       # what BA needs
    (whole,) = res.out
    assert whole.reset and whole.map_id == old.maker.map_id
    assert whole.world_from_map == pytest.approx(old.world_from_map.to_list())
    assert MapperStage(Settings()).resume({}, 10.0).fresh       # no checkpoint folder: today's empty start


def test_a_dropped_map_leaves_no_checkpoint(mapped, tmp_path):
    from dronehold.mapper.checkpoint import MapCheckpoint

    _, old = mapped
    cp = MapCheckpoint(tmp_path / "mapper")
    cp.write(old.maker.map, old.world_from_map, old.version, 0.0)
    ts = Settings().tracker
    assert cp.load(old.camera, ts.levels, ts.fast_thresholds) is not None
    cp.clear()
    assert cp.load(old.camera, ts.levels, ts.fast_thresholds) is None


def test_tracker_resumes_the_mappers_whole_map(mapped):
    from dronehold.tracker.replica import MapReplica
    from dronehold.tracker.stage import TrackerStage

    settings, mapper = mapped
    new = TrackerStage(settings)
    res = new.resume({"mapper": _wire(mapper.snapshot("tracker"))}, 10.0)
    assert not res.fresh
    m = mapper.maker.map
    assert new.replica.map_id == m.map_id and new.replica.n_points == len(m.points)
    assert set(new.replica.keyframes) == set(m.keyframes)
    assert new.replica.world_from_map.to_list() == pytest.approx(mapper.world_from_map.to_list())
    assert mapper.version == new.replica.version                  # a copy, not a new version
    assert TrackerStage(settings).resume({"mapper": {}}, 10.0).fresh      # the mapper has no map
    assert isinstance(new.replica, MapReplica)


def test_ekf_resumes_from_the_last_state_and_the_anchor():
    from dronehold.controller.stage import ControllerStage
    from dronehold.ekf.stage import EkfStage

    settings = Settings()
    ctl = ControllerStage(settings)
    P = np.diag([0.02 ** 2] * 3 + [0.1 ** 2] * 3 + [1.0] * 4)
    last = State(t=50.0, x=1.25, y=-0.5, z=1.1, yaw_deg=30.0, covariance=P.ravel().tolist(), scale=1.2,
                 scale_confidence=0.8, vision="good", flying=True)
    ctl.handle(last)
    anchor = WorldFromMap(1.0, np.eye(3), np.array([0.3, 0.0, 1.0]))
    new = EkfStage(settings)
    res = new.resume({"controller": _wire(ctl.snapshot("ekf")),
                      "mapper": _wire({"map_id": 4, "world_from_map": anchor.to_list()})}, 51.0)
    assert not res.fresh and "map 4" in res.text
    nav = Navdata(t=51.0, t_arrival=51.0, ctrl_state=4 << 16, state=1, altitude_m=1.1, yaw_deg=-12.0)
    (state, _) = [m for m in new.handle(nav) if isinstance(m, State)]
    assert (state.x, state.y, state.z, state.yaw_deg) == pytest.approx((1.25, -0.5, 1.1, 30.0), abs=1e-6)
    assert state.scale == pytest.approx(1.2)
    assert new.map_id == 4 and new._anchors[4].to_list() == pytest.approx(anchor.to_list())
    fresh = EkfStage(settings)
    assert fresh.resume({}, 51.0).fresh
    (state, _) = [m for m in fresh.handle(nav) if isinstance(m, State)]
    assert (state.x, state.y, state.yaw_deg) == pytest.approx((0.0, 0.0, -12.0))      # today's start: the origin


def test_controller_resumes_hold_point_and_gains_from_the_api():
    from dronehold.api.stage import ApiStage
    from dronehold.controller.stage import ControllerStage

    settings = Settings()
    api = ApiStage(settings)
    assert api.snapshot("controller") == {}
    gains = {"xy": [1.0, 0.1, 0.5], "z": [0.6, 0.0, 0.1], "yaw": [0.05, 0.0, 0.0]}
    api.handle(Heartbeat(t=9.0, stage="controller", info={"mode": "HOLD", "gains": gains}))
    api.handle(Command(t=10.0, kind="hover", mode="HOLD", cause="vision_lost", target=[0.4, -0.2, 1.0, 15.0]))
    new = ControllerStage(settings)
    res = new.resume({"api": _wire(api.snapshot("controller"))}, 11.0)
    assert not res.fresh and "HOLD" in res.text
    assert new.core.mode.name == "HOLD" and new.core.mode.target().as_list() == [0.4, -0.2, 1.0, 15.0]
    assert new.core.position.gains() == gains
    api.handle(Command(t=12.0, kind="move", mode="GOTO", target=[1.0, 1.0, 1.0, 0.0]))
    goto = ControllerStage(settings)
    goto.resume({"api": api.snapshot("controller")}, 12.0)
    assert goto.core.mode.name == "GOTO" and goto.core.mode.target().as_list() == [1.0, 1.0, 1.0, 0.0]
    assert ControllerStage(settings).resume({}, 12.0).fresh       # no snapshot: MANUAL, as today


def _navdata(seq: int, flying: bool, bootstrap: bool = False) -> bytes:
    S = nd.StateBits
    state = (S.FLYING if flying else 0) | S.NAVDATA_DEMO
    if bootstrap:
        return nd.bootstrap_packet(state, seq)
    return nd.build_packet(state, seq, 1, [(nd.Tag.DEMO, nd.demo_option(4 << 16, 80, 0, 0, 0, 900, 0, 0, 0))])


def test_link_takes_a_flying_session_over_without_landing_or_reconfiguring():
    from dronehold.link.core import LinkCore

    settings = Settings()
    new = LinkCore(settings)
    new.resume({}, 0.0)
    before = b"".join(new.datagrams_due(0.0))
    assert b"AT*REF" not in before                # nothing that could land it before the drone spoke
    out = new.on_navdata(_navdata(5000, flying=True), 0.01)
    assert any(getattr(m, "name", "") == "session_taken_over" for m in out)
    sent = b"".join(new.datagrams_due(0.04))
    assert b"AT*REF" in sent and b"AT*CONFIG=" not in sent
    assert new.stats()["flying_level"] and new.ready            # take-off level kept, configuration kept
    assert b"AT*CTRL=" in sent                     # ... and checked by the drone's dump

    first = LinkCore(settings)                     # a first start configures the drone, as today
    first.on_navdata(_navdata(1, flying=False), 0.01)
    assert b"AT*CONFIG=" in b"".join(first.datagrams_due(0.04)) and not first.stats()["flying_level"]
    boot = LinkCore(settings)                      # a drone back in bootstrap after a restart is configured
    boot.resume({}, 0.0)
    boot.on_navdata(_navdata(7, flying=False, bootstrap=True), 0.01)
    assert b"AT*CONFIG=" in b"".join(boot.datagrams_due(0.04) + boot.datagrams_due(0.1))


def test_recorder_goes_on_in_the_numbered_next_part(tmp_path):
    from dronehold.api.stage import ApiStage
    from dronehold.recorder.mcapfile import read_messages
    from dronehold.recorder.stage import RecorderStage, next_part

    assert next_part(tmp_path / "flight-1.mcap").name == "flight-1.part2.mcap"
    assert next_part(tmp_path / "flight-1.part2.mcap").name == "flight-1.part3.mcap"
    settings = Settings().replace(recorder={"directory": str(tmp_path)})
    api = ApiStage(settings)
    first = RecorderStage(settings, tmp_path / "flight-1.mcap")
    first.handle(Event(t=1.0, source="test", kind="info", name="before"))
    api.handle(Heartbeat(t=1.0, stage="recorder", pid=10, info=first.info()))
    first.close()
    new = RecorderStage(settings, tmp_path / "flight-2.mcap")
    api.handle(Heartbeat(t=3.9, stage="recorder", pid=11, info=new.info()))    # while it waits: no file named
    res = new.resume({"api": _wire(api.snapshot("recorder"))}, 4.0)
    assert not res.fresh and "flight-1.part2.mcap" in res.text
    new.handle(Event(t=4.1, source="test", kind="info", name="after"))
    new.close()
    assert not (tmp_path / "flight-2.mcap").exists()
    names = [m.name for m in read_messages(tmp_path / "flight-1.part2.mcap") if m.TYPE == "event"]
    assert names == ["recording_gap", "after"]
    assert RecorderStage(settings, tmp_path / "flight-3.mcap").resume({}, 5.0).fresh

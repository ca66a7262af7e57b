"""Disturbances sent to a running simulator (`dronehold.sim.disturb`): a push
moves the drone, a window (occlusion, dropouts) starts now and ends on time,
bad messages are counted and never raised, only loopback endpoints bind."""

import threading
import time

import pytest

from dronehold.bench.pilot import Pilot
from dronehold.config import Settings
from dronehold.errors import ConfigError
from dronehold.sim import disturb
from dronehold.sim.core import SimDrone
from dronehold.sim.scene import Scene
from dronehold.sim.server import SimServer

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)


def _drone(video=False):
    s = Scene(light=0.6)
    s.add_room((6.0, 6.0, 3.0), floor="wood", walls="posters")
    return SimDrone(s, Settings(), seed=1, video=video)


def test_push_moves_the_drone_towards_its_direction():
    d = _drone()
    pilot = Pilot(d)
    pilot.configure(navdata_demo=True)
    pilot.takeoff()
    pilot.fly(5.0)
    x0 = d.truth().position_m.copy()
    assert d.truth().flying
    assert "push" in disturb.apply_disturbance(d, {"kind": "push", "distance_m": 0.3, "direction_deg": 90})
    pilot.fly(1.5)                      # hover commands: the firmware brakes, after the push has moved it
    moved = d.truth().position_m - x0
    assert moved[0] > 0.05 and abs(moved[1]) < 0.5 * moved[0]       # to the right (+x), not forward


def test_windows_start_now_and_end():
    d = _drone()
    d.advance(1.0)
    disturb.apply_disturbance(d, {"kind": "occlusion", "seconds": 0.5})
    d.advance(1.2)
    assert d.truth().occluded
    d.advance(1.6)
    assert not d.truth().occluded
    disturb.apply_disturbance(d, {"kind": "wind", "mean_m_s": [0.4, 0.0], "gust_sigma_m_s": 0.1})
    assert d.wind.mean_m_s == (0.4, 0.0)


@pytest.mark.parametrize("bad", [[], {"kind": "lift"}, {"kind": "push"}, {"kind": "push", "distance_m": "far"},
                                 {"kind": "occlusion", "seconds": 1e6}, {"kind": "wind", "mean_m_s": [1]},
                                 {"kind": "push", "distance_m": True}])
def test_bad_disturbances_raise_value_error(bad):
    with pytest.raises(ValueError):
        disturb.apply_disturbance(_drone(), bad)


def test_server_applies_what_arrives_and_counts_garbage(tmp_path):
    ep = f"ipc://{tmp_path}/disturb.sock"
    drone = _drone()
    srv = SimServer(drone, at_port=0, navdata_port=0, video_port=0, control_port=0, disturb_endpoint=ep)
    th = threading.Thread(target=srv.serve, daemon=True)
    th.start()
    try:
        import zmq
        ctx = zmq.Context()
        push = ctx.socket(zmq.PUSH)
        push.connect(ep)
        push.send(b"not json")
        push.send(b'{"kind": "teleport"}')
        push.close(1000)
        ctx.term()
        disturb.send(ep, {"kind": "navdata_dropout", "seconds": 5.0})
        deadline = time.monotonic() + 10
        while srv._disturb.applied < 1 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert srv._disturb.applied == 1 and srv._disturb.rejected == 2
        # the drone opens the window at its next step (the server may not have stepped yet)
        while not drone._in_window("navdata_dropout", drone.time) and time.monotonic() < deadline:
            time.sleep(0.02)
        assert drone._in_window("navdata_dropout", drone.time + 0.1)
    finally:
        srv.stop()
        th.join(5)
        srv.close()


def test_only_loopback_endpoints():
    with pytest.raises(ConfigError):
        disturb.DisturbInbox("tcp://0.0.0.0:5601")

"""Lockstep with the real simulator, LinkCore, EKF, controller and API stages
(navdata only, no video: fast): determinism and the take-off / HOLD loop."""

from __future__ import annotations

import math

from dronehold.api.stage import ApiStage
from dronehold.config import SCENES_DIR, Settings
from dronehold.controller.stage import ControllerStage
from dronehold.ekf.stage import EkfStage
from dronehold.messages import Command
from dronehold.runtime.lockstep import Lockstep
from dronehold.sim.core import SimDrone


def navdata_only_flight(seed: int, hold_s: float = 3.0):
    s = Settings().replace(failsafe={"vision_coast_s": 30.0})
    drone = SimDrone.from_scene_file(SCENES_DIR / "room.toml", s, seed=seed, video=False)
    rt = Lockstep(s, drone, [EkfStage, ControllerStage, ApiStage])
    commands = []
    rt.subscribe(lambda m: commands.append((round(m.t, 6), m.kind, m.mode, m.roll, m.pitch, m.gaz, m.yaw, m.cause))
                 if isinstance(m, Command) else None)
    rt.run_until(0.5)
    assert rt.request("takeoff").ok
    ctl = rt.stage("controller").core
    while not ctl.flying and rt.now < 8.0:
        rt.run_until(rt.now + 0.1)
    t_flying = rt.now
    rt.run_until(rt.now + 1.0)
    assert rt.request("hold", on=True).ok
    rt.run_until(rt.now + hold_s)
    return commands, t_flying, rt, drone


def test_same_seed_same_command_stream_other_seed_differs():
    a, t_a, _, _ = navdata_only_flight(5)
    b, t_b, _, _ = navdata_only_flight(5)
    c, _, _, _ = navdata_only_flight(6)
    assert len(a) > 200
    assert a == b and t_a == t_b
    assert a != c


def test_takeoff_then_hold_in_lockstep():
    commands, t_flying, rt, drone = navdata_only_flight(3, hold_s=2.0)
    assert t_flying < 6.0
    kinds = {k for _, k, *_ in commands}
    assert {"takeoff", "hover", "move"} <= kinds
    assert commands[-1][2] == "HOLD" and commands[-1][1] == "move"
    truth = drone.truth()
    assert truth.flying and truth.position_m[2] > 0.4
    # navdata-only hold over 2 s: dead reckoning keeps the drone near the point
    assert math.hypot(truth.velocity_m_s[0], truth.velocity_m_s[1]) < 0.3
    stats = rt.compute_stats()
    assert stats["ekf"]["calls"] > 0 and stats["controller"]["msgs_out"] > 0
    # the simulator's TCP 5559 dump reached the link and confirms the handshake's values
    assert rt.link.stats()["config_readback"] == "verified" and rt.control_bytes > 0


def test_emergency_goes_out_at_once_and_cuts_the_motors():
    _, _, rt, drone = navdata_only_flight(4, hold_s=0.5)
    t_req = rt.now
    at_times = []
    original = drone.receive_at

    def spy(datagram, t):
        at_times.append((t, datagram))
        original(datagram, t)

    drone.receive_at = spy
    assert rt.request("emergency").ok
    # the emergency REF left in the same instant, not at the next 30 ms send period
    assert at_times and at_times[0][0] == t_req and b"REF" in at_times[0][1]
    assert rt.stage("controller").core.mode.name == "EMERGENCY"
    rt.run_until(rt.now + 1.0)
    truth = drone.truth()
    assert not truth.flying

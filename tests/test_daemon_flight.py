"""End-to-end flights of the process runtime: `dronehold sim` on ephemeral
ports and `dronehold daemon` pointed at it (DemoStack), driven through the
client like an operator; ground truth from the simulator's truth PUB.

- take off, HOLD, land, checked against ground truth;
- SIGKILL the tracker mid-HOLD: the drone stays near the hold point while
  the supervisor restarts it, and HOLD resumes with the new tracker;
- the same short HOLD in the lockstep runtime (SimDrone, same scene and
  seed) and in the process runtime agree within a tolerant bound;
- SIGSTOP the simulator (navdata stops): a link_lost failsafe Event.

No map is initialised in these flights (that takes longer than a test should
on two cores): HOLD steers on the EKF's navdata dead reckoning, and the
tracker being down changes no command — the test shows the supervisor
restarting it under a flying drone and HOLD carrying on.
"""

from __future__ import annotations

import math
import os
import signal
import time

import pytest

from dronehold import config
from dronehold.client import Client
from dronehold.messages import Event, Telemetry
from dronehold.app.demo import FLYING, DemoStack, Truth, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.realtime]


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    rt = tmp_path_factory.mktemp("flight")
    stack = DemoStack(config.Settings(), seed=5, ephemeral_ports=True, runtime_dir=str(rt),
                      extra_sets=["recorder.enabled=false", "runtime.restart_backoff_s=0.3",
                                  # no map in these short flights: HOLD on the EKF's navdata dead reckoning,
                                  # as the lockstep comparison does
                                  "failsafe.vision_coast_s=30.0"],
                      sim_args=["--fps", "15"],     # half the rendering: keeps real time on a busy 2-core box
                      stages=["link", "ekf", "controller", "tracker", "api"])   # no map is built: no mapper
    try:
        stack.start()
        client = Client(settings=stack.settings, name="flight-test")
        truth = Truth(stack.truth_endpoint)
        stack.wait_ready(client, 90.0)
    except BaseException:
        stack.stop()
        raise
    yield stack, client, truth
    client.close()
    truth.close()
    stack.stop()


def _truth_xyz(truth: Truth, wait_s: float = 10.0) -> list[float]:
    deadline = time.monotonic() + wait_s
    while time.monotonic() < deadline:
        t = truth.poll()
        if t and "x" in t:
            return [t["x"], t["y"], t["z"]]
        time.sleep(0.05)
    raise AssertionError("no ground truth from the simulator")


def _hold_for(client: Client, truth: Truth, p0: list[float], seconds: float) -> tuple[float, set]:
    """Largest horizontal true distance from p0 over `seconds`, and the modes seen."""
    worst, modes = 0.0, set()
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        msg = client.next_telemetry(0.2)
        if isinstance(msg, Telemetry):
            modes.add(msg.mode)
        x, y, _ = _truth_xyz(truth)
        worst = max(worst, math.dist(p0[:2], (x, y)))
    return worst, modes


def test_takeoff_hold_tracker_restart_land(flight):
    stack, client, truth = flight
    z_ground = _truth_xyz(truth)[2]                          # body centre on the floor
    client.call("takeoff", timeout_s=2.0)
    assert wait_for(client, lambda t: t.flight_state in FLYING, 30.0) is not None, "no take-off"
    deadline = time.monotonic() + 15.0                       # really airborne (the climb takes a few seconds)
    while time.monotonic() < deadline and _truth_xyz(truth)[2] < z_ground + 0.4:
        time.sleep(0.2)
    assert _truth_xyz(truth)[2] > z_ground + 0.4
    client.call("init_map", timeout_s=2.0)
    time.sleep(1.0)
    client.call("hold", timeout_s=2.0, on=True)
    tel = wait_for(client, lambda t: t.mode == "HOLD" and len(t.hold_point) >= 3, 5.0)
    assert tel is not None, "the controller did not enter HOLD"
    p0 = _truth_xyz(truth)
    drift, modes = _hold_for(client, truth, p0, 4.0)
    assert drift < 1.0 and modes == {"HOLD"}

    status = client.call("status", timeout_s=2.0)
    tracker = status["stages"]["tracker"]
    os.kill(tracker["pid"], signal.SIGKILL)
    deadline = time.monotonic() + 30.0
    restarted = None
    worst = 0.0
    while time.monotonic() < deadline and restarted is None:
        d, _ = _hold_for(client, truth, p0, 0.5)
        worst = max(worst, d)
        st = client.call("status", timeout_s=2.0)["stages"]["tracker"]
        if st.get("restarts", 0) >= tracker.get("restarts", 0) + 1 and st.get("alive") and st["pid"] != tracker["pid"]:
            restarted = st
    assert restarted is not None, "the supervisor did not restart the tracker"
    assert worst < 1.5 and _truth_xyz(truth)[2] > z_ground + 0.3       # hovered near the point meanwhile, still in the air
    # HOLD resumes: still in HOLD, and the new tracker processes frames
    # (frames need the sim's video, which a starved sim drops first: count all inputs)
    msgs0 = restarted["msgs_in"]
    deadline = time.monotonic() + 15.0
    msgs, modes, drift = msgs0, set(), 0.0
    while time.monotonic() < deadline and msgs <= msgs0:
        d, m = _hold_for(client, truth, p0, 1.0)
        drift, modes = max(drift, d), modes | m
        st = client.call("status", timeout_s=2.0)
        msgs = st["stages"]["tracker"]["msgs_in"]
    assert msgs > msgs0, "the restarted tracker receives nothing from the bus"
    assert st["mode"] == "HOLD" and modes == {"HOLD"} and drift < 1.5

    client.call("land", timeout_s=2.0)
    seen: list = []
    landed = wait_for(client, lambda t: seen.append((t.mode, t.flight_state, round(t.state.get("z", -1), 2))) or
                      t.flight_state == "landed", 30.0, on_event=lambda e: seen.append((e.source, e.name, e.text)))
    assert landed is not None, "\n".join(map(str, seen[-60:]))
    assert _truth_xyz(truth)[2] < z_ground + 0.1


def _lockstep_hold(seed: int, hold_s: float) -> tuple[float, float]:
    """(true horizontal displacement over the HOLD, true height above the start at its end) in lockstep."""
    from dronehold.api.stage import ApiStage
    from dronehold.config import SCENES_DIR
    from dronehold.controller.stage import ControllerStage
    from dronehold.ekf.stage import EkfStage
    from dronehold.runtime.lockstep import Lockstep
    from dronehold.sim.core import SimDrone
    s = config.Settings().replace(failsafe={"vision_coast_s": 30.0})
    drone = SimDrone.from_scene_file(SCENES_DIR / "room.toml", s, seed=seed, video=False)
    rt = Lockstep(s, drone, [EkfStage, ControllerStage, ApiStage])
    rt.run_until(0.5)
    z_ground = float(drone.truth().position_m[2])
    assert rt.request("takeoff").ok
    while not drone.truth().flying and rt.now < 10.0:
        rt.run_until(rt.now + 0.1)
    rt.run_until(rt.now + 3.0)
    assert rt.request("hold", on=True).ok
    p0 = drone.truth().position_m.copy()
    rt.run_until(rt.now + hold_s)
    p1 = drone.truth().position_m
    return math.dist(p0[:2], p1[:2]), float(p1[2]) - z_ground


def test_lockstep_and_process_runtimes_agree_on_a_hold(flight):
    stack, client, truth = flight
    hold_s = 4.0
    ls_drift, ls_z = _lockstep_hold(5, hold_s)
    assert wait_for(client, lambda t: t.flight_state == "landed", 20.0) is not None, "not on the ground to start"
    z_ground = _truth_xyz(truth)[2]
    client.call("takeoff", timeout_s=2.0)
    assert wait_for(client, lambda t: t.flight_state in FLYING, 30.0) is not None
    time.sleep(3.0)
    client.call("hold", timeout_s=2.0, on=True)
    assert wait_for(client, lambda t: t.mode == "HOLD", 5.0) is not None
    p0 = _truth_xyz(truth)
    time.sleep(hold_s)
    p1 = _truth_xyz(truth)
    pr_drift, pr_z = math.dist(p0[:2], p1[:2]), p1[2] - z_ground
    print(f"hold {hold_s:.0f} s: lockstep drift {ls_drift:.3f} m alt {ls_z:.2f} m; "
          f"process drift {pr_drift:.3f} m alt {pr_z:.2f} m")
    assert ls_drift < 0.5 and pr_drift < 0.5               # both hold
    assert abs(ls_z - pr_z) < 0.3                          # at the same height
    client.call("land", timeout_s=2.0)
    wait_for(client, lambda t: t.flight_state == "landed", 20.0)


def test_navdata_stop_raises_link_lost(flight):
    stack, client, truth = flight
    os.kill(stack.sim.pid, signal.SIGSTOP)
    try:
        ev = None
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline and ev is None:
            msg = client.next_telemetry(0.2)
            if isinstance(msg, Event) and msg.kind == "failsafe" and msg.name == "link_lost" and msg.active:
                ev = msg
        assert ev is not None, "no link_lost failsafe after navdata stopped"
        assert not client.call("status", timeout_s=2.0)["link_ok"]
    finally:
        os.kill(stack.sim.pid, signal.SIGCONT)

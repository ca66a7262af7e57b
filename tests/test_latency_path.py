"""Latency from packet arrival to command sent: the controller commands on the
first state that holds a new visual pose, the link sends that command at once,
and the link's meter measures both hand-off and wire times.

Unit level (controller, link core, meter) plus a lockstep flight on the real
simulator (navdata only: fast) where a stand-in tracker emits visual poses at
30 Hz; lockstep latencies are the scheduled waits alone (every computation is
instantaneous there), so they show directly whether any wait is left."""

from __future__ import annotations

import numpy as np
import pytest

from dronehold.config import SCENES_DIR, Settings
from dronehold.controller.stage import ControllerStage
from dronehold.ekf.stage import EkfStage
from dronehold.api.stage import ApiStage
from dronehold.link.core import LinkCore
from dronehold.link.latency import LatencyMeter
from dronehold.messages import Command, Navdata, PredictedState, VisualPose
from dronehold.runtime.lockstep import Lockstep
from dronehold.sim.core import SimDrone

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)

HORIZON_S = 0.1


def _pred(nav_t: float) -> PredictedState:
    return PredictedState(t=nav_t + HORIZON_S, horizon_s=HORIZON_S, vision="good", flying=True)


def _nav(t: float) -> Navdata:
    return Navdata(t=t, t_arrival=t + 0.03, ctrl_state=4 << 16, battery_pct=80)


def _commands(out) -> list[Command]:
    return [m for m in out if isinstance(m, Command)]


def _controller(**control) -> ControllerStage:
    s = Settings().replace(control=control) if control else Settings()
    stage = ControllerStage(s)
    stage.handle(_nav(1.000))
    assert _commands(stage.handle(_pred(1.000)))      # the first state: a command (none before it)
    return stage


# ------------------------------------------------------------------ controller

def test_first_state_after_a_pose_commands_at_once_and_marks_it_send_now():
    c = _controller()
    c.handle(VisualPose(t=0.9, t_arrival=1.002, quality="good"))
    # a state from the navdata already seen when the pose came: it cannot hold the pose
    assert _commands(c.handle(_pred(1.000))) == []
    c.handle(_nav(1.005))
    cmds = _commands(c.handle(_pred(1.005)))
    # 5 ms after the previous command (the schedule wants 20): made at once, for the wire at once
    assert len(cmds) == 1 and cmds[0].send_now and cmds[0].frame_t_arrival == 1.002
    # one command per pose: the next state waits for the schedule again
    c.handle(_nav(1.010))
    assert _commands(c.handle(_pred(1.010))) == []
    c.handle(_nav(1.026))
    later = _commands(c.handle(_pred(1.026)))
    assert len(later) == 1 and not later[0].send_now and later[0].frame_t_arrival == 1.002


def test_lost_poses_and_the_switch_off_give_no_early_command():
    c = _controller()
    c.handle(VisualPose(t=0.9, t_arrival=1.002, quality="lost"))
    c.handle(_nav(1.005))
    assert _commands(c.handle(_pred(1.005))) == []
    off = _controller(command_on_vision=False)
    off.handle(VisualPose(t=0.9, t_arrival=1.002, quality="good"))
    off.handle(_nav(1.005))
    assert _commands(off.handle(_pred(1.005))) == []
    off.handle(_nav(1.021))
    cmds = _commands(off.handle(_pred(1.021)))
    # scheduled, and its frame is the pose the state now holds
    assert len(cmds) == 1 and not cmds[0].send_now and cmds[0].frame_t_arrival == 1.002


def test_a_command_before_the_pose_reaches_the_state_does_not_claim_its_frame():
    c = _controller()
    c.handle(_nav(1.015))
    c.handle(VisualPose(t=0.9, t_arrival=1.016, quality="good"))
    # a tick makes a scheduled command from a state without the pose
    cmds = _commands(c.tick(1.06))
    assert len(cmds) == 1 and cmds[0].frame_t_arrival == 0.0


# ------------------------------------------------------------------- link core

def test_link_sends_a_send_now_command_at_once_and_meters_it_on_the_wire():
    core = LinkCore(Settings())
    cmd = Command(t=2.000, kind="move", pitch=-0.1, state_t=1.97, frame_t_arrival=1.990, send_now=True)
    core.on_message(cmd, now=2.001)
    assert core.urgent and core.urgent_gap_s == pytest.approx(0.005)
    datagrams = core.datagrams_due(2.001)
    assert any(b"PCMD" in d for d in datagrams) and not core.urgent
    s = core.latency.summary()
    assert s["frame_to_command_p50"] == pytest.approx(11.0) and s["frame_to_at_p50"] == pytest.approx(11.0)
    # the same frame again (a later command on the same pose) is not the frame's latency
    core.on_message(cmd.replace(t=2.02, send_now=False), now=2.021)
    assert not core.urgent
    core.datagrams_due(2.031)
    assert core.latency.summary()["frame_to_at_p50"] == pytest.approx(11.0)
    assert len(core.latency.samples_ms["frame_to_at"]) == 1


def test_link_early_send_off_and_superseded_commands():
    core = LinkCore(Settings().replace(link={"send_early": False}))
    core.on_message(Command(t=1.0, kind="move", frame_t_arrival=0.99, send_now=True), now=1.0)
    assert not core.urgent
    core.on_message(Command(t=1.01, kind="move", frame_t_arrival=1.0), now=1.01)
    core.datagrams_due(1.02)
    st = core.stats()
    assert st["commands_superseded"] == 1
    # only the command that went out has a wire figure: 1.02 - 1.0 s
    assert st["latency_ms"]["frame_to_at_p50"] == pytest.approx(20.0)
    assert list(core.latency.samples_ms["frame_to_command"]) == pytest.approx([10.0, 10.0])


def test_an_emergency_keeps_no_gap_after_a_send_now_command():
    core = LinkCore(Settings())
    core.on_message(Command(t=1.0, kind="move", send_now=True), now=1.0)
    assert core.urgent_gap_s > 0
    core.on_message(Command(t=1.001, kind="emergency"), now=1.001)
    assert core.urgent and core.urgent_gap_s == 0.0


def test_meter_navdata_to_at_uses_the_navdata_behind_the_state():
    m = LatencyMeter()
    for i in range(20):
        m.navdata(Navdata(t=1.0 + 0.005 * i, t_arrival=1.03 + 0.005 * i))
    m.sent(Command(t=1.07, state_t=1.052, frame_t_arrival=1.06), 1.09)
    s = m.summary()
    # newest navdata captured at or before 1.052 is 1.050, arrived 1.080
    assert s["navdata_to_at_p50"] == pytest.approx(10.0) and s["frame_to_at_p50"] == pytest.approx(30.0)
    assert set(s) == {"navdata_to_at_p50", "navdata_to_at_p99", "frame_to_at_p50", "frame_to_at_p99"}


# --------------------------------------------------------------------- lockstep

class PoseEveryFrame:
    """Stands in for the tracker: a 'good' visual pose at 30 Hz that arrived now.
    It carries no pose matrix, so the EKF does not fuse it and the flight stays
    the navdata-only one; the controller's pacing and the link's send are what
    is measured."""
    name = "tracker"
    inputs = ()
    tick_hz = 30.0

    def __init__(self, settings: Settings) -> None:
        self.n = 0

    def handle(self, msg):
        return []

    def tick(self, now: float):
        self.n += 1
        return [VisualPose(t=now - 0.125, t_arrival=now, frame_number=self.n, quality="good")]

    def info(self) -> dict:
        return {}

    def close(self) -> None:
        pass


def _flight(settings: Settings, seed: int = 3, hold_s: float = 3.0):
    drone = SimDrone.from_scene_file(SCENES_DIR / "room.toml", settings, seed=seed, video=False)
    rt = Lockstep(settings, drone, [PoseEveryFrame, EkfStage, ControllerStage, ApiStage])
    at_t: list[float] = []
    nav_arrival: list[float] = []
    cmds: list[tuple] = []
    rt.subscribe(lambda m: at_t.append(m.t) if getattr(m, "channel", "") == "at" else None)
    rt.subscribe(lambda m: nav_arrival.append(m.t_arrival) if isinstance(m, Navdata) else None)
    rt.subscribe(lambda m: cmds.append((round(m.t, 6), m.kind, m.roll, m.pitch, m.send_now))
                 if isinstance(m, Command) else None)
    rt.run_until(0.5)
    assert rt.request("takeoff").ok
    while not rt.stage("controller").core.flying and rt.now < 8.0:
        rt.run_until(rt.now + 0.1)
    rt.run_until(rt.now + 1.0)
    assert rt.request("hold", on=True).ok
    rt.link.latency = LatencyMeter()                # measure the HOLD only
    t0 = rt.now
    rt.run_until(rt.now + hold_s)
    gaps = np.diff([t for t in at_t if t >= t0])
    nav_gap_s = float(np.diff([t for t in nav_arrival if t >= t0 - 0.1]).max())
    return rt.link.latency, gaps, cmds, nav_gap_s


@pytest.fixture(scope="module")
def paced():
    s = Settings().replace(failsafe={"vision_coast_s": 30.0})
    return _flight(s)


def test_lockstep_frame_to_at_has_no_scheduled_wait_left(paced):
    meter, gaps, _, nav_gap_s = paced
    frame = np.asarray(meter.samples_ms["frame_to_at"])
    assert len(frame) > 80                              # ~30 poses a second for 3 s
    # all that is left is the wait for the EKF's next navdata (200 Hz, but the
    # simulated WiFi delivers it in bursts: gaps up to ~20 ms): never longer than
    # the longest navdata gap, usually a few ms
    assert frame.max() <= 1000.0 * nav_gap_s + 1e-6, (frame.max(), nav_gap_s)
    assert np.percentile(frame, 50) <= 5.0, np.percentile(frame, [50, 99])
    # the 30 ms cadence still feeds the drone's watchdog; early sends add at most one per
    # command (every 20 ms and one per pose)
    assert gaps.max() <= 0.0301 and len(gaps) <= 3.0 * (1 / 0.03 + 1 / 0.02 + 30) + 2


def test_lockstep_scheduled_only_commands_wait_for_their_slots(paced):
    s = Settings().replace(failsafe={"vision_coast_s": 30.0}, control={"command_on_vision": False},
                           link={"send_early": False})
    meter, gaps, _, _ = _flight(s)
    before = np.asarray(meter.samples_ms["frame_to_at"])
    after = np.asarray(paced[0].samples_ms["frame_to_at"])
    # controller period (20 ms) + link slot (30 ms) waits: a wide spread, far above the paced path
    assert np.percentile(before, 50) > 3 * np.percentile(after, 50) + 5.0
    assert np.percentile(before, 99) > 25.0


def test_lockstep_paced_flight_is_deterministic(paced):
    s = Settings().replace(failsafe={"vision_coast_s": 30.0})
    _, _, again, _ = _flight(s)
    assert again == paced[2] and any(c[4] for c in again)


# ------------------------------------------------------------------ link IO

def test_link_io_sends_a_send_now_command_and_wakes_its_poller():
    import select
    import socket
    import time

    from dronehold.link.io import LinkIO

    at = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)       # stands in for the drone's AT port
    at.bind(("127.0.0.1", 0))
    at.settimeout(5.0)
    spare = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2)]
    for sock in spare:
        sock.bind(("127.0.0.1", 0))
    video = socket.socket()
    video.bind(("127.0.0.1", 0))                                  # bound, not listening: refused
    s = Settings().replace(drone={"host": "127.0.0.1", "at_port": at.getsockname()[1],
                                  "navdata_port": spare[0].getsockname()[1], "video_port": video.getsockname()[1],
                                  "control_port": spare[1].getsockname()[1]}, link={"reconnect_s": 0.2})
    io = LinkIO(s)
    assert io.wake_fd() == -1
    io.start()
    try:
        fd = io.wake_fd()
        assert fd >= 0
        readable, _, _ = select.select([fd], [], [], 5.0)
        assert readable and io.poll(0.0)                          # the pipe said so, and there were messages
        t0 = time.monotonic()
        io.submit(Command(t=t0, kind="move", roll=0.25, frame_t_arrival=t0 - 0.01, send_now=True))
        deadline = t0 + 5.0
        seen = False
        while not seen and time.monotonic() < deadline:
            data = at.recv(2048)
            seen = b",1,1048576000,0,0,0" in data                 # flag 1, roll 0.25 as IEEE-754 int
        assert seen
        lat = io.stats()["latency_ms"]
        assert lat["frame_to_at_p50"] >= 10.0 and lat["frame_to_command_p50"] >= 10.0
    finally:
        io.stop()
        for sock in (at, video, *spare):
            sock.close()
    assert io.wake_fd() == -1

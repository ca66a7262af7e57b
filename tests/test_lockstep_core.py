"""Lockstep runtime with a stand-in drone and link (no simulator needed):
routing by exact type, ticks, heartbeats, requests, determinism, and a closed
HOLD loop through the real ControllerStage."""

from __future__ import annotations

import random
from dataclasses import dataclass

import pytest

from dronehold import messages as m
from dronehold.config import Settings
from dronehold.controller.stage import ControllerStage
from dronehold.errors import DroneholdError
from dronehold.runtime.lockstep import Lockstep
from dronehold.stage import LinkStage, Stage


@dataclass(frozen=True)
class Outgoing:
    channel: str
    t_deliver: float
    data: bytes


class PointDrone:
    """A point mass whose velocity follows the commanded tilt (first order), with
    command and navdata delays; its 'navdata' datagram is an encoded State."""

    def __init__(self, seed: int, delay_s: float = 0.08) -> None:
        self.rng = random.Random(seed)
        self.t = 0.0
        self.p = [0.0, 0.0, 1.0]
        self.v = [0.0, 0.0, 0.0]
        self.pending: list[tuple[float, m.Command]] = []
        self.cmd = m.Command(kind="hover")
        self.delay_s = delay_s
        self.next_nav_t = 0.0
        self.out: list[Outgoing] = []
        self.received = 0
        self.inits = 0

    def advance(self, t: float) -> None:
        while self.t < t - 1e-12:
            dt = min(0.001, t - self.t)
            while self.pending and self.pending[0][0] <= self.t:
                self.cmd = self.pending.pop(0)[1]
            ax = ay = 0.0
            if self.cmd.kind == "move":
                ax, ay = 10.0 * 0.21 * self.cmd.roll, -10.0 * 0.21 * self.cmd.pitch
            for i, a in ((0, ax), (1, ay)):
                self.v[i] += dt * (a - 0.6 * self.v[i])
                self.p[i] += dt * self.v[i]
            self.t += dt
            if self.t >= self.next_nav_t:
                s = m.State(t=self.t, x=self.p[0] + self.rng.gauss(0, 0.003), y=self.p[1] + self.rng.gauss(0, 0.003),
                            z=self.p[2], vx=self.v[0], vy=self.v[1], vision="good", flying=True, battery_pct=80)
                self.out.append(Outgoing("navdata", self.t + 0.02, m.encode(s)))
                self.next_nav_t += 0.005

    def receive_at(self, datagram: bytes, t: float) -> None:
        self.received += 1
        cmd = m.decode(datagram)
        self.pending.append((t + self.delay_s, cmd))

    def receive_navdata_init(self, t: float) -> None:
        self.inits += 1

    def take_outgoing(self, t: float) -> list[Outgoing]:
        due = [o for o in self.out if o.t_deliver <= t]
        self.out = [o for o in self.out if o.t_deliver > t]
        return due

    def push(self, dx: float) -> None:
        self.p[0] += dx

    def truth(self) -> m.Truth:
        return m.Truth(t=self.t, position_m=list(self.p), velocity_m_s=list(self.v))


class EchoLink(LinkStage):
    """LinkCore's interface: decodes the stand-in navdata, sends the newest command."""
    inputs = (m.Command, m.OperatorRequest)

    def __init__(self, settings: Settings) -> None:
        super().__init__(settings)
        self.last = m.Command(kind="hover")
        self.outputs: list[m.Message] = []
        self.requests: list[str] = []

    def on_navdata(self, data: bytes, t_arrival: float) -> list[m.Message]:
        s = m.decode(data)
        return [m.Navdata(t=s.t, t_arrival=t_arrival, ctrl_state=3 << 16, battery_pct=80), s.replace(t=s.t)]

    def on_video(self, data: bytes, t_arrival: float) -> list[m.Message]:
        return []

    def on_message(self, msg: m.Message, now: float | None = None) -> list[m.Message]:
        if isinstance(msg, m.Command):
            self.last = msg
        else:
            self.requests.append(msg.action)
        return []

    def datagrams_due(self, now: float) -> list[bytes]:
        return [m.encode(self.last)]

    def drain_outputs(self) -> list[m.Message]:
        out, self.outputs = self.outputs, []
        return out


class PredictStage(Stage):
    """Stand-in EKF: the measured state extrapolated over the command delay."""
    name = "ekf"
    inputs = (m.State,)

    def handle(self, msg: m.Message) -> list[m.Message]:
        h = 0.1
        return [m.PredictedState(t=msg.t + h, horizon_s=h, x=msg.x + h * msg.vx, y=msg.y + h * msg.vy, z=msg.z,
                                 vx=msg.vx, vy=msg.vy, vision=msg.vision, flying=True, battery_pct=80)]


class Counter(Stage):
    name = "counter"
    inputs = (m.State, m.Heartbeat)
    tick_hz = 10.0

    def __init__(self, settings: Settings) -> None:
        super().__init__(settings)
        self.types: dict[str, int] = {}
        self.ticks = 0

    def handle(self, msg):
        self.types[msg.TYPE] = self.types.get(msg.TYPE, 0) + 1
        if msg.TYPE == "state" and msg.x > 100:
            raise DroneholdError("absurd")
        return []

    def tick(self, now):
        self.ticks += 1
        return []


def make(seed: int, stages=None) -> tuple[Lockstep, PointDrone]:
    settings = Settings()
    drone = PointDrone(seed)
    rt = Lockstep(settings, drone, stages if stages is not None else [PredictStage, ControllerStage, Counter],
                  link=EchoLink(settings))
    return rt, drone


def test_routing_by_exact_type_ticks_and_heartbeats():
    rt, drone = make(1)
    rt.run_until(1.0)
    counter = rt.stage("counter")
    # Counter lists State but not PredictedState: the subclass is not routed to it
    assert counter.types["state"] == pytest.approx(200, abs=5)
    assert "predicted_state" not in counter.types
    assert counter.ticks == 10
    assert counter.types["heartbeat"] == 4 * 6          # link + 3 stages, beats at 0.0, 0.2, ..., 1.0
    assert drone.received == pytest.approx(1.0 / 0.03, abs=1.5)
    assert drone.inits == 1
    stats = rt.compute_stats()
    assert stats["controller"]["calls"] > 0 and stats["ekf"]["msgs_in"] > 0


def test_requests_without_api_reach_link_and_controller():
    rt, drone = make(2)
    rt.run_until(0.2)
    reply = rt.request("hold", on=True)
    assert reply.ok
    assert rt.link.requests == ["hold"]
    assert rt.stage("controller").core.mode.name == "HOLD"
    with pytest.raises(DroneholdError):
        rt.stage("nope")


def test_closed_loop_hold_returns_after_push_and_is_deterministic():
    def flight(seed):
        rt, drone = make(seed)
        commands = []
        rt.subscribe(lambda msg: commands.append((msg.t, msg.kind, msg.roll, msg.pitch)) if isinstance(msg, m.Command) else None)
        rt.run_until(0.5)
        rt.request("hold")
        hold_x = rt.stage("controller").core.mode.target().x
        rt.run_until(2.0)
        drone.push(0.2)
        rt.run_until(12.0)
        return commands, abs(drone.p[0] - hold_x)

    a, dev_a = flight(7)
    b, dev_b = flight(7)
    c, _ = flight(8)
    assert a == b and dev_a == dev_b
    assert a != c
    assert dev_a < 0.03


def test_truth_messages_when_asked():
    settings = Settings()
    drone = PointDrone(3)
    rt = Lockstep(settings, drone, [PredictStage], link=EchoLink(settings), truth_hz=10.0)
    got = []
    rt.subscribe(lambda msg: got.append(msg) if isinstance(msg, m.Truth) else None)
    rt.run_until(1.0)
    assert len(got) == 11 and got[-1].position_m[2] == 1.0
    assert rt.truth().position_m[2] == 1.0

"""What a stage process receives from the bus: only the topics it consumes
("state " does not match "predicted_state "); deferred inputs never wake it
and come before the input that does; the api's telemetry comes from its tick
only (its own rate), on the newest deferred state; the recorder stores the
bus bytes it passes through unchanged, every message, in order."""

from __future__ import annotations

import pytest
import zmq

from dronehold import config
from dronehold.api.stage import ApiStage
from dronehold.messages import Command, Heartbeat, LinkBytes, Message, Navdata, PredictedState, State, Telemetry
from dronehold.recorder.mcapfile import read_messages
from dronehold.recorder.stage import RecorderStage
from dronehold.runtime.process import StageRunner
from dronehold.runtime.supervisor import _Proxy
from dronehold.stage import Stage
from dronehold.transport import bus
from dronehold.transport import endpoints as paths

pytestmark = pytest.mark.realtime   # real sockets: one at a time (tests/conftest.py)

WAIT_MS = 5000      # a generous bound for a socket to have work; the tests wait on work, never on time


class Sink(Stage):
    name = "sink"
    inputs = (State, Command)
    deferred = (State,)

    def __init__(self, settings: config.Settings) -> None:
        super().__init__(settings)
        self.got: list[Message] = []

    def handle(self, msg: Message) -> list[Message]:
        self.got.append(msg)
        return []


class Bus:
    """The daemon's proxy and a publisher into it, in this process."""

    def __init__(self, tmp_path) -> None:
        self.settings = config.Settings().replace(runtime={"runtime_dir": str(tmp_path), "heartbeat_s": 5.0})
        self.eps = paths.endpoints(self.settings)
        self.ctx = zmq.Context()
        self.proxy = _Proxy(self.ctx, self.eps, "")
        self.pub = self.ctx.socket(zmq.PUB)
        self.pub.setsockopt(zmq.LINGER, 0)
        self.pub.connect(self.eps["bus_sub"])
        self.seqs: dict[str, int] = {}
        self.seq = 0

    def send(self, msg: Message) -> None:
        """Stamped per type, as a runner does (a jump would count as a bus loss)."""
        self.seq = self.seqs[msg.TYPE] = self.seqs.get(msg.TYPE, 0) + 1
        self.pub.send(bus.pack(msg, self.seq))

    def join(self, runner: StageRunner, probe: Message, sock: zmq.Socket) -> None:
        """Until `sock` of `runner` hears the probe (a SUB misses what came before it connected)."""
        while True:
            self.send(probe)
            if sock.poll(50):
                runner.drain(sock)
                return

    def close(self) -> None:
        self.pub.close(0)
        self.proxy.stop()
        self.ctx.destroy(linger=0)


def _step_until(runner: StageRunner, done) -> None:
    for _ in range(200):
        if done():
            return
        runner.step(WAIT_MS / 1000.0)
    raise AssertionError("the runner never got its input")


def test_a_stage_receives_only_its_topics_and_deferred_inputs_do_not_wake_it(tmp_path):
    b = Bus(tmp_path)
    sink = Sink(b.settings)
    runner = StageRunner("sink", sink, b.settings, b.eps)
    try:
        waking, = runner.bus.subs
        deferred, = runner.bus.deferred_subs
        b.join(runner, Command(kind="hover", mode="probe"), waking)
        b.join(runner, State(x=-1.0), deferred)
        sink.got.clear()
        for i in range(5):
            b.send(State(t=float(i), x=float(i)))
            b.send(PredictedState(t=float(i), x=99.0))     # "predicted_state " must not match "state "
            b.send(Navdata(t=float(i)))
        assert deferred.poll(WAIT_MS)
        runner.step(0.0)                  # only deferred input queued: nothing wakes the stage
        assert sink.got == []
        b.send(Command(t=9.0, kind="hover", mode="marker"))
        _step_until(runner, lambda: any(isinstance(m, Command) for m in sink.got))
        # the States that queued came first, all of them, then the Command that woke the stage
        assert [type(m) for m in sink.got] == [State] * 5 + [Command]
        assert [m.x for m in sink.got[:5]] == [0.0, 1.0, 2.0, 3.0, 4.0]
        assert runner.malformed == runner.gaps == 0
    finally:
        runner.close()
        b.close()


def test_api_telemetry_comes_from_its_tick_only_with_the_newest_state(tmp_path):
    settings = config.Settings()
    api = ApiStage(settings)
    out = []
    for i in range(1000):          # 5 s of 200 Hz estimates and navdata, a heartbeat a second
        out += api.handle(State(t=i * 0.005, x=float(i)))
        out += api.handle(Navdata(t=i * 0.005, t_arrival=i * 0.005))
        if i % 200 == 0:
            out += api.handle(Heartbeat(t=i * 0.005, stage="ekf", pid=1))
    assert not any(isinstance(m, Telemetry) for m in out)
    assert [type(m) for m in api.tick(5.0)].count(Telemetry) == 1

    b = Bus(tmp_path)
    api = ApiStage(b.settings)
    runner = StageRunner("api", api, b.settings, b.eps)
    tel = b.ctx.socket(zmq.SUB)
    tel.setsockopt(zmq.SUBSCRIBE, bus.topic(Telemetry))
    tel.connect(b.eps["bus_pub"])
    try:
        while not tel.poll(50):                  # the telemetry SUB is connected
            b.send(Telemetry(mode="probe"))
        while tel.poll(200):
            tel.recv()
        state_sock = None                        # the api's CONFLATE SUB for States (deferred: not polled)
        while state_sock is None:
            b.send(State(x=-1.0))
            state_sock = next((s for s in runner.bus.deferred_subs if s.poll(50)), None)
        for i in range(50):
            b.send(State(t=float(i), x=float(i)))
        ticks = 0
        while api.state is None or api.state.x != 49.0:
            runner.step(0.0)                     # nothing polled is due: States do not wake the api
            assert state_sock.poll(WAIT_MS) or api.state.x == 49.0
            runner.next_tick = 0.0               # the tick is due: deferred inputs first, then one Telemetry
            runner.periodic()
            ticks += 1
        frames = []
        while len(frames) < ticks and tel.poll(WAIT_MS):
            frames.append(bus.unpack(tel.recv()))
        assert len(frames) == ticks and all(isinstance(f, Telemetry) for f in frames)
        assert frames[-1].state["x"] == 49.0
        assert not tel.poll(100)                 # one Telemetry per tick, none per State
    finally:
        tel.close(0)
        runner.close()
        b.close()


def test_recorder_passes_the_bus_bytes_through_unchanged(tmp_path):
    b = Bus(tmp_path)
    path = tmp_path / "flight.mcap"
    recorder = RecorderStage(b.settings.replace(recorder={"enabled": True}), path=path)
    runner = StageRunner("recorder", recorder, b.settings, b.eps)
    try:
        assert runner.bus.deferred_subs and runner.bus.subs        # StageJoined alone wakes it
        b.join(runner, LinkBytes(t=0.5, channel="probe"), runner.bus.deferred_subs[0])
        sent = []
        for i in range(300):
            for msg in (LinkBytes(t=1.0 + i, channel="navdata", data=bytes([i % 256]) * 40),
                        State(t=1.0 + i, x=float(i), covariance=[0.5] * 100), Command(t=1.0 + i, kind="hover")):
                b.send(msg)
                sent.append(msg.replace(seq=b.seq))
        while runner._last_seq.get(Command.TYPE) != sent[-1].seq:    # the last one sent was recorded
            assert runner.bus.deferred_subs[0].poll(WAIT_MS)
            runner.take_deferred()
        assert runner.malformed == runner.gaps == 0
    finally:
        runner.close()
        b.close()
    got = [m for m in read_messages(path) if m.t >= 1.0]
    assert got == sent


def test_a_restarted_link_resumes_on_its_own_echo_not_at_the_deadline(tmp_path):
    """The link has no sources: it resumes once its StageJoined came back through the bus (then
    its publisher is connected), not after the 1 s fallback, which delayed every link restart."""
    from dronehold.runtime.process import LinkRunner, StageSpec
    b = Bus(tmp_path)
    settings = b.settings.replace(drone={"host": "127.0.0.1"})
    spec = StageSpec("link", "dronehold.link.core:LinkCore", "dronehold.runtime.process:LinkRunner", restart=1)
    runner = LinkRunner.build(spec, settings, b.eps)
    try:
        runner.periodic()
        assert runner.joining
        while runner.joining:                     # what LinkRunner.run does before it starts the IO
            runner.step(runner.periodic())
        assert runner._heard_self, "resumed at the deadline: the join never heard its own StageJoined"
    finally:
        runner.close()
        b.close()

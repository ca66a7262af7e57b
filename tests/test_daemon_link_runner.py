"""The link process's runner without a drone: emergency straight from the api
to the link's PULL socket (and on the bus, de-duplicated at the link),
commands handed to LinkIO.submit, latency from frame/navdata arrival to the
command, and LinkIO output published on the bus."""

from __future__ import annotations

import time

import zmq

from dronehold import config, messages
from dronehold.client import Client
from dronehold.messages import Command, Navdata, OperatorRequest
from dronehold.transport import bus
from dronehold.transport import endpoints as paths
from dronehold.app.daemon import spec_for
from dronehold.runtime.process import LatencyMeter, LinkRunner
from dronehold.runtime.supervisor import Supervisor
from dronehold.stage import LinkStage
import pytest

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)


class FakeIO:
    def __init__(self):
        self.submitted = []
        self.outbox = []

    def submit(self, msg):
        self.submitted.append(msg)

    def poll(self, timeout_s):
        out, self.outbox = self.outbox, []
        if not out:
            time.sleep(timeout_s)
        return out

    def stats(self):
        return {"at_datagrams": 7}

    def stop(self):
        pass


class FakeCore(LinkStage):
    """A link core without a latency meter of its own (the runner meters at hand-off)."""
    inputs = (Command, OperatorRequest)

    def __init__(self) -> None:
        super().__init__(config.Settings())


def test_emergency_reaches_the_link_socket_directly(tmp_path):
    settings = config.Settings().replace(runtime={"runtime_dir": str(tmp_path), "heartbeat_s": 0.1})
    sup = Supervisor(settings, [spec_for("api")])
    sup.start()
    ctx = zmq.Context()
    try:
        assert sup.wait_running(20)
        pull = ctx.socket(zmq.PULL)
        pull.bind(sup.endpoints["emergency"])          # where the link process listens
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.SUBSCRIBE, bus.topic(OperatorRequest))
        sub.connect(sup.endpoints["bus_pub"])
        got_direct = got_bus = None
        with Client(settings=settings) as c:
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and not (got_direct and got_bus):
                assert c.request("emergency", timeout_s=2.0).ok
                if pull.poll(300):
                    got_direct = messages.decode(pull.recv())
                if sub.poll(300):
                    got_bus = bus.unpack(sub.recv())
                sup.poll(0)
        assert isinstance(got_direct, OperatorRequest) and got_direct.action == "emergency"
        assert isinstance(got_bus, OperatorRequest) and got_bus.action == "emergency"
    finally:
        ctx.destroy(linger=0)
        sup.shutdown()


def test_link_runner_dedups_emergency_and_measures_latency(tmp_path):
    settings = config.Settings().replace(runtime={"runtime_dir": str(tmp_path)})
    eps = paths.endpoints(settings)
    io = FakeIO()
    runner = LinkRunner("link", io, FakeCore(), settings, eps)
    try:
        t = time.monotonic()
        io.outbox = [Navdata(t=t - 0.05, t_arrival=t - 0.02), Navdata(t=t - 0.01, t_arrival=t)]
        runner.step(0.0)                               # publishes LinkIO's output, feeds the latency meter
        assert runner.msgs_out == 2
        em = OperatorRequest(request_id="e1", action="emergency")
        runner.deliver(em)
        runner.deliver(em)                             # the bus copy of the same request
        runner.deliver(OperatorRequest(request_id="e2", action="emergency"))
        runner.deliver(Command(t=t + 0.01, kind="hover", state_t=t - 0.03, frame_t_arrival=t - 0.1))
        assert [m.request_id for m in io.submitted if isinstance(m, OperatorRequest)] == ["e1", "e2"]
        assert isinstance(io.submitted[-1], Command)
        lat = runner.latency.summary()
        assert 100.0 <= lat["frame_to_command_p50"] < 1000.0
        # the command's state is from the navdata captured at t-0.05 (arrived t-0.02)
        assert 20.0 <= lat["navdata_to_command_p50"] < 1000.0
        info = runner.heartbeat_info()
        assert info["at_datagrams"] == 7 and "latency_ms" in info
    finally:
        runner.close()


def test_latency_meter_uses_the_newest_navdata_before_the_state():
    m = LatencyMeter()
    for i in range(10):
        m.navdata(Navdata(t=float(i), t_arrival=i + 0.03))
    m.command(Command(t=9.5, state_t=5.2, frame_t_arrival=9.0), t_sent=9.6)
    s = m.summary()
    assert abs(s["navdata_to_command_p50"] - 1000.0 * (9.6 - 5.03)) < 1e-6
    assert abs(s["frame_to_command_p50"] - 600.0) < 1e-6

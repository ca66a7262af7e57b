"""The supervisor with real processes: a stage crash, a hang and a SIGKILL are
restarted with backoff; DroneholdErrors and malformed bus frames are counted;
requests travel client -> api -> bus -> stage -> Event -> telemetry; a second
daemon on the same runtime directory is refused; shutdown stops everything."""

from __future__ import annotations

import os
import signal
import threading
import time

import pytest
import zmq

from dronehold import config
from dronehold.client import Client
from dronehold.errors import DroneholdError
from dronehold.messages import Event, OperatorRequest
from dronehold.app.daemon import spec_for
from dronehold.runtime.process import StageSpec
from dronehold.runtime.supervisor import Supervisor
from dronehold.stage import Stage

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)


class PingStage(Stage):
    """Answers operator requests with an Event; some actions crash, hang or refuse."""
    name = "pinger"
    inputs = (OperatorRequest,)
    tick_hz = 20.0

    def handle(self, msg):
        if msg.action == "keyframe":
            time.sleep(600)                       # hang: the supervisor must kill it
        if msg.action == "init_map":
            raise RuntimeError("simulated bug")   # crash: the supervisor must restart it
        if msg.action == "ftrim":
            raise DroneholdError("refused on purpose")
        return [Event(t=msg.t, source="pinger", kind="info", name=msg.action, text=msg.request_id)]


class Running:
    """A supervisor polled by a background thread, as `run()` would."""

    def __init__(self, settings, specs):
        self.sup = Supervisor(settings, specs)
        self.sup.start()
        self.stop = threading.Event()
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self):
        while not self.stop.is_set():
            with self.lock:
                self.sup.poll(0.02)

    def table(self):
        with self.lock:
            return self.sup.stage_table()

    def wait(self, pred, timeout_s=20.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if pred(self.table()):
                return True
            time.sleep(0.05)
        return False

    def close(self):
        self.stop.set()
        self.thread.join(5)
        self.sup.shutdown()


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    d = tmp_path_factory.mktemp("rt")
    settings = config.Settings().replace(runtime={"runtime_dir": str(d), "heartbeat_s": 0.1, "restart_backoff_s": 0.2,
                                                  "restart_backoff_max_s": 1.0, "stage_hung_s": 3.0})
    r = Running(settings, [spec_for("api"), StageSpec("pinger", "test_daemon_supervisor:PingStage")])
    assert r.wait(lambda t: all(s["state"] == "running" for s in t.values())), r.table()
    client = Client(settings=settings)
    yield r, client, settings
    client.close()
    r.close()


def _event(client, name, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = client.next_telemetry(0.2)
        if isinstance(msg, Event) and msg.name == name:
            return msg
    return None


def _request_until_event(client, action, timeout_s=10.0):
    """The bus drops what a just-(re)started stage's SUB has not yet subscribed
    to (slow joiner): repeat the request until its Event comes back."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        reply = client.request(action, timeout_s=2.0)
        ev = _event(client, action, 0.5)
        if ev is not None:
            return reply, ev
    return None, None


def test_request_reaches_a_stage_and_its_event_comes_back(daemon):
    r, client, _ = daemon
    reply, ev = _request_until_event(client, "takeoff")
    assert reply is not None and reply.ok and ev.source == "pinger"
    status = client.call("status", timeout_s=2.0)
    assert set(status["stages"]) >= {"api", "pinger"} and status["stages"]["pinger"]["alive"]


def test_stage_errors_and_garbage_are_counted_not_fatal(daemon):
    r, client, settings = daemon
    pid = r.table()["pinger"]["pid"]
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.connect(r.sup.endpoints["bus_sub"])
    deadline = time.monotonic() + 10
    stages = {}
    while time.monotonic() < deadline:
        client.request("ftrim", timeout_s=2.0)
        pub.send(b"operator_request \x00\x01garbage")
        time.sleep(0.3)
        stages = client.call("status", timeout_s=2.0)["stages"]
        info = stages["pinger"]["info"]
        if info.get("handle_errors", 0) >= 1 and info.get("malformed", 0) >= 1:
            break
    ctx.destroy(linger=0)
    assert stages["pinger"]["info"]["handle_errors"] >= 1 and stages["pinger"]["info"]["malformed"] >= 1
    assert stages["pinger"]["dropped"] >= 2 and stages["pinger"]["pid"] == pid   # still the same process


@pytest.mark.parametrize("how", ["crash", "hang", "sigkill"])
def test_dead_or_hung_stage_is_restarted(daemon, how):
    r, client, _ = daemon
    before = r.table()["pinger"]
    if how == "sigkill":
        os.kill(before["pid"], signal.SIGKILL)
    else:
        _request_until_event(client, "takeoff")      # make sure the stage is subscribed
        client.request("init_map" if how == "crash" else "keyframe", timeout_s=2.0)
    assert r.wait(lambda t: t["pinger"]["restarts"] >= before["restarts"] + 1 and t["pinger"]["state"] == "running"), r.table()
    after = r.table()["pinger"]
    assert after["pid"] != before["pid"]
    assert ("hung" in after["last_failure"]) == (how == "hang")
    reply, ev = _request_until_event(client, "land")   # the new process works
    assert ev is not None


def test_second_daemon_on_the_same_runtime_dir_is_refused(daemon):
    _, _, settings = daemon
    with pytest.raises(DroneholdError, match="another dronehold daemon"):
        Supervisor(settings, [spec_for("api")]).start()


def test_shutdown_stops_every_process(tmp_path):
    settings = config.Settings().replace(runtime={"runtime_dir": str(tmp_path), "heartbeat_s": 0.1})
    sup = Supervisor(settings, [spec_for("api"), StageSpec("pinger", "test_daemon_supervisor:PingStage")])
    sup.start()
    assert sup.wait_running(20)
    procs = [c.process for c in sup.children.values()]
    sup.shutdown()
    assert all(p.exitcode is not None for p in procs)
    assert all(c.state == "stopped" for c in sup.children.values())
    again = Supervisor(settings, [spec_for("api")])    # the lock was released
    again.start()
    again.shutdown()


def test_stages_on_a_curve_tcp_bus_reach_the_supervisor(tmp_path):
    """A tcp bus with CURVE (stages on two hosts): the supervisor's own bus sockets are
    CURVE clients too, so it hears every stage's heartbeat (without the keys the proxy
    dropped it, and the supervisor killed each stage 30 s after starting it)."""
    from dronehold.transport.curve import generate
    from net_helpers import consecutive_free_ports

    keys = tmp_path / "keys"
    generate(keys)
    port = consecutive_free_ports("127.0.0.1", 3)
    settings = config.Settings().replace(runtime={"runtime_dir": str(tmp_path / "run"), "heartbeat_s": 0.1,
                                                  "bus_endpoint": f"tcp://127.0.0.1:{port}",
                                                  "curve_keys_dir": str(keys)})
    sup = Supervisor(settings, [StageSpec("pinger", "test_daemon_supervisor:PingStage")])
    sup.start()
    try:
        assert sup.wait_running(20), sup.stage_table()
    finally:
        sup.shutdown()

"""The api process behind a real supervisor: random bytes, random msgpack maps
and multi-frame garbage to the ROUTER get error replies and leave it
answering; CURVE on a tcp endpoint admits the authorised client and refuses
the others; start-up errors (bad endpoint, missing keys, address in use) are
clear DroneholdErrors; `dronehold keys` writes 0600 secrets."""

from __future__ import annotations

import random
import time
import socket
import stat

import msgpack
import pytest
import zmq

from dronehold import config, messages
from dronehold.transport import curve as keys
from dronehold.client import Client
from dronehold.errors import ConfigError, DroneholdError
from dronehold.messages import OperatorReply
from dronehold.app.daemon import spec_for
from dronehold.runtime.supervisor import Supervisor

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def api_daemon(tmp_path_factory):
    d = tmp_path_factory.mktemp("rt")
    settings = config.Settings().replace(runtime={"runtime_dir": str(d), "heartbeat_s": 0.1})
    sup = Supervisor(settings, [spec_for("api")])
    sup.start()
    assert sup.wait_running(20)
    # the api reads heartbeats (its own too) at its telemetry tick: wait until it lists itself alive
    deadline = time.monotonic() + 5.0
    with Client(settings=settings) as c:
        while not c.call("status", timeout_s=2.0)["stages"].get("api", {}).get("alive"):
            assert time.monotonic() < deadline, "the api never listed itself alive"
            sup.poll(0.1)
    yield sup, settings
    sup.shutdown()


def _garbage(rng: random.Random) -> list[bytes]:
    kind = rng.randrange(6)
    if kind == 0:
        return [rng.randbytes(rng.randint(0, 200))]
    if kind == 1:       # a random map, sometimes close to a request
        d = {rng.choice(["v", "type", "action", "args", "request_id", "t", "x", "seq"]):
             rng.choice([1, -1, 2**40, 0.5, "operator_request", "ping", "", None, [1, "a"], {"k": b"\x00"}, True])
             for _ in range(rng.randint(0, 6))}
        return [msgpack.packb(d)]
    if kind == 2:       # valid schema, wrong message type
        return [messages.encode(messages.State(x=1.0))]
    if kind == 3:       # a request with a bad action or bad args
        return [messages.encode(messages.OperatorRequest(request_id="g", action=rng.choice(["fly", "goto", "teleop"]),
                                                         args={"roll": 1.5 + rng.random() * 9}))]
    if kind == 4:
        return [b"", b"two frames"]
    return [msgpack.packb([1, 2, 3])]


def test_fuzzed_requests_leave_the_server_answering(api_daemon):
    sup, settings = api_daemon
    rng = random.Random(1234)
    ctx = zmq.Context()
    dealer = ctx.socket(zmq.DEALER)
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.connect(sup.endpoints["api"])
    sent = 300
    for _ in range(sent):
        dealer.send_multipart(_garbage(rng))
    replies = []
    poller_deadline = 200
    while len(replies) < sent and dealer.poll(2000):
        replies.append(messages.decode(dealer.recv()))
        sup.poll(0)
        poller_deadline -= 0
    ctx.destroy(linger=0)
    assert len(replies) == sent                       # every piece of garbage got an answer
    assert all(isinstance(r, OperatorReply) for r in replies)
    assert sum(not r.ok for r in replies) == sent     # and every answer is an error
    with Client(settings=settings) as c:
        assert c.request("ping", timeout_s=2.0).ok   # still serving
        status = c.call("status", timeout_s=2.0)
    assert status["stages"]["api"]["alive"]


def test_curve_endpoint_admits_only_the_authorised_client(tmp_path):
    keydir = tmp_path / "keys"
    keys.generate(keydir)
    other = tmp_path / "other"
    keys.generate(other)                              # a pair the daemon does not know
    for name in ("server.key_secret", "client.key_secret"):
        assert stat.S_IMODE((keydir / name).stat().st_mode) == 0o600
    api, tel = f"tcp://127.0.0.1:{free_port()}", f"tcp://127.0.0.1:{free_port()}"
    settings = config.Settings().replace(runtime={"runtime_dir": str(tmp_path / "rt"), "api_endpoint": api,
                                                  "telemetry_endpoint": tel, "curve_keys_dir": str(keydir)})
    sup = Supervisor(settings, [spec_for("api")])
    sup.start()
    try:
        assert sup.wait_running(20)
        with Client(settings=settings) as good:
            assert good.request("ping", timeout_s=3.0).ok
        with Client(settings=settings, keys_dir=str(other)) as stranger:
            with pytest.raises(DroneholdError, match="not reachable|no reply"):
                stranger.request("ping", timeout_s=0.5)
        with Client(settings=settings, keys_dir="") as plain:
            with pytest.raises(DroneholdError, match="not reachable|no reply"):
                plain.request("ping", timeout_s=0.5)
    finally:
        sup.shutdown()


def test_startup_errors_are_clear(tmp_path):
    rt = {"runtime_dir": str(tmp_path / "rt")}
    with pytest.raises(ConfigError, match="api_endpoint"):
        Supervisor(config.Settings().replace(runtime={**rt, "api_endpoint": "tcp://127.0.0.1"}), [])
    with pytest.raises(ConfigError, match="network endpoint"):
        Supervisor(config.Settings().replace(runtime={**rt, "api_endpoint": f"tcp://0.0.0.0:{free_port()}"}), [])
    with pytest.raises(ConfigError, match="missing"):
        Supervisor(config.Settings().replace(runtime={**rt, "api_endpoint": f"tcp://0.0.0.0:{free_port()}",
                                                      "curve_keys_dir": str(tmp_path / "nokeys")}), [])
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        ep = f"tcp://127.0.0.1:{taken.getsockname()[1]}"
        sup = Supervisor(config.Settings().replace(runtime={**rt, "api_endpoint": ep}), [spec_for("api")])
        with pytest.raises(DroneholdError, match="address already in use"):
            sup.start()
    bus_taken = socket.socket()
    bus_taken.bind(("127.0.0.1", 0))
    bus_taken.listen()
    try:
        ep = f"tcp://127.0.0.1:{bus_taken.getsockname()[1]}"
        sup = Supervisor(config.Settings().replace(runtime={**rt, "bus_endpoint": ep}), [])
        with pytest.raises(DroneholdError, match="address already in use"):
            sup.start()
    finally:
        bus_taken.close()


def test_keys_cli_writes_private_secrets(tmp_path, capsys):
    assert keys.main(["--dir", str(tmp_path / "k")]) == 0
    assert stat.S_IMODE((tmp_path / "k" / "client.key_secret").stat().st_mode) == 0o600
    assert (tmp_path / "k" / "authorized" / "client.key").exists()
    with pytest.raises(ConfigError, match="exists"):
        keys.main(["--dir", str(tmp_path / "k")])
    (tmp_path / "k" / "server.key_secret").chmod(0o644)
    with pytest.raises(ConfigError, match="readable by others"):
        keys.server_keys(tmp_path / "k")

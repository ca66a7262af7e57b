"""The client library against a tiny ROUTER in a thread: request ids, replies,
timeouts that raise instead of hanging, stale replies discarded, telemetry,
and the asyncio client."""

from __future__ import annotations

import threading

import pytest
import zmq

from dronehold import config, messages
from dronehold.client import AsyncClient, Client, format_status
from dronehold.errors import ConfigError, DroneholdError
from dronehold.messages import OperatorReply, OperatorRequest, Telemetry

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)


class TinyRouter:
    """Answers each request with its id echoed; 'slow' requests are answered
    twice late (after the next request) to test that stale replies are skipped."""

    def __init__(self, endpoint: str) -> None:
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.ROUTER)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.bind(endpoint)
        self.seen: list[OperatorRequest] = []
        self.held: list[tuple[bytes, OperatorRequest]] = []
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            if not self.sock.poll(20):
                continue
            ident, frame = self.sock.recv_multipart()
            req = messages.decode(frame)
            self.seen.append(req)
            if req.action == "takeoff":         # never answered: the client must time out
                continue
            if req.action == "keyframe":        # answered late, after the next request
                self.held.append((ident, req))
                continue
            for hid, hreq in self.held:
                self.sock.send_multipart([hid, messages.encode(OperatorReply(request_id=hreq.request_id, result={"late": True}))])
            self.held.clear()
            ok = req.action != "land"
            reply = OperatorReply(request_id=req.request_id, ok=ok, error="" if ok else "not flying",
                                  result={"action": req.action, "args": req.args})
            self.sock.send_multipart([ident, messages.encode(reply)])

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)
        self.ctx.destroy(linger=0)


@pytest.fixture
def router(tmp_path):
    r = TinyRouter(f"ipc://{tmp_path}/api.sock")
    yield r, f"ipc://{tmp_path}/api.sock"
    r.close()


def test_request_reply_carries_ids(router, tmp_path):
    server, ep = router
    with Client(api_endpoint=ep, telemetry_endpoint=f"ipc://{tmp_path}/tel.sock", settings=config.Settings()) as c:
        r1 = c.request("ping", timeout_s=2.0)
        r2 = c.request("goto", timeout_s=2.0, x=1.0, y=2.0, z=1.5, yaw_deg=0.0)
    assert r1.ok and r1.result["action"] == "ping"
    assert r2.result["args"] == {"x": 1.0, "y": 2.0, "z": 1.5, "yaw_deg": 0.0}
    ids = [q.request_id for q in server.seen]
    assert ids == [r1.request_id, r2.request_id] and ids[0] != ids[1]


def test_timeout_raises_and_stale_reply_is_skipped(router, tmp_path):
    server, ep = router
    with Client(api_endpoint=ep, telemetry_endpoint=f"ipc://{tmp_path}/tel.sock", settings=config.Settings()) as c:
        with pytest.raises(DroneholdError, match="no reply to 'takeoff'"):
            c.request("takeoff", timeout_s=0.2)
        with pytest.raises(DroneholdError, match="no reply to 'keyframe'"):
            c.request("keyframe", timeout_s=0.2)
        # the late reply to 'keyframe' arrives first; the client must return ping's
        r = c.request("ping", timeout_s=2.0)
        assert r.result == {"action": "ping", "args": {}}
        with pytest.raises(DroneholdError, match="refused by the daemon: not flying"):
            c.call("land", timeout_s=2.0)


def test_no_daemon_raises_instead_of_hanging(tmp_path):
    with Client(api_endpoint=f"ipc://{tmp_path}/nobody.sock", telemetry_endpoint=f"ipc://{tmp_path}/t.sock",
                settings=config.Settings()) as c:
        with pytest.raises(DroneholdError, match="not reachable"):
            c.request("ping", timeout_s=0.2)
        assert c.next_telemetry(0.05) is None


def test_network_endpoint_without_keys_is_refused():
    with pytest.raises(ConfigError, match="CURVE"):
        Client(api_endpoint="tcp://192.0.2.1:7000", telemetry_endpoint="tcp://192.0.2.1:7001", settings=config.Settings())
    with pytest.raises(ConfigError, match="not ipc"):
        Client(api_endpoint="udp://x", settings=config.Settings())


def test_telemetry_skips_garbage(tmp_path):
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.bind(f"ipc://{tmp_path}/tel.sock")
    with Client(api_endpoint=f"ipc://{tmp_path}/a.sock", telemetry_endpoint=f"ipc://{tmp_path}/tel.sock",
                settings=config.Settings()) as c:
        got = None
        for _ in range(100):   # slow joiner: repeat until the subscription is live
            pub.send(b"\xc1garbage")
            pub.send(messages.encode(Telemetry(mode="HOLD", battery_pct=77)))
            got = c.next_telemetry(0.05)
            if got is not None:
                break
        assert isinstance(got, Telemetry) and got.mode == "HOLD" and got.battery_pct == 77
    ctx.destroy(linger=0)


async def test_async_client(router, tmp_path):
    server, ep = router
    c = AsyncClient(api_endpoint=ep, telemetry_endpoint=f"ipc://{tmp_path}/tel.sock", settings=config.Settings())
    try:
        r = await c.request("hold", timeout_s=2.0, on=True)
        assert r.ok and r.result["args"] == {"on": True}
        with pytest.raises(DroneholdError, match="no reply"):
            await c.request("takeoff", timeout_s=0.2)
        assert await c.next_telemetry(0.05) is None
    finally:
        await c.close()


def test_format_status_lists_stages():
    text = format_status({"mode": "HOLD", "flight_state": "hovering", "link_ok": True,
                          "stages": {"ekf": {"alive": True, "pid": 12, "cpu_pct": 3.5, "rate_in_hz": 200.0,
                                             "rate_out_hz": 200.0, "dropped": 1, "restarts": 2}},
                          "latency_ms": {"frame_to_command_p50": 140.0}, "failsafes": ["stale_state"]})
    assert "ekf" in text and "HOLD" in text and "stale_state" in text and "140.0" in text


async def test_async_requests_in_flight_at_once_each_get_their_reply(router, tmp_path):
    import asyncio

    server, ep = router
    c = AsyncClient(api_endpoint=ep, telemetry_endpoint=f"ipc://{tmp_path}/tel.sock", settings=config.Settings())
    try:
        # 'keyframe' is answered only after the next request, so its reply arrives while the
        # 'emergency' request is reading the socket: it must still reach the keyframe request
        slow = asyncio.ensure_future(c.request("keyframe", timeout_s=3.0))
        while not server.held:
            await asyncio.sleep(0.01)
        fast = await c.request("emergency", timeout_s=3.0)
        late = await slow
        assert fast.result["action"] == "emergency" and late.result == {"late": True}
        # many at once, answered in arrival order, all matched by id
        replies = await asyncio.gather(*(c.request("ping", timeout_s=3.0, n=i) for i in range(8)))
        assert [r.result["args"]["n"] for r in replies] == list(range(8))
        assert not c._pending
    finally:
        await c.close()

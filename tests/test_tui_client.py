"""The TUI wired to the real `dronehold.client.AsyncClient` over ZeroMQ ipc
sockets, against a minimal stand-in daemon written here from the API contract
(ROUTER: one frame = encode(OperatorRequest) -> one frame = encode(OperatorReply)
with the same request_id; PUB: one frame = encode(Telemetry)). Checks that keys
reach the daemon as requests, telemetry reaches the screen, a stopped daemon
shows up as request errors in the log, and the zmq context is closed on exit
(ResourceWarnings are errors here)."""

from __future__ import annotations

import asyncio

import pytest
import zmq
import zmq.asyncio

from dronehold import config, messages
from dronehold.client import AsyncClient
from dronehold.messages import OperatorReply, OperatorRequest
from dronehold.tui.app import OperatorApp, screen_text
from dronehold.tui.fake import sample_telemetry

pytestmark = [pytest.mark.filterwarnings("error::ResourceWarning"), pytest.mark.realtime]


class StandInDaemon:
    def __init__(self, api: str, telemetry: str) -> None:
        self.ctx = zmq.asyncio.Context()
        self.router = self.ctx.socket(zmq.ROUTER)
        self.router.setsockopt(zmq.LINGER, 0)
        self.router.bind(api)
        self.pub = self.ctx.socket(zmq.PUB)
        self.pub.setsockopt(zmq.LINGER, 0)
        self.pub.bind(telemetry)
        self.requests: list[OperatorRequest] = []
        self.tasks: list[asyncio.Task] = []

    def start(self) -> None:
        self.tasks = [asyncio.create_task(self._serve()), asyncio.create_task(self._publish())]

    async def _serve(self) -> None:
        while True:
            ident, frame = await self.router.recv_multipart()
            req = messages.decode(frame)
            self.requests.append(req)
            reply = OperatorReply(request_id=req.request_id, ok=True)
            await self.router.send_multipart([ident, messages.encode(reply)])

    async def _publish(self) -> None:
        step = 0
        while True:
            await self.pub.send(messages.encode(sample_telemetry(step)))
            step += 1
            await asyncio.sleep(0.05)

    async def stop(self) -> None:
        for t in self.tasks:
            t.cancel()
        await asyncio.gather(*self.tasks, return_exceptions=True)
        self.ctx.destroy(linger=0)


async def wait_for(predicate, pilot, timeout_s: float = 5.0) -> bool:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while loop.time() < deadline:
        if predicate():
            return True
        await pilot.pause(0.02)
    return predicate()


async def test_tui_over_real_sockets(tmp_path):
    api, tel = f"ipc://{tmp_path}/api", f"ipc://{tmp_path}/tel"
    daemon = StandInDaemon(api, tel)
    daemon.start()
    settings = config.Settings().replace(tui={"request_timeout_s": 0.3})
    app = OperatorApp(settings, client_factory=lambda: AsyncClient(api, tel, settings, name="tui-test"))
    try:
        async with app.run_test(size=(80, 24)) as pilot:
            assert await wait_for(lambda: "drone ok" in screen_text(app), pilot), screen_text(app)
            await pilot.press("Q")
            await pilot.press("w")
            assert await wait_for(lambda: len(daemon.requests) >= 2, pilot)
            assert [r.action for r in daemon.requests[:2]] == ["takeoff", "teleop"]
            assert daemon.requests[1].args["pitch"] == pytest.approx(-settings.control.teleop_tilt)
            assert await wait_for(lambda: "takeoff: ok" in app.query_one("#log").render().plain, pilot)
            await daemon.stop()                       # the daemon dies
            await pilot.press("t")
            assert await wait_for(lambda: "ftrim: " in app.query_one("#log").render().plain
                                  and "ftrim: ok" not in app.query_one("#log").render().plain, pilot)
            assert await wait_for(lambda: "NO TELEMETRY / DISCONNECTED" in screen_text(app), pilot)
        assert app.client._ctx is None                # context destroyed in on_unmount
    finally:
        if daemon.tasks and not daemon.ctx.closed:
            await daemon.stop()

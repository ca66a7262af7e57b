"""The api process's sockets: the operator ROUTER, the telemetry PUB and the
direct emergency PUSH to the link process.

`ApiRunner` (started by the supervisor through `dronehold.runtime.process`)
wraps `ApiStage`: a request arrives on the ROUTER as [identity, one frame],
is decoded (anything malformed gets an error reply, never a crash), stamped
with the receipt time and a request id when it has none, and handed to the
stage. Its OperatorReply goes back to that identity; forwarded requests go on
the bus, and an emergency also straight to the link's PULL socket so it
never queues behind bus traffic. Telemetry and MapView from `tick` and every
Event from the bus go out on the PUB as single frames (`messages.encode`);
MapView also goes on the bus (the recorder keeps it).

tcp endpoints use CURVE when `[runtime] curve_keys_dir` is set (clients must
hold a key in its `authorized/` folder); a non-loopback tcp endpoint without
keys is refused at start-up.
"""

from __future__ import annotations

import logging
import time

import zmq

from dronehold import messages
from dronehold.config import Settings
from dronehold.errors import MessageError
from dronehold.messages import Event, MapView, Message, OperatorReply, OperatorRequest, Telemetry
from dronehold.transport.curve import secure_server, stop_authenticator
from dronehold.transport.endpoints import bind
from dronehold.runtime.process import MAX_BATCH, StageRunner

log = logging.getLogger(__name__)

class ApiRunner(StageRunner):
    def __init__(self, name: str, stage, settings: Settings, endpoints: dict[str, str],
                 ctx: zmq.Context | None = None, resuming: bool = False) -> None:
        super().__init__(name, stage, settings, endpoints, ctx, resuming=resuming)
        keys_dir = settings.runtime.curve_keys_dir
        self.router = self.ctx.socket(zmq.ROUTER)
        self.router.setsockopt(zmq.LINGER, 0)
        self.router.setsockopt(zmq.RCVHWM, 1000)
        secure_server(self.ctx, self.router, endpoints["api"], keys_dir, "runtime.api_endpoint")
        bind(self.router, endpoints["api"], "runtime.api_endpoint")
        self.pub = self.ctx.socket(zmq.PUB)
        self.pub.setsockopt(zmq.LINGER, 0)
        self.pub.setsockopt(zmq.SNDHWM, 100)     # a slow operator loses telemetry, not the daemon
        secure_server(self.ctx, self.pub, endpoints["telemetry"], keys_dir, "runtime.telemetry_endpoint")
        bind(self.pub, endpoints["telemetry"], "runtime.telemetry_endpoint")
        self.emergency = self.ctx.socket(zmq.PUSH)
        self.emergency.setsockopt(zmq.LINGER, 0)
        self.emergency.setsockopt(zmq.SNDHWM, 10)
        self.emergency.setsockopt(zmq.IMMEDIATE, 1)    # no link process: nothing queued (the bus copy still goes)
        self.emergency.connect(endpoints["emergency"])
        self.poller.register(self.router, zmq.POLLIN)
        self._urgent.add(self.router)    # an operator's request (an emergency) never waits for the deferred inputs
        self._ident: bytes | None = None
        self._anon = 0
        self.requests = self.bad_requests = self.telemetry_sent = 0

    def drain(self, sock: zmq.Socket, batch: int = MAX_BATCH) -> None:
        if sock is self.router:
            self._requests()
        else:
            super().drain(sock, batch)

    def _reply_error(self, ident: bytes, error: str, request_id: str = "") -> None:
        self.bad_requests += 1
        self.malformed += 1
        reply = OperatorReply(t=time.monotonic(), request_id=request_id, ok=False, error=error)
        self.router.send_multipart([ident, messages.encode(reply)], zmq.NOBLOCK)

    def _requests(self) -> None:
        for _ in range(MAX_BATCH):
            try:
                parts = self.router.recv_multipart(zmq.NOBLOCK)
            except zmq.Again:
                return
            ident = parts[0]
            if len(parts) != 2:
                self._reply_error(ident, f"a request is one frame, got {len(parts) - 1}")
                continue
            try:
                req = messages.decode(parts[1])
            except MessageError as exc:
                self._reply_error(ident, f"malformed request: {exc}")
                continue
            if not isinstance(req, OperatorRequest):
                self._reply_error(ident, f"expected an operator_request, got {req.TYPE}")
                continue
            self.requests += 1
            self.msgs_in += 1
            if not req.request_id:
                self._anon += 1
            req = req.replace(t=time.monotonic(), request_id=req.request_id or f"srv-{self._anon}",
                              client=req.client or ident.hex())
            self._ident = ident
            try:
                self.deliver(req)
            finally:
                self._ident = None

    def deliver(self, msg: Message) -> None:
        if isinstance(msg, Event):
            self._pub(msg)
        super().deliver(msg)

    def _pub(self, msg: Message) -> None:
        try:
            self.pub.send(messages.encode(msg), zmq.NOBLOCK)
            self.telemetry_sent += 1
        except (zmq.Again, MessageError) as exc:
            self._error(f"telemetry not sent: {exc}")

    def route(self, msg: Message) -> None:
        if isinstance(msg, OperatorReply):
            if self._ident is not None:
                self.router.send_multipart([self._ident, messages.encode(msg)], zmq.NOBLOCK)
                self.msgs_out += 1
        elif isinstance(msg, Telemetry):
            self._pub(msg)
        elif isinstance(msg, MapView):       # to the operators, and on the bus for the recorder
            self._pub(msg)
            self.send_bus(msg)
        else:
            if isinstance(msg, OperatorRequest) and msg.action == "emergency":
                try:
                    self.emergency.send(messages.encode(msg), zmq.NOBLOCK)
                except zmq.Again:
                    self._error("emergency: link process not connected; sent on the bus only")
            self.send_bus(msg)

    def heartbeat_info(self) -> dict:
        info = super().heartbeat_info()
        info.update({"requests": self.requests, "bad_requests": self.bad_requests, "telemetry_sent": self.telemetry_sent})
        return info

    def close(self) -> None:
        for s in (self.router, self.pub, self.emergency):
            s.close(0)
        stop_authenticator(self.ctx)
        super().close()

"""The scripting client of the daemon's operator API, and `dronehold status`.

Scripts, the TUI and teleop talk to the daemon through this module only:

    from dronehold.client import Client
    with Client() as c:                     # endpoints from etc/dronehold.toml
        c.call("takeoff")
        c.call("hold", on=True)
        tel = c.next_telemetry(1.0)         # Telemetry | MapView | Event | None

`Client.request(action, timeout_s=1.0, **args)` sends one OperatorRequest as
one frame from a DEALER to the daemon's ROUTER and waits for the
OperatorReply with the same request id; a daemon that is down, a refused
CURVE handshake or a lost reply give a DroneholdError after `timeout_s`,
never a hang (IMMEDIATE: nothing is queued towards a peer that is not
connected). Replies to earlier, timed-out requests are discarded by id.
`AsyncClient` has the same methods as coroutines (zmq.asyncio) for the TUI;
several requests may be in flight at once (an emergency while a take-off
waits): whichever coroutine reads a reply hands it to the one that asked.
tcp endpoints use CURVE when `[runtime] curve_keys_dir` (or `keys_dir=`) is
set; a non-loopback tcp endpoint without keys is refused (ConfigError).
"""

from __future__ import annotations

import argparse
import asyncio
import itertools
import json
import os
import sys
import time
import uuid

import zmq
import zmq.asyncio

from dronehold import config, messages
from dronehold.transport import curve as curve_keys
from dronehold.errors import ConfigError, DroneholdError, MessageError
from dronehold.messages import Event, MapView, OperatorReply, OperatorRequest, Telemetry
from dronehold.transport import endpoints as paths


class _Base:
    def __init__(self, api_endpoint: str | None = None, telemetry_endpoint: str | None = None,
                 settings: config.Settings | None = None, keys_dir: str | None = None,
                 name: str = "", telemetry: bool = True) -> None:
        self.settings = settings if settings is not None else config.load()
        if api_endpoint is None or (telemetry and telemetry_endpoint is None):
            eps = paths.endpoints(self.settings)
            api_endpoint = api_endpoint or eps["api"]
            telemetry_endpoint = telemetry_endpoint or eps["telemetry"]
        self.api_endpoint = paths.check_endpoint(api_endpoint, "api endpoint")
        self.telemetry_endpoint = paths.check_endpoint(telemetry_endpoint, "telemetry endpoint") if telemetry else None
        self.keys_dir = keys_dir if keys_dir is not None else self.settings.runtime.curve_keys_dir
        self.name = name or f"{os.path.basename(sys.argv[0] or 'client')}:{os.getpid()}"
        self._prefix = uuid.uuid4().hex[:8]
        self._seq = itertools.count(1)
        self._ctx = self._make_context()
        self._tel = None
        try:
            self._api = self._socket(zmq.DEALER, self.api_endpoint)
            self._api.setsockopt(zmq.IMMEDIATE, 1)
            self._api.connect(self.api_endpoint)
            if self.telemetry_endpoint:
                self._tel = self._socket(zmq.SUB, self.telemetry_endpoint)
                self._tel.setsockopt(zmq.SUBSCRIBE, b"")
                self._tel.setsockopt(zmq.RCVHWM, 100)
                self._tel.connect(self.telemetry_endpoint)
        except BaseException:
            self._ctx.destroy(linger=0)      # no context left behind for the garbage collector
            self._ctx = None
            raise

    def _make_context(self):
        return zmq.Context()

    def _socket(self, kind: int, endpoint: str):
        sock = self._ctx.socket(kind)
        sock.setsockopt(zmq.LINGER, 0)
        if endpoint.startswith("tcp://"):
            if self.keys_dir:
                curve_keys.apply_client(sock, self.keys_dir)
            elif not paths.is_loopback(endpoint):
                sock.close(0)
                raise ConfigError(f"{endpoint} is a network endpoint: it needs CURVE keys "
                                  f"([runtime] curve_keys_dir, see `dronehold keys`)")
        return sock

    def _new_request(self, action: str, args: dict) -> OperatorRequest:
        seq = next(self._seq)
        return OperatorRequest(t=time.monotonic(), seq=seq, request_id=f"{self._prefix}-{seq}",
                               client=self.name, action=action, args=dict(args))

    @staticmethod
    def _reply(frame: bytes) -> OperatorReply | None:
        """The OperatorReply in a frame from the API socket; None for anything else."""
        try:
            reply = messages.decode(frame)
        except MessageError:
            return None
        return reply if isinstance(reply, OperatorReply) else None

    @classmethod
    def _match(cls, frame: bytes, request_id: str) -> OperatorReply | None:
        reply = cls._reply(frame)
        return reply if reply is not None and reply.request_id == request_id else None

    @staticmethod
    def _telemetry(frame: bytes) -> Telemetry | MapView | Event | None:
        try:
            msg = messages.decode(frame)
        except MessageError:
            return None
        return msg if isinstance(msg, (Telemetry, MapView, Event)) else None

    def _unreachable(self, action: str, timeout_s: float) -> DroneholdError:
        return DroneholdError(f"daemon not reachable at {self.api_endpoint} within {timeout_s:g} s "
                              f"(not running, wrong endpoint or keys refused); request {action!r} not sent")

    def _no_reply(self, action: str, timeout_s: float) -> DroneholdError:
        return DroneholdError(f"no reply to {action!r} from {self.api_endpoint} within {timeout_s:g} s")

    @staticmethod
    def _checked(reply: OperatorReply, action: str) -> dict:
        if not reply.ok:
            raise DroneholdError(f"{action}: refused by the daemon: {reply.error}")
        return reply.result


class Client(_Base):
    """Blocking client. `request` returns the OperatorReply (ok may be False);
    `call` returns its result dict and raises DroneholdError when refused."""

    def request(self, action: str, timeout_s: float = 1.0, **args) -> OperatorReply:
        req = self._new_request(action, args)
        deadline = time.monotonic() + timeout_s
        if not self._api.poll(max(0, int(timeout_s * 1000)), zmq.POLLOUT):
            raise self._unreachable(action, timeout_s)
        try:
            self._api.send(messages.encode(req), zmq.NOBLOCK)
        except zmq.Again:
            raise self._unreachable(action, timeout_s) from None
        while True:
            remaining_ms = int((deadline - time.monotonic()) * 1000)
            if remaining_ms <= 0 or not self._api.poll(remaining_ms, zmq.POLLIN):
                raise self._no_reply(action, timeout_s)
            reply = self._match(self._api.recv(), req.request_id)
            if reply is not None:
                return reply

    def call(self, action: str, timeout_s: float = 1.0, **args) -> dict:
        return self._checked(self.request(action, timeout_s, **args), action)

    def next_telemetry(self, timeout_s: float) -> Telemetry | MapView | Event | None:
        """The next Telemetry, MapView or Event, or None when nothing came within timeout_s."""
        if self._tel is None:
            raise DroneholdError("this client was opened without telemetry")
        deadline = time.monotonic() + timeout_s
        while True:
            remaining_ms = int((deadline - time.monotonic()) * 1000)
            if remaining_ms < 0 or not self._tel.poll(max(remaining_ms, 0), zmq.POLLIN):
                return None
            msg = self._telemetry(self._tel.recv())
            if msg is not None:
                return msg

    def close(self) -> None:
        if self._ctx is not None:
            self._ctx.destroy(linger=0)
            self._ctx = None

    def __enter__(self) -> "Client":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class AsyncClient(_Base):
    """The same API as coroutines, on zmq.asyncio (for the textual TUI).
    Create and use it inside the running event loop; `await close()` in
    on_unmount so no context is left for the garbage collector."""

    READ_SLICE_MS = 20      # a reader holds the socket this long at most, so others see their replies

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self._pending: dict[str, asyncio.Future] = {}     # request id -> the coroutine's reply slot
        self._read_lock = asyncio.Lock()                   # one reader of the API socket at a time

    def _make_context(self):
        return zmq.asyncio.Context()

    async def request(self, action: str, timeout_s: float = 1.0, **args) -> OperatorReply:
        req = self._new_request(action, args)
        deadline = time.monotonic() + timeout_s
        if not await self._api.poll(max(0, int(timeout_s * 1000)), zmq.POLLOUT):
            raise self._unreachable(action, timeout_s)
        pending, read_lock = self._pending, self._read_lock
        waiter = asyncio.get_running_loop().create_future()
        pending[req.request_id] = waiter
        try:
            try:
                await self._api.send(messages.encode(req), zmq.NOBLOCK)
            except zmq.Again:
                raise self._unreachable(action, timeout_s) from None
            while not waiter.done():
                remaining_ms = int((deadline - time.monotonic()) * 1000)
                if remaining_ms <= 0:
                    raise self._no_reply(action, timeout_s)
                async with read_lock:
                    if waiter.done():          # another request's reader delivered ours meanwhile
                        break
                    if await self._api.poll(min(remaining_ms, self.READ_SLICE_MS), zmq.POLLIN):
                        self._deliver(await self._api.recv(), pending)
                await asyncio.sleep(0)         # let a waiter whose reply just came see it
            return waiter.result()
        finally:
            pending.pop(req.request_id, None)

    def _deliver(self, frame: bytes, pending: dict) -> None:
        """Hand a reply to the request waiting for it; one nobody waits for (timed out) is dropped."""
        reply = self._reply(frame)
        waiter = pending.get(reply.request_id) if reply is not None else None
        if waiter is not None and not waiter.done():
            waiter.set_result(reply)

    async def call(self, action: str, timeout_s: float = 1.0, **args) -> dict:
        return self._checked(await self.request(action, timeout_s, **args), action)

    async def next_telemetry(self, timeout_s: float) -> Telemetry | MapView | Event | None:
        if self._tel is None:
            raise DroneholdError("this client was opened without telemetry")
        deadline = time.monotonic() + timeout_s
        while True:
            remaining_ms = int((deadline - time.monotonic()) * 1000)
            if remaining_ms < 0 or not await self._tel.poll(max(remaining_ms, 0), zmq.POLLIN):
                return None
            msg = self._telemetry(await self._tel.recv())
            if msg is not None:
                return msg

    async def close(self) -> None:
        if self._ctx is not None:
            self._ctx.destroy(linger=0)
            self._ctx = None

    async def __aenter__(self) -> "AsyncClient":
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()


# ------------------------------------------------------------------- dronehold status

def format_status(result: dict) -> str:
    """The `status` reply as the lines `dronehold status` prints."""
    lines = [f"mode {result.get('mode', '?')}  flight {result.get('flight_state', '?')}  "
             f"link {'ok' if result.get('link_ok') else 'DOWN'}  battery {result.get('battery_pct', 0)}%  "
             f"vision {result.get('quality', '?')}  map {result.get('map_points', 0)} pts / {result.get('keyframes', 0)} kf"]
    stages = result.get("stages", {})
    if stages:
        lines.append(f"{'stage':<11} {'alive':<5} {'pid':>7} {'cpu%':>6} {'in/s':>8} {'out/s':>8} {'dropped':>8} {'restarts':>8}")
        for name, st in sorted(stages.items()):
            lines.append(f"{name:<11} {('yes' if st.get('alive') else 'NO'):<5} {st.get('pid', 0):>7} "
                         f"{st.get('cpu_pct', 0.0):>6.1f} {st.get('rate_in_hz', 0.0):>8.1f} {st.get('rate_out_hz', 0.0):>8.1f} "
                         f"{st.get('dropped', 0):>8} {st.get('restarts', 0):>8}")
    lat = result.get("latency_ms", {})
    if lat:
        lines.append("latency ms: " + "  ".join(f"{k} {v:.1f}" for k, v in sorted(lat.items())))
    active = result.get("failsafes", [])
    lines.append("failsafes active: " + (", ".join(active) if active else "none"))
    for ev in result.get("last_failsafes", [])[-5:]:
        lines.append(f"  {ev.get('t', 0.0):10.2f} {ev.get('name', '')} {'on' if ev.get('active') else 'off'} {ev.get('text', '')}")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold status", description="Print the daemon's stages, rates, CPU, latency and last failsafes.")
    ap.add_argument("--config", default=None, help="configuration file (default: the shipped configuration)")
    ap.add_argument("--api", default=None, help="API endpoint (default from the configuration)")
    ap.add_argument("--timeout", type=float, default=2.0, help="seconds to wait for the reply")
    ap.add_argument("--json", action="store_true", help="print the raw reply as JSON")
    args = ap.parse_args(argv)
    settings = config.load(args.config)
    with Client(api_endpoint=args.api, settings=settings, telemetry=False, name="dronehold-status") as c:
        result = c.call("status", timeout_s=args.timeout)
    print(json.dumps(result, indent=2, sort_keys=True) if args.json else format_status(result))
    return 0

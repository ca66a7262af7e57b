"""Framing of the stage bus, and the sockets a stage process uses on it.

Every bus frame is `TYPE.encode() + b" " + messages.encode(msg)` as one ZeroMQ
frame: a SUB subscribes to exactly the types it consumes with the prefix
`TYPE + b" "` (the space makes "state " not match "predicted_state "), and a
CONFLATE SUB (latest-only inputs) keeps the whole message because there is
only one part. `pack`/`unpack` are the only code that knows this layout; the
process runtime (`dronehold.runtime.process`), the daemon's proxy and the
recorder use them.

`BusSockets` is one process's view of the bus: a PUB connected to the
daemon's XSUB, one ordinary SUB for the inputs where every message counts
(navdata, commands), and one CONFLATE SUB per latest-only input type
(CONFLATE keeps one message per socket, so each type needs its own); the same
again for a stage's deferred inputs, on SUBs the runner does not poll (they
never wake the process: see `dronehold.stage.Stage.deferred`).
"""

from __future__ import annotations

import zmq

from dronehold import messages
from dronehold.errors import MessageError
from dronehold.messages import Message

# a bounded backlog: a stalled subscriber loses the newest messages beyond
# this (libzmq keeps the oldest) and the loss shows as "dropped" in heartbeats
BUS_HWM = 2000


def topic(cls: type[Message]) -> bytes:
    return cls.TYPE.encode() + b" "


def pack(msg: Message, seq: int | None = None) -> bytes:
    """A message -> one bus frame (`seq` stamped on the way, the message itself unchanged)."""
    return topic(type(msg)) + messages.encode(msg, seq)


def _split(frame: bytes) -> tuple[bytes, bytes]:
    """One bus frame -> (type prefix, payload); MessageError when it has no 'TYPE ' prefix."""
    if not isinstance(frame, (bytes, bytearray, memoryview)):
        raise MessageError("a bus frame is bytes")
    frame = bytes(frame)
    sep = frame.find(b" ")
    if sep <= 0:
        raise MessageError("bus frame without a 'TYPE ' prefix")
    return frame[:sep], frame[sep + 1:]


def _check_prefix(prefix: bytes, type_name: str) -> None:
    if type_name.encode() != prefix:
        raise MessageError(f"bus frame prefix {prefix!r} does not match its {type_name!r} payload")


def unpack(frame: bytes) -> Message:
    """One bus frame -> the message; MessageError for anything malformed,
    including a prefix that disagrees with the encoded type."""
    prefix, payload = _split(frame)
    msg = messages.decode(payload)
    _check_prefix(prefix, msg.TYPE)
    return msg


def unpack_header(frame: bytes) -> tuple[str, float, int, bytes]:
    """One bus frame -> (type, t, seq, payload) without building the message (a
    pass-through stage records the payload as it came); MessageError as `unpack`
    for a malformed frame or a prefix that disagrees with the payload's type."""
    prefix, payload = _split(frame)
    type_name, t, seq = messages.header(payload)
    _check_prefix(prefix, type_name)
    return type_name, t, seq, payload


def bus_socket(ctx: zmq.Context, kind: int, endpoint: str, curve_dir: str) -> zmq.Socket:
    """A socket that connects to the bus: a CURVE client when the bus is tcp and
    keys are configured (the proxy is then a CURVE server and drops anyone else)."""
    sock = ctx.socket(kind)
    sock.setsockopt(zmq.LINGER, 0)
    if curve_dir and endpoint.startswith("tcp://"):
        from dronehold.transport.curve import apply_client   # only tcp buses need keys
        apply_client(sock, curve_dir)
    return sock


class BusSockets:
    """PUB + SUBs of one stage process. `inputs` are the message classes to
    receive; those in `latest_only` get their own CONFLATE SUB. Those in
    `deferred` never wake the stage: they come on SUBs of their own
    (`deferred_subs`, one ordinary SUB for the deferred types where every
    message counts, a CONFLATE one per latest-only deferred type) that the
    runner reads when it runs anyway; `subs` are the ones it polls."""

    def __init__(self, ctx: zmq.Context, bus_sub: str, bus_pub: str,
                 inputs: tuple[type[Message], ...], latest_only: tuple[type[Message], ...] = (),
                 curve_dir: str = "", deferred: tuple[type[Message], ...] = ()) -> None:
        self._curve_dir = curve_dir if bus_pub.startswith("tcp://") else ""
        self._bus_pub = bus_pub
        self.pub = self._socket(ctx, zmq.PUB)
        self.pub.setsockopt(zmq.SNDHWM, BUS_HWM)
        self.pub.connect(bus_sub)
        self.subs: list[zmq.Socket] = []
        self.deferred_subs: list[zmq.Socket] = []
        for later in (False, True):
            into = self.deferred_subs if later else self.subs
            every = [c for c in inputs if c not in latest_only and (c in deferred) == later]
            if every:
                sub = self._socket(ctx, zmq.SUB)
                sub.setsockopt(zmq.RCVHWM, BUS_HWM)
                for c in every:
                    sub.setsockopt(zmq.SUBSCRIBE, topic(c))
                sub.connect(bus_pub)
                into.append(sub)
            for c in inputs:
                if c in latest_only and (c in deferred) == later:
                    sub = self._socket(ctx, zmq.SUB)
                    sub.setsockopt(zmq.CONFLATE, 1)   # before connect: only the newest stays queued
                    sub.setsockopt(zmq.SUBSCRIBE, topic(c))
                    sub.connect(bus_pub)
                    into.append(sub)

    def open_sub(self, ctx: zmq.Context, classes: tuple[type[Message], ...]) -> zmq.Socket:
        """One more SUB for a while (a restarted stage's snapshots); the caller closes it."""
        sub = self._socket(ctx, zmq.SUB)
        sub.setsockopt(zmq.RCVHWM, BUS_HWM)
        for c in classes:
            sub.setsockopt(zmq.SUBSCRIBE, topic(c))
        sub.connect(self._bus_pub)
        return sub

    def _socket(self, ctx: zmq.Context, kind: int) -> zmq.Socket:
        return bus_socket(ctx, kind, self._bus_pub, self._curve_dir)

    def publish(self, msg: Message, seq: int | None = None) -> bool:
        """Send one message (stamped with `seq`); False when it could not be queued (counts as a drop)."""
        try:
            self.pub.send(pack(msg, seq), zmq.NOBLOCK)
            return True
        except zmq.Again:
            return False

    def close(self) -> None:
        for s in [self.pub, *self.subs, *self.deferred_subs]:
            s.close(0)

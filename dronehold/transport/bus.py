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
(CONFLATE keeps one message per socket, so each type needs its own).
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


def pack(msg: Message) -> bytes:
    """A message -> one bus frame."""
    return topic(type(msg)) + messages.encode(msg)


def unpack(frame: bytes) -> Message:
    """One bus frame -> the message; MessageError for anything malformed,
    including a prefix that disagrees with the encoded type."""
    if not isinstance(frame, (bytes, bytearray, memoryview)):
        raise MessageError("a bus frame is bytes")
    frame = bytes(frame)
    sep = frame.find(b" ")
    if sep <= 0:
        raise MessageError("bus frame without a 'TYPE ' prefix")
    msg = messages.decode(frame[sep + 1:])
    if msg.TYPE.encode() != frame[:sep]:
        raise MessageError(f"bus frame prefix {frame[:sep]!r} does not match its {msg.TYPE!r} payload")
    return msg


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
    receive; those in `latest_only` get their own CONFLATE SUB."""

    def __init__(self, ctx: zmq.Context, bus_sub: str, bus_pub: str,
                 inputs: tuple[type[Message], ...], latest_only: tuple[type[Message], ...] = (),
                 curve_dir: str = "") -> None:
        self._curve_dir = curve_dir if bus_pub.startswith("tcp://") else ""
        self._bus_pub = bus_pub
        self.pub = self._socket(ctx, zmq.PUB)
        self.pub.setsockopt(zmq.SNDHWM, BUS_HWM)
        self.pub.connect(bus_sub)
        self.subs: list[zmq.Socket] = []
        every = [c for c in inputs if c not in latest_only]
        if every:
            sub = self._socket(ctx, zmq.SUB)
            sub.setsockopt(zmq.RCVHWM, BUS_HWM)
            for c in every:
                sub.setsockopt(zmq.SUBSCRIBE, topic(c))
            sub.connect(bus_pub)
            self.subs.append(sub)
        for c in inputs:
            if c in latest_only:
                sub = self._socket(ctx, zmq.SUB)
                sub.setsockopt(zmq.CONFLATE, 1)   # before connect: only the newest stays queued
                sub.setsockopt(zmq.SUBSCRIBE, topic(c))
                sub.connect(bus_pub)
                self.subs.append(sub)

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

    def publish(self, msg: Message) -> bool:
        """Send one message; False when it could not be queued (counts as a drop)."""
        try:
            self.pub.send(pack(msg), zmq.NOBLOCK)
            return True
        except zmq.Again:
            return False

    def close(self) -> None:
        for s in [self.pub, *self.subs]:
            s.close(0)

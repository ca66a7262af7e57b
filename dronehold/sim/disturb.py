"""Disturbances sent to a running `dronehold sim`: a push by hand, the camera
covered, navdata or video lost for a while, a change of wind.

Each is one JSON object on a loopback ZeroMQ PULL (`[sim] disturb_endpoint`):

    {"kind": "push", "distance_m": 0.2, "direction_deg": 90}     # 0 = forward (+y), 90 = right (+x)
    {"kind": "occlusion", "seconds": 2.0}
    {"kind": "navdata_dropout", "seconds": 0.5}
    {"kind": "video_dropout", "seconds": 1.0}
    {"kind": "wind", "mean_m_s": [0.4, 0.0], "gust_sigma_m_s": 0.25}

They start at the simulator's current time and use the same `SimDrone` methods
the scenes' scripted disturbances use, so a real-time flight meets exactly what
a lockstep benchmark does. A malformed message is logged and counted, never
raised. `send` is the client side (benchmarks, tests).
"""

from __future__ import annotations

import json
import logging

import zmq

from dronehold.errors import DroneholdError
from dronehold.transport.endpoints import check_local_endpoint

log = logging.getLogger(__name__)

WINDOWS = ("occlusion", "navdata_dropout", "video_dropout")
MAX_PER_ITERATION = 20        # a flood cannot stall the simulator's loop
MAX_WINDOW_S = 60.0


def _number(d: dict, key: str, default: float | None = None, lo: float = -1e9, hi: float = 1e9) -> float:
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not lo <= float(v) <= hi:
        raise ValueError(f"{key!r} must be a number within [{lo:g}, {hi:g}], got {v!r}")
    return float(v)


def apply_disturbance(drone, d: dict) -> str:
    """Apply one disturbance to a SimDrone now; returns a short description. Raises ValueError."""
    if not isinstance(d, dict):
        raise ValueError("a disturbance is a JSON object")
    kind = d.get("kind")
    t = drone.time
    if kind == "push":
        dist = _number(d, "distance_m", lo=0.0, hi=5.0)
        direction = _number(d, "direction_deg", 90.0, -360.0, 360.0)
        drone.push(dist, direction, t)
        return f"push {dist:.2f} m towards {direction:.0f} deg"
    if kind in WINDOWS:
        seconds = _number(d, "seconds", lo=0.0, hi=MAX_WINDOW_S)
        getattr(drone, "occlude" if kind == "occlusion" else kind)(t, t + seconds)
        return f"{kind} for {seconds:.2f} s"
    if kind == "wind":
        mean = d.get("mean_m_s", [0.0, 0.0])
        if not (isinstance(mean, list) and len(mean) == 2):
            raise ValueError("'mean_m_s' must be [x, y]")
        mx, my = (_number({"v": v}, "v", lo=-20.0, hi=20.0) for v in mean)
        sigma = _number(d, "gust_sigma_m_s", 0.0, 0.0, 10.0)
        drone.set_wind((mx, my), sigma)
        return f"wind ({mx:.2f}, {my:.2f}) m/s, gusts sigma {sigma:.2f}"
    raise ValueError(f"unknown disturbance kind {kind!r} (push, wind, {', '.join(WINDOWS)})")


class DisturbInbox:
    """The simulator's side: a PULL socket drained once per loop iteration."""

    def __init__(self, endpoint: str) -> None:
        check_local_endpoint(endpoint, "sim.disturb_endpoint", "only this host may push the simulated drone")
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.PULL)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.RCVHWM, 100)
        try:
            self.sock.bind(endpoint)
        except zmq.ZMQError as exc:
            self.close()
            raise DroneholdError(f"cannot bind the disturbance endpoint {endpoint}: {exc}") from None
        self.applied = 0
        self.rejected = 0

    def apply(self, drone) -> None:
        for _ in range(MAX_PER_ITERATION):
            try:
                raw = self.sock.recv(zmq.NOBLOCK)
            except zmq.Again:
                return
            try:
                what = apply_disturbance(drone, json.loads(raw))
            except (ValueError, UnicodeDecodeError) as exc:     # json.JSONDecodeError is a ValueError
                self.rejected += 1
                log.warning("disturbance rejected: %s", exc)
                continue
            self.applied += 1
            log.info("disturbance at t=%.2f s: %s", drone.time, what)

    def close(self) -> None:
        self.sock.close(0)
        self.ctx.term()


def send(endpoint: str, disturbance: dict, ctx: zmq.Context | None = None) -> None:
    """Send one disturbance to a running simulator (connects, sends, closes)."""
    own = ctx is None
    ctx = ctx or zmq.Context()
    sock = ctx.socket(zmq.PUSH)
    sock.setsockopt(zmq.LINGER, 1000)
    try:
        sock.connect(endpoint)
        sock.send(json.dumps(disturbance).encode())
    finally:
        sock.close()
        if own:
            ctx.term()

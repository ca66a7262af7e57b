"""`dronehold bench latency`: how long a camera frame and a navdata packet take to
become an AT datagram on the wire, in the process runtime against `dronehold sim`.

    dronehold bench latency [--seconds N] [--scene FILE] [--seed S] [--json]

The demo's stack (sim, daemon, one process per stage): take off, initialise the
map, HOLD for N seconds (default 20), land. Over the HOLD:

  frame_to_at_ms     a frame's arrival at the link -> the first AT datagram
                     carrying the command made on its pose (the link's meter,
                     `dronehold.link.latency`, every sample of the window: the
                     link's heartbeat carries them)
  navdata_to_at_ms   navdata arrival -> the AT datagram of the command steered
                     on it (every command)
  hops_ms            the frame's way hop by hop, seen by a passive subscriber
                     on the daemon's bus (each message names its frame: Frame
                     and VisualPose by `t_arrival`, State by `pose_t_arrival`,
                     Command by `frame_t_arrival`; the first of each counts):
                       link_decode  frame arrival -> Frame on the bus (H.264 decode)
                       tracker      Frame -> its VisualPose
                       ekf          VisualPose -> the PredictedState holding it
                       controller   that PredictedState -> the Command on it
                       link_send    Command handed to the link -> its AT datagram (meter)
                       navdata_ekf  navdata arrival -> the PredictedState made from it
                     (the subscriber's own wake-up adds to the hop it ends, and is
                     taken off the next)
  sim_fps            frames the link decoded per second over the window: below
                     25 the simulator was starved and every figure says more about
                     the machine than about dronehold (said on stderr)

p50/p95/p99 each. Process-runtime figures depend on the machine's load: the
load average is printed (stderr) before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import threading
import time

import numpy as np
import zmq

from dronehold import config
from dronehold.app.demo import DemoStack, fly_mission
from dronehold.errors import MessageError
from dronehold.messages import Command, Frame, Heartbeat, Navdata, PredictedState, VisualPose
from dronehold.transport import bus

STARVED_FPS = 25.0
NAVDATA_KEPT = 4000          # navdata arrivals remembered to find a state's source (20 s at 200 Hz)
HOPS = ("link_decode", "tracker", "ekf", "controller", "link_send", "navdata_ekf")


def percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p95": None, "p99": None}
    a = np.asarray(values, float)
    return {f"p{q}": round(float(np.percentile(a, q)), 2) for q in (50, 95, 99)}


class BusWatch:
    """A passive subscriber on the daemon's bus: when each frame's messages pass,
    and the link's heartbeats (latency samples, decoded frames)."""

    TYPES = (Frame, VisualPose, PredictedState, Command, Navdata, Heartbeat)

    def __init__(self, bus_pub: str) -> None:
        self._ctx = zmq.Context.instance()
        self._sub = self._ctx.socket(zmq.SUB)
        self._sub.setsockopt(zmq.LINGER, 0)
        self._sub.setsockopt(zmq.RCVHWM, 100_000)
        for cls in self.TYPES:
            self._sub.setsockopt(zmq.SUBSCRIBE, bus.topic(cls))
        self._sub.connect(bus_pub)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="bench-latency-watch", daemon=True)
        self.measuring = False
        self._hb_seen = 0
        # frame arrival -> when its messages were seen: [frame, pose, state, command]
        self.frames: dict[float, list[float | None]] = {}
        self.navdata: dict[float, float] = {}           # capture time -> arrival
        self.navdata_ekf: list[float] = []
        self._states_seen: set[float] = set()
        self.samples: dict[str, list[float]] = {}
        self.video: list[tuple[float, int]] = []          # (heartbeat t, frames decoded so far)

    def start(self) -> None:
        self._thread.start()

    def _run(self) -> None:
        poller = zmq.Poller()
        poller.register(self._sub, zmq.POLLIN)
        while not self._stop.is_set():
            if not poller.poll(100):
                continue
            while True:
                try:
                    data = self._sub.recv(zmq.NOBLOCK)
                except zmq.Again:
                    break
                seen = time.monotonic()
                try:
                    self._take(bus.unpack(data), seen)
                except MessageError:
                    continue

    def _slot(self, frame_t: float) -> list[float | None] | None:
        if frame_t <= 0:
            return None
        return self.frames.setdefault(frame_t, [None, None, None, None])

    def _take(self, msg, seen: float) -> None:
        if not self.measuring:
            return
        if isinstance(msg, Heartbeat):
            if msg.stage == "link":
                self._hb_seen += 1
                if self._hb_seen > 1:        # the first one carries samples from before the window
                    for key, values in (msg.info.get("latency_samples_ms") or {}).items():
                        self.samples.setdefault(key, []).extend(float(v) for v in values)
                if isinstance(msg.info.get("video_frames"), int):
                    self.video.append((msg.t, msg.info["video_frames"]))
            return
        if isinstance(msg, Navdata):
            self.navdata[msg.t] = msg.t_arrival
            if len(self.navdata) > NAVDATA_KEPT:
                del self.navdata[next(iter(self.navdata))]
            return
        if isinstance(msg, Frame):
            slot, i = self._slot(msg.t_arrival), 0
        elif isinstance(msg, VisualPose):
            slot, i = (self._slot(msg.t_arrival) if msg.quality != "lost" else None), 1
        elif isinstance(msg, PredictedState):
            arrival = self.navdata.get(msg.source_t)
            if arrival is not None and msg.source_t not in self._states_seen:
                self._states_seen.add(msg.source_t)
                self.navdata_ekf.append(1000.0 * (seen - arrival))
            slot, i = self.frames.get(msg.pose_t_arrival), 2
        else:
            slot, i = self.frames.get(msg.frame_t_arrival), 3
        if slot is not None and slot[i] is None:
            slot[i] = seen

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2.0)
        self._sub.close()

    def hops(self) -> dict[str, list[float]]:
        out: dict[str, list[float]] = {k: [] for k in HOPS}
        for arrival, (frame, pose, state, command) in self.frames.items():
            chain = [("link_decode", arrival, frame), ("tracker", frame, pose), ("ekf", pose, state),
                     ("controller", state, command)]
            for name, a, b in chain:
                if a is not None and b is not None:
                    out[name].append(1000.0 * (b - a))
        out["link_send"] = list(self.samples.get("command_to_at", []))
        out["navdata_ekf"] = list(self.navdata_ekf)
        return out

    def sim_fps(self) -> float | None:
        if len(self.video) < 2:
            return None
        (t0, n0), (t1, n1) = self.video[0], self.video[-1]
        return (n1 - n0) / (t1 - t0) if t1 > t0 else None


def measure(settings: config.Settings, config_path: str | None, seconds: float, scene: str | None, seed: int,
            say) -> dict:
    rundir = tempfile.mkdtemp(prefix="dronehold-latency-")
    stack = DemoStack(settings, config_path, scene, seed, ephemeral_ports=True, runtime_dir=rundir)
    with stack.connected("bench-latency", 120.0) as (client, truth):
        watch = BusWatch(stack.endpoints["bus_pub"])
        watch.start()
        started: list[float] = []

        def during_hold(_tel) -> bool:
            if not started:
                started.append(time.monotonic())
                watch.measuring = True
            return time.monotonic() - started[0] >= seconds

        try:
            fly_mission(client, seconds + 5.0, say, truth, during_hold=during_hold, status_every_s=5.0)
        finally:
            watch.measuring = False
            watch.stop()
    hops = watch.hops()
    return {
        "frame_to_at_ms": percentiles(watch.samples.get("frame_to_at", [])),
        "navdata_to_at_ms": percentiles(watch.samples.get("navdata_to_at", [])),
        "hops_ms": {name: percentiles(values) for name, values in hops.items()},
        "sim_fps": None if watch.sim_fps() is None else round(watch.sim_fps(), 1),
    }


def _load() -> str:
    one, five, _ = os.getloadavg()
    return f"load average {one:.2f} (1 min), {five:.2f} (5 min) on {os.cpu_count()} cores"


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold bench latency", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds of HOLD measured (default 20)")
    ap.add_argument("--scene", default=None, help="scene file or shipped scene's name (default the room)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--config", default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    settings = config.load(args.config)

    def say(text: str) -> None:
        print(text, file=sys.stderr if args.json else sys.stdout, flush=True)

    print(f"bench latency: before: {_load()}", file=sys.stderr)
    out = measure(settings, args.config, args.seconds, args.scene, args.seed, say)
    print(f"bench latency: after: {_load()}", file=sys.stderr)
    fps = out["sim_fps"]
    if fps is None or fps < STARVED_FPS:
        print(f"bench latency: the simulator was STARVED ({fps} fps < {STARVED_FPS:g}): these figures measure "
              f"the machine's load, not dronehold", file=sys.stderr)
    if args.json:
        print(json.dumps(out, indent=2))
        return 0
    print(f"{'':<18} {'p50':>8} {'p95':>8} {'p99':>8}   ms")
    rows = [("frame -> AT", out["frame_to_at_ms"]), ("navdata -> AT", out["navdata_to_at_ms"])]
    rows += [(f"  {k}", v) for k, v in out["hops_ms"].items()]
    for name, p in rows:
        print(f"{name:<18} " + " ".join(f"{p[k]:>8.1f}" if p[k] is not None else f"{'-':>8}" for k in ("p50", "p95", "p99")))
    print(f"sim fps            {fps}")
    return 0

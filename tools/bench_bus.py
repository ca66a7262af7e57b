#!/usr/bin/env python3
"""Benchmark of the stage bus: one-way latency of a message through the
daemon's XSUB/XPUB proxy between two processes (ipc), for a small State and a
640x360 Frame, with pack/unpack included. Prints figures; asserts nothing.

    python3 tools/bench_bus.py [--n 2000]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import tempfile
import time

import zmq

from dronehold import config
from dronehold.messages import Frame, State
from dronehold.transport import bus
from dronehold.transport import endpoints as paths
from dronehold.runtime.supervisor import _Proxy


def publisher(eps: dict, n: int, kind: str) -> None:
    ctx = zmq.Context()
    pub = ctx.socket(zmq.PUB)
    pub.connect(eps["bus_sub"])
    time.sleep(1.0)                       # slow joiner
    image = bytes(640 * 360)
    for i in range(n):
        msg = State(t=time.monotonic(), seq=i, x=1.0) if kind == "state" else \
            Frame(t=time.monotonic(), seq=i, width=640, height=360, image=image)
        pub.send(bus.pack(msg))
        time.sleep(0.002)
    time.sleep(0.5)
    ctx.destroy(linger=0)


def run(kind: str, n: int) -> list[float]:
    d = tempfile.mkdtemp(prefix="dronehold-bench-")
    s = config.Settings().replace(runtime={"runtime_dir": d})
    eps = paths.endpoints(s)
    ctx = zmq.Context()
    proxy = _Proxy(ctx, eps, "")
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, bus.topic(State if kind == "state" else Frame))
    sub.connect(eps["bus_pub"])
    p = mp.get_context("spawn").Process(target=publisher, args=(eps, n, kind))
    p.start()
    lat = []
    while len(lat) < n and sub.poll(3000):
        msg = bus.unpack(sub.recv())
        lat.append(1000.0 * (time.monotonic() - msg.t))
    p.join(5)
    proxy.stop()
    ctx.destroy(linger=0)
    return lat


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=2000)
    args = ap.parse_args()
    for kind in ("state", "frame"):
        lat = sorted(run(kind, args.n))
        if not lat:
            print(f"{kind}: nothing received")
            continue
        print(f"{kind:>5}: {len(lat)} msgs, one-way ms  median {statistics.median(lat):.3f}  "
              f"p99 {lat[min(len(lat) - 1, int(0.99 * len(lat)))]:.3f}  max {lat[-1]:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

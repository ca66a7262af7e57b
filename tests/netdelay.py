"""A TCP forwarder that delays every byte by a jittered latency: the link of a
second host when `tc netem` is not available (no sch_netem in the kernel).

    python3 tests/netdelay.py --delay-ms 5 --jitter-ms 2 LISTEN_PORT:TO_HOST:TO_PORT [...]

Each chunk read from one side is written to the other `delay + N(0, jitter)`
milliseconds after it arrived (never before the previous chunk: TCP keeps the
order, so a late chunk holds back the ones behind it, as a delayed link does).
Listens on 127.0.0.1; prints "ready" once every listener is up.
"""

from __future__ import annotations

import argparse
import random
import socket
import threading
import time
from collections import deque


def _pump(src: socket.socket, dst: socket.socket, delay_s: float, jitter_s: float, rng: random.Random) -> None:
    queue: deque[tuple[float, bytes]] = deque()
    ready = threading.Condition()
    done = threading.Event()

    def writer() -> None:
        while True:
            with ready:
                while not queue and not done.is_set():
                    ready.wait()
                if not queue:
                    break
                due, chunk = queue[0]
            wait = due - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            with ready:
                queue.popleft()
            try:
                dst.sendall(chunk)
            except OSError:
                break
        try:
            dst.shutdown(socket.SHUT_WR)
        except OSError:
            pass

    t = threading.Thread(target=writer, daemon=True)
    t.start()
    last_due = 0.0
    try:
        while True:
            chunk = src.recv(65536)
            if not chunk:
                break
            due = max(last_due, time.monotonic() + max(0.0, rng.gauss(delay_s, jitter_s)))
            last_due = due
            with ready:
                queue.append((due, chunk))
                ready.notify()
    except OSError:
        pass
    finally:
        with ready:
            done.set()
            ready.notify()


def _serve(listener: socket.socket, to: tuple[str, int], delay_s: float, jitter_s: float, seed: int) -> None:
    rng = random.Random(seed)
    while True:
        client, _ = listener.accept()
        try:
            upstream = socket.create_connection(to, timeout=5.0)
        except OSError:
            client.close()
            continue
        upstream.settimeout(None)
        for a, b in ((client, upstream), (upstream, client)):
            a.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            threading.Thread(target=_pump, args=(a, b, delay_s, jitter_s, random.Random(rng.random())),
                             daemon=True).start()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--delay-ms", type=float, default=5.0)
    ap.add_argument("--jitter-ms", type=float, default=2.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("routes", nargs="+", metavar="LISTEN_PORT:TO_HOST:TO_PORT")
    args = ap.parse_args(argv)
    threads = []
    for i, route in enumerate(args.routes):
        port, host, to_port = route.split(":")
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", int(port)))
        listener.listen(8)
        t = threading.Thread(target=_serve, args=(listener, (host, int(to_port)), args.delay_ms / 1000.0,
                                                  args.jitter_ms / 1000.0, args.seed + i), daemon=True)
        t.start()
        threads.append(t)
    print("ready", flush=True)
    for t in threads:
        t.join()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

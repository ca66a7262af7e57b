"""Network helpers for the tests that bind real tcp ports."""

from __future__ import annotations

import os
import random
import socket


def consecutive_free_ports(host: str, n: int) -> int:
    """The first of n consecutive tcp ports free on host (a tcp bus uses P, P+1, P+2)."""
    rng = random.Random(os.getpid())
    for _ in range(200):
        base = rng.randrange(20000, 40000)
        socks = []
        try:
            for i in range(n):
                s = socket.socket()
                s.bind((host, base + i))
                socks.append(s)
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError(f"no {n} consecutive free ports on {host}")

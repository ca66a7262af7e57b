#!/usr/bin/env python3
"""Example subscriber: print one line per Telemetry (10 Hz) and every Event
from the daemon's PUB socket, until Ctrl-C.

    python3 tools/watch_telemetry.py [--config FILE] [--events-only]
"""

from __future__ import annotations

import argparse

from dronehold import config
from dronehold.client import Client
from dronehold.messages import Event, Telemetry
from dronehold.app.demo import status_line


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--events-only", action="store_true")
    args = ap.parse_args()
    with Client(settings=config.load(args.config), name="watch_telemetry") as c:
        try:
            while True:
                msg = c.next_telemetry(2.0)
                if msg is None:
                    print("(no telemetry for 2 s: is the daemon running?)")
                elif isinstance(msg, Event):
                    print(f"EVENT {msg.source}/{msg.kind}/{msg.name} {'on' if msg.active else 'off'}: {msg.text}")
                elif isinstance(msg, Telemetry) and not args.events_only:
                    print(status_line(msg))
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

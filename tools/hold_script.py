#!/usr/bin/env python3
"""Example script over the daemon's ZeroMQ API: take off, initialise the map,
HOLD for a while, land — against whatever the daemon flies (the simulator from
`dronehold demo`/`dronehold sim`, or a real drone).

    python3 tools/hold_script.py [--config FILE] [--hold SECONDS] [--api ENDPOINT --telemetry ENDPOINT]

It uses only the public client (`dronehold.client.Client`): `call(action,
**args)` for requests (raises DroneholdError when the daemon refuses or does
not answer) and `next_telemetry(timeout_s)` for the 10 Hz Telemetry/Event
stream. Ctrl-C lands the drone before exiting.
"""

from __future__ import annotations

import argparse
import sys

from dronehold import config
from dronehold.client import Client
from dronehold.errors import DroneholdError
from dronehold.app.demo import fly_mission


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=None)
    ap.add_argument("--hold", type=float, default=10.0, help="seconds of HOLD")
    ap.add_argument("--api", default=None, help="API endpoint (default from the configuration)")
    ap.add_argument("--telemetry", default=None, help="telemetry endpoint (default from the configuration)")
    args = ap.parse_args()
    with Client(args.api, args.telemetry, settings=config.load(args.config), name="hold_script") as c:
        try:
            print("daemon:", c.call("ping", timeout_s=2.0))
            result = fly_mission(c, args.hold)
            print("result:", result)
        except KeyboardInterrupt:
            print("interrupted: landing")
            c.call("land", timeout_s=2.0)
        except DroneholdError as exc:
            print(f"hold_script: {exc}; landing", file=sys.stderr)
            try:
                c.call("land", timeout_s=2.0)
            except DroneholdError:
                pass
            return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

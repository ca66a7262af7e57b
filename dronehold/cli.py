"""The `dronehold` command line: a table of subcommands, each implemented in the
module that owns the concept. A subcommand module exposes `main(argv) -> int`;
it is imported only when used, so `dronehold --help` stays fast and one broken
subsystem cannot stop the others from running.
"""

from __future__ import annotations

import importlib
import sys

from dronehold import __version__, logs
from dronehold.errors import DroneholdError

# name -> (module, one-line help). Keep alphabetical within groups.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    # running
    "demo": ("dronehold.app.demo", "start the simulated drone, the daemon and the TUI together (the first thing to run)"),
    "daemon": ("dronehold.app.daemon", "run the controller daemon: link, tracker, mapper, ekf, controller, api, recorder"),
    "sim": ("dronehold.sim.cli", "run the simulated AR.Drone 2 on 127.0.0.1 (real ports and packet formats)"),
    "tui": ("dronehold.tui.app", "the operator's terminal UI (a client of the daemon)"),
    "teleop": ("dronehold.tui.teleop", "minimal keyboard teleop client"),
    "status": ("dronehold.client", "print the daemon's stages, rates, CPU, latency and last failsafes"),
    # tools
    "config": ("dronehold.config", "validate a configuration file and print the effective settings"),
    "inspect": ("dronehold.link.inspect", "decode a navdata packet file or a PaVE video capture"),
    "replay": ("dronehold.app.replay", "feed a recorded flight back into the pipeline"),
    "log": ("dronehold.recorder.logtool", "summarise, export or plot a recording (info, export --tum/--csv/--foxglove, plot)"),
    "bench": ("dronehold.bench", "benchmarks: ekf, tracker, hold, sim, recorder, tui, link"),
    "vo": ("dronehold.app.vo", "run tracker + mapper offline on an image folder, write a TUM trajectory"),
    "calibrate": ("dronehold.app.calibrate", "chessboard calibration of the front camera"),
    "keys": ("dronehold.transport.curve", "generate CURVE key pairs for network endpoints"),
}


def _usage() -> str:
    width = max(len(n) for n in SUBCOMMANDS)
    lines = [f"dronehold {__version__} — position hold for the Parrot AR.Drone 2", "",
             "usage: dronehold COMMAND [options]   (dronehold COMMAND --help for details)", "", "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in SUBCOMMANDS.items()]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help", "help"):
        print(_usage())
        return 0
    if argv[0] in ("-V", "--version"):
        print(__version__)
        return 0
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"dronehold: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    logs.setup(name)
    module = importlib.import_module(SUBCOMMANDS[name][0])
    try:
        return int(module.main(rest) or 0)
    except DroneholdError as exc:
        print(f"dronehold {name}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    raise SystemExit(main())

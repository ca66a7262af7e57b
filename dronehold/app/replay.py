"""`dronehold replay FILE [--slowdown N | --fast]`: a recorded flight fed back into the pipeline.

--fast runs the lockstep runtime as fast as possible and compares the commands
computed now with the recorded ones (`recorder.replay.replay_lockstep`);
otherwise the daemon runs with the replay link at real time ×
`[application] slowdown_times` (or --slowdown).
"""

from __future__ import annotations

import argparse

from dronehold import config
from dronehold.app.daemon import main as daemon_main
from dronehold.recorder.replay import replay_lockstep
from dronehold.recorder.report import print_mapping


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold replay", description="Feed a recorded flight back into the pipeline.")
    ap.add_argument("file", help="an MCAP recording")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--fast", action="store_true", help="lockstep, as fast as possible (deterministic)")
    g.add_argument("--slowdown", type=float, default=None, help="real time x N (default [application] slowdown_times)")
    ap.add_argument("--config", default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    settings = config.load(args.config)
    if args.fast:
        result = replay_lockstep(args.file, settings, show_progress=not args.json)
        result.pop("_computed")
        print_mapping(result, args.json)
        return 0
    extra = ["--replay", str(args.file)] + (["--slowdown", str(args.slowdown)] if args.slowdown else [])
    return daemon_main((["--config", args.config] if args.config else []) + extra)

"""`dronehold bench recorder [--seconds S] [--json]`: what recording costs and how
fast a recording replays.

Flies the simulated drone in lockstep (take off, the map initialisation of the reference thesis (Škoda 2014),
HOLD) with the recorder stage in the pipeline, then replays the file in lockstep
as fast as possible. Prints: the recorder's CPU per simulated second and per
message, MB per minute of flight, and the replay speed as a multiple of real time.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from dronehold import config
from dronehold.recorder.logtool import summarise
from dronehold.recorder.replay import replay_lockstep
from dronehold.recorder.report import print_mapping
from dronehold.recorder.stage import RecorderStage


def record_flight(settings: config.Settings, path: Path, hold_s: float, seed: int = 1) -> dict:
    from dronehold.bench import hold as bench_hold
    from dronehold.runtime.lockstep import DEFAULT_STAGES

    recorder = RecorderStage(settings, path=path)
    trace = bench_hold.fly(settings, config.SCENES_DIR / "room.toml", bench_hold.PROFILES["calm"], "dronehold",
                           seed, push_m=0.0, push_dir_deg=90.0, duration_s=hold_s,
                           stages=[*DEFAULT_STAGES, recorder])
    recorder.close()           # fly() closed it already; closing twice is harmless
    messages = sum(summarise(path)["messages"].values())
    frames = trace.compute.get("pipeline", {}).get("frames", 0)
    rec_cpu_ms = trace.compute.get("recorder", {}).get("cpu_ms_per_frame", float("nan")) * frames
    return {"sim_s": trace.sim_s, "messages": messages, "recorder_cpu_ms": rec_cpu_ms,
            "file_mb": path.stat().st_size / 1e6}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold bench recorder", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="seconds of HOLD after the initialisation")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--keep", type=Path, default=None, help="keep the recording at this path")
    args = ap.parse_args(argv)
    settings = config.load()
    with tempfile.TemporaryDirectory() as tmp:
        path = args.keep or Path(tmp) / "bench.mcap"
        rec = record_flight(settings, path, args.seconds)
        wall0 = time.perf_counter()
        rep = replay_lockstep(path, settings, show_progress=not args.json)
        rep.pop("_computed")
        replay_wall = time.perf_counter() - wall0
    total_ms = rec["recorder_cpu_ms"]
    out = {
        "flight_s": round(rec["sim_s"], 2),
        "messages_recorded": rec["messages"],
        "file_mb": round(rec["file_mb"], 2),
        "mb_per_minute": round(rec["file_mb"] / rec["sim_s"] * 60.0, 2),
        "recorder_cpu_ms_per_s": round(total_ms / rec["sim_s"], 2),
        "recorder_cpu_us_per_message": round(1000.0 * total_ms / max(1, rec["messages"]), 1),
        "replay_wall_s": round(replay_wall, 2),
        "replay_speed_x_realtime": round(rep["duration_s"] / replay_wall, 2),
        "replay_commands_computed": rep["computed"].get("command", 0),
        "replay_cpu_ms_per_frame": rep["cpu_ms_per_frame"],
    }
    print_mapping(out, args.json)
    return 0

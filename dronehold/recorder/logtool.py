"""`dronehold log info FILE`, `dronehold log export FILE --tum OUT [--truth OUT] [--csv OUT]
[--foxglove OUT.mcap]`, `dronehold log plot FILE --out report.png` and `dronehold log import DIR OUT`.

info: what a recording holds (duration, messages per type and link channel,
rates, metadata, whether it was closed cleanly).
export: the estimated trajectory (EKF `State`, body pose in the world frame) in
TUM format `t tx ty tz qx qy qz qw` for `evo_ape tum gt.txt est.txt -as`; the
simulator's ground truth (`Truth`) the same way when the recording has it (on
the same clock as the States: host monotonic from a daemon run, simulated in
lockstep); a CSV of every State field for spreadsheets; or a Foxglove file
(recorder/foxglove.py: JSON channels with Foxglove's schemas).
plot: the flight report PNG (recorder/plot.py).
import: a real flight recorded with ardrone_autonomy + motion capture (CSV files)
as a recording that `dronehold replay` feeds to the pipeline, the motion capture
as its Truth channel (`dronehold.recorder.flight_import`).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import math
import sys
from collections import Counter
from pathlib import Path

from dronehold import messages as m
from dronehold.geometry import R_world_from_body, quat_from_R
from dronehold.progress import Progress
from dronehold.recorder.report import print_mapping
from dronehold.recorder.mcapfile import RecordingError, read_messages, read_metadata


def summarise(path: str | Path) -> dict:
    p = Path(path)
    types: Counter[str] = Counter()
    channels: Counter[str] = Counter()
    first = last = None
    bad = 0

    def on_bad(_e: Exception) -> None:
        nonlocal bad
        bad += 1

    for msg in read_messages(p, on_bad=on_bad):
        types[msg.TYPE] += 1
        if isinstance(msg, m.LinkBytes):
            channels[msg.channel] += 1
        first = msg.t if first is None else min(first, msg.t)
        last = msg.t if last is None else max(last, msg.t)
    meta = read_metadata(p)
    duration = (last - first) if first is not None else 0.0
    return {
        "file": str(p), "size_mb": round(p.stat().st_size / 1e6, 3),
        "complete": _complete(p),
        "version": meta.get("dronehold", {}).get("version", "?"),
        "duration_s": round(duration, 3),
        "messages": dict(sorted(types.items())),
        "link_channels": dict(sorted(channels.items())),
        "rates_hz": {k: round(v / duration, 1) for k, v in sorted(channels.items())} if duration > 0 else {},
        "undecodable": bad,
        "has_truth": types.get("truth", 0) > 0,
    }


def _complete(p: Path) -> bool:
    """A cleanly closed MCAP ends with the magic bytes after its footer."""
    with open(p, "rb") as f:
        f.seek(0, 2)
        if f.tell() < 16:
            return False
        f.seek(-8, 2)
        return f.read(8) == b"\x89MCAP0\r\n"


def _tum_line(t: float, pos, roll: float, pitch: float, yaw: float) -> str:
    q = quat_from_R(R_world_from_body(roll, pitch, yaw))
    return f"{t:.6f} {pos[0]:.6f} {pos[1]:.6f} {pos[2]:.6f} {q[0]:.9f} {q[1]:.9f} {q[2]:.9f} {q[3]:.9f}"


def export(path: str | Path, tum: str | None = None, truth: str | None = None, csv_out: str | None = None) -> dict:
    states: list[m.State] = []
    truths: list[m.Truth] = []
    for msg in read_messages(path, topics=["state", "truth"]):
        if isinstance(msg, m.Truth):
            truths.append(msg)
        elif type(msg) is m.State:
            states.append(msg)
    if not states and (tum or csv_out):
        raise RecordingError(f"{path}: no EKF states recorded (was the ekf stage running?)")
    written = {}
    if tum:
        with open(tum, "w") as f:
            for s in states:
                f.write(_tum_line(s.t, (s.x, s.y, s.z), math.radians(s.roll_deg), math.radians(s.pitch_deg),
                                  math.radians(s.yaw_deg)) + "\n")
        written["tum"] = (tum, len(states))
    if truth:
        if not truths:
            raise RecordingError(f"{path}: no ground truth in this recording (only simulator runs have it: `dronehold demo`, "
                                 "lockstep benchmarks, or a daemon with [recorder] truth_endpoint = the sim's --truth-endpoint)")
        with open(truth, "w") as f:
            for g in truths:
                f.write(_tum_line(g.t, g.position_m, g.roll, g.pitch, g.yaw) + "\n")
        written["truth"] = (truth, len(truths))
    if csv_out:
        fields = [f.name for f in dataclasses.fields(m.State) if f.name != "covariance"]
        with open(csv_out, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(fields)
            for s in states:
                w.writerow([getattr(s, k) for k in fields])
        written["csv"] = (csv_out, len(states))
    return written


def _import(args) -> int:
    from dronehold import config
    from dronehold.recorder.flight_import import read_flight, write_recording
    flight = read_flight(args.directory)
    if args.t_from > 0.0 or math.isfinite(args.t_to):
        flight = flight.slice(args.t_from, args.t_to)
    print_mapping(write_recording(flight, args.out, config.Settings()), args.json)
    return 0


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold log", description="Summarise or export a recording.")
    sub = ap.add_subparsers(dest="action", required=True)
    i = sub.add_parser("info", help="what a recording holds")
    i.add_argument("file")
    i.add_argument("--json", action="store_true")
    e = sub.add_parser("export", help="write the trajectory as TUM or CSV")
    e.add_argument("file")
    e.add_argument("--tum", help="estimated body trajectory (TUM format)")
    e.add_argument("--truth", help="simulator ground truth (TUM format)")
    e.add_argument("--csv", dest="csv_out", help="every State field as CSV")
    e.add_argument("--foxglove", metavar="OUT.mcap", help="JSON channels with Foxglove's schemas (opens with nothing to set up)")
    e.add_argument("--image-hz", type=float, default=10.0, help="--foxglove: camera images per second at most (0 = none)")
    pl = sub.add_parser("plot", help="the flight report: path, deviation, scale, quality and failsafes")
    pl.add_argument("file")
    pl.add_argument("--out", required=True, metavar="PNG")
    im = sub.add_parser("import", help="a real ardrone_autonomy + motion-capture flight (CSV) as a recording")
    im.add_argument("directory", help="navdata.csv, imu.csv, odometry.csv, optitrack.csv")
    im.add_argument("out", help="the MCAP file to write")
    im.add_argument("--from", dest="t_from", type=float, default=0.0, help="first second of the flight to import")
    im.add_argument("--to", dest="t_to", type=float, default=math.inf, help="last second of the flight to import")
    im.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.action == "import":
        return _import(args)
    if args.action == "info":
        s = summarise(args.file)
        print_mapping(s, args.json)
        return 0
    if args.action == "plot":
        from dronehold.recorder.flight import load_flight
        from dronehold.recorder.plot import flight_report
        flight_report(load_flight(args.file, video=False), args.out)
        print(f"report -> {args.out}")
        return 0
    if not (args.tum or args.truth or args.csv_out or args.foxglove):
        print("dronehold log export: give --tum, --truth, --csv and/or --foxglove", file=sys.stderr)
        return 2
    if args.tum or args.truth or args.csv_out:
        for kind, (out, n) in export(args.file, args.tum, args.truth, args.csv_out).items():
            print(f"{kind}: {n} poses -> {out}")
    if args.foxglove:
        from dronehold.recorder.foxglove import export_foxglove
        with Progress("export") as bar:
            counts = export_foxglove(args.file, args.foxglove, args.image_hz, progress=bar.update)
        print(f"foxglove: {sum(counts.values())} messages on {len(counts)} channels -> {args.foxglove}")
        for topic, n in counts.items():
            print(f"  {topic}: {n}")
    return 0

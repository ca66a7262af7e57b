"""`dronehold bench NAME`: benchmarks that print figures (never timed assertions).

This package is the lab beside the product: every benchmark, the scenario generators
and the synthetic fixtures that benchmarks and tests share. Nothing in the product's
stages imports it; this table dispatches `dronehold bench NAME` to its module."""

from __future__ import annotations

import importlib
import sys

BENCHMARKS: dict[str, tuple[str, str]] = {
    "realism": ("dronehold.bench.realism", "real AR.Drone 2 vs simulated sensor and image statistics"),
    "ekf": ("dronehold.bench.ekf", "EKF accuracy vs ground truth, delay compensation, scale, timing; --real: on a real flight vs mocap"),
    "tracker": ("dronehold.bench.tracker", "tracker ms/frame by step at 1k/5k/20k map points; local BA time"),
    "mapper": ("dronehold.bench.mapper", "keyframe insertion CPU ms by step at 5/10/20 keyframes; longest global-BA tick"),
    "scale": ("dronehold.bench.scale", "metric scale error after map init and GOTO legs vs the truth, per scene"),
    "hold": ("dronehold.bench.hold", "the reference thesis's experiment (Škoda 2014): hold, push, deviation after 20 s, vs baselines"),
    "sim": ("dronehold.bench.sim", "simulator render/encode ms per frame and CPU at 30 fps"),
    "recorder": ("dronehold.bench.recorder", "recording overhead and lockstep replay speed"),
    "tui": ("dronehold.bench.tui", "TUI frames drawn per second under a 10 Hz telemetry feed"),
    "link": ("dronehold.bench.link", "link cost per navdata packet and per video frame at real rates"),
    "chaos": ("dronehold.bench.chaos", "faults at random during a process-runtime HOLD (kills, hangs, dropouts, garbage, floods); soak"),
    "latency": ("dronehold.bench.latency", "process runtime vs dronehold sim: frame / navdata arrival -> AT datagram, p50/p95/p99, per hop"),
    "daemon": ("dronehold.bench.daemon", "process-runtime CPU per stage (from /proc) and msgs/s: landed idle, HOLD, HOLD + TUI"),
    "fuzz": ("dronehold.bench.fuzz", "mutated navdata, PaVE, AT, config dump, messages, API requests: crashes, hangs, rejections"),
}


def main(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: dronehold bench NAME [options]\n\nbenchmarks:")
        for name, (_, text) in BENCHMARKS.items():
            print(f"  {name:<9} {text}")
        return 0
    name = argv[0]
    if name not in BENCHMARKS:
        print(f"dronehold bench: unknown benchmark {name!r} (one of {', '.join(BENCHMARKS)})", file=sys.stderr)
        return 2
    return int(importlib.import_module(BENCHMARKS[name][0]).main(argv[1:]) or 0)

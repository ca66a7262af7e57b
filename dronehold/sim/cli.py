"""`dronehold sim`: a simulated AR.Drone 2 on 127.0.0.1 (see `sim.server`, `sim.core`)."""

from __future__ import annotations

import argparse
import logging
import signal

from dronehold import config
from dronehold.errors import DroneholdError
from dronehold.sim.core import SimDrone
from dronehold.sim.scene import Scene
from dronehold.sim.server import SimServer
from dronehold.sim.sensors import FLIGHT_MINUTES

log = logging.getLogger("dronehold.sim")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dronehold sim", description=(
        "Run a simulated Parrot AR.Drone 2 on real sockets: AT commands, navdata, H.264 video and "
        "config like the real drone. Point `dronehold run` (or any AR.Drone client) at its address."))
    ap.add_argument("--config", default=None, help="dronehold configuration file (ports, camera, video fps)")
    ap.add_argument("--scene", default="room",
                    help="scene file, or the name of a shipped scene: room (default), facade, corridor")
    ap.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    ap.add_argument("--at-port", type=int, default=None, help="UDP port for AT commands (default [drone] at_port, 5556)")
    ap.add_argument("--navdata-port", type=int, default=None, help="UDP navdata port (default 5554)")
    ap.add_argument("--video-port", type=int, default=None, help="TCP video port (default 5555)")
    ap.add_argument("--control-port", type=int, default=None, help="TCP config port (default 5559)")
    ap.add_argument("--seed", type=int, default=0, help="random seed (noise, latencies, gusts)")
    ap.add_argument("--truth-endpoint", default=None, help="publish ground truth (msgpack Truth messages, host monotonic "
                    "clock) on this loopback ZeroMQ PUB endpoint, e.g. tcp://127.0.0.1:5600 (default [sim] truth_endpoint, "
                    "empty = off); the daemon records it with [recorder] truth_endpoint — for benchmarks/recordings only")
    ap.add_argument("--truth-hz", type=float, default=None, help="ground-truth rate (default [sim] truth_hz, 50)")
    ap.add_argument("--truth-file", default="", help="write ground truth to this JSONL file — for benchmarks only")
    ap.add_argument("--disturb-endpoint", default=None, help="take disturbances while flying (a push, occlusion, navdata or "
                    "video dropout, wind: JSON objects, see dronehold.sim.disturb) on this loopback ZeroMQ PULL endpoint "
                    "(default [sim] disturb_endpoint, empty = off)")
    ap.add_argument("--fps", type=int, choices=(15, 30), default=None, help="video frame rate (default [drone] video_fps)")
    ap.add_argument("--seconds", type=float, default=None, help="stop after this many seconds (default: run until Ctrl-C)")
    ap.add_argument("--battery", type=float, default=90.0, help="battery percentage at start")
    ap.add_argument("--flight-minutes", type=float, default=FLIGHT_MINUTES,
                    help=f"minutes of flight on a full battery (default {FLIGHT_MINUTES:g}, the AR.Drone 2's pack; "
                    "a long benchmark flies as on a tethered supply with a larger value)")
    return ap


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    import cv2
    cv2.setNumThreads(1)     # one core for the simulator: the daemon's stages need the others
    settings = config.load(args.config)
    d = settings.drone
    if args.host not in ("127.0.0.1", "localhost", "::1") and not args.host.startswith("127."):
        raise DroneholdError(f"--host {args.host}: the simulator only listens on loopback addresses")
    for name in ("at_port", "navdata_port", "video_port", "control_port"):
        v = getattr(args, name)
        if v is not None and not 0 <= v <= 65535:
            raise DroneholdError(f"--{name.replace('_', '-')} {v} is not a port number")
    if not 0.0 < args.battery <= 100.0:
        raise DroneholdError(f"--battery {args.battery} must be within (0, 100]")
    if not args.flight_minutes > 0.0:
        raise DroneholdError(f"--flight-minutes {args.flight_minutes} must be positive")
    scene_file = config.scene_path(args.scene)
    scene = Scene.load(scene_file)
    drone = SimDrone(scene, settings, seed=args.seed, video_fps=args.fps, battery_pct=args.battery,
                     flight_minutes=args.flight_minutes)
    server = SimServer(drone, args.host,
                       at_port=d.at_port if args.at_port is None else args.at_port,
                       navdata_port=d.navdata_port if args.navdata_port is None else args.navdata_port,
                       video_port=d.video_port if args.video_port is None else args.video_port,
                       control_port=d.control_port if args.control_port is None else args.control_port,
                       truth_endpoint=settings.sim.truth_endpoint if args.truth_endpoint is None else args.truth_endpoint,
                       truth_file=args.truth_file,
                       truth_hz=settings.sim.truth_hz if args.truth_hz is None else args.truth_hz,
                       disturb_endpoint=settings.sim.disturb_endpoint if args.disturb_endpoint is None else args.disturb_endpoint)
    # both only set the stop flag, which `serve` checks every loop iteration (at most ~one render long),
    # so the sockets are closed in the `finally` below instead of a KeyboardInterrupt landing anywhere
    for signum in (signal.SIGTERM, signal.SIGINT):
        signal.signal(signum, lambda *_: server.stop())
    p = server.ports
    print(f"dronehold sim: scene {scene.name!r} ({scene_file}), seed {args.seed}; listening on {args.host}: "
          f"AT udp/{p['at']}, navdata udp/{p['navdata']}, video tcp/{p['video']}, config tcp/{p['control']}",
          flush=True)
    try:
        server.serve(args.seconds)
    except KeyboardInterrupt:
        pass
    finally:
        c, dc = server.counters, drone.counters
        server.close()
        log.info("stopped at t=%.1f s: %d AT datagrams (%d bad, %d bad commands), %d navdata sent, "
                 "%d video records sent, %d dropped for slow clients, %d frames skipped to keep real time",
                 drone.time, c.at_datagrams, dc.bad_datagrams, dc.bad_commands, c.navdata_sent,
                 c.video_records_sent, c.video_records_dropped, dc.video_skipped_late)
    return 0

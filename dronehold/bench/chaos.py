"""`dronehold bench chaos`: faults on purpose while the daemon holds the simulated drone.

    dronehold bench chaos [--minutes N] [--seed S] [--faults all|none|kill,stop,...]
                          [--every A-B] [--scene FILE] [--json]

The process runtime against `dronehold sim` (the demo's stack: sim, daemon, one
process per stage): take off, initialise the map, HOLD, and then every A–B
seconds (default 15–30) one fault drawn at random:

    kill      SIGKILL of a random stage process (the supervisor restarts it)
    stop      SIGSTOP of a random stage for 2 s, then SIGCONT (a hung process)
    video     the simulator's video stalled for 1 s
    navdata   the simulator's navdata dropped for 0.5 s
    garbage   a burst of 200 garbage datagrams into the link's navdata socket
    flood     an API client sending 2000 requests as fast as it can

Through it all: the true deviation from where the drone was when HOLD began (the
simulator's truth, never the estimate), the time from each fault's end to HOLD
again (mode HOLD, vision good, no failsafe), and per minute the daemon's resident
memory and open file descriptors (from /proc, summed over the supervisor and its
stages). `--faults none` is a soak. The figures that the targets name are in
`--json` (`faults`, `max_deviation_m`, `median_recovery_s`, `worst_recovery_s`,
`hold_resumed_all`, `rss_growth_pct`, `fd_growth`, `crashes`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import signal
import socket
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import zmq

from dronehold import config, messages
from dronehold.app.demo import DemoStack, Truth, fly_mission, free_port
from dronehold.client import Client
from dronehold.errors import DroneholdError
from dronehold.sim import disturb
from dronehold.sim.sensors import FLIGHT_MINUTES

FAULTS = ("kill", "stop", "video", "navdata", "garbage", "flood")
PIPELINE = ("link", "tracker", "mapper", "ekf", "controller")
KILLABLE = PIPELINE + ("api", "recorder")
STOP_S = 2.0
VIDEO_STALL_S = 1.0
NAVDATA_DROP_S = 0.5
GARBAGE_DATAGRAMS = 200
FLOOD_REQUESTS = 2000
RECOVERY_LIMIT_S = 30.0      # a fault not recovered from by then counts as not resumed


@dataclass
class Fault:
    kind: str
    target: str
    t_start: float
    t_end: float
    recovered_at: float | None = None
    max_deviation_m: float = 0.0

    def to_dict(self) -> dict:
        rec = None if self.recovered_at is None else round(self.recovered_at - self.t_end, 2)
        return {"kind": self.kind, "target": self.target, "recovery_s": rec,
                "max_deviation_m": round(self.max_deviation_m, 3)}


@dataclass
class Sample:
    minute: int
    rss_mb: float
    fds: int
    processes: int


@dataclass
class Chaos:
    stack: DemoStack
    client: Client
    truth: Truth
    disturb_endpoint: str
    rng: random.Random
    kinds: tuple[str, ...]
    every_s: tuple[float, float]
    say: callable = print
    faults: list[Fault] = field(default_factory=list)
    samples: list[Sample] = field(default_factory=list)
    deviations: list[float] = field(default_factory=list)
    p0: list[float] | None = None
    t_hold: float = 0.0
    next_fault: float = 0.0
    pending_cont: tuple[int, float] | None = None
    kills: int = 0
    _ctx: zmq.Context = field(default_factory=zmq.Context)

    # ---------------------------------------------------------- process facts

    def stage_pids(self) -> dict[str, int]:
        try:
            stages = self.client.call("status", timeout_s=2.0).get("stages", {})
        except DroneholdError:
            return {}
        return {name: int(s["pid"]) for name, s in stages.items() if s.get("alive") and s.get("pid")}

    def tree(self) -> list[int]:
        pids = [self.stack.daemon.pid] if self.stack.daemon is not None else []
        todo = list(pids)
        while todo:
            p = todo.pop()
            for task in Path(f"/proc/{p}/task").glob("*"):
                try:
                    kids = [int(k) for k in (task / "children").read_text().split()]
                except OSError:
                    continue
                pids += kids
                todo += kids
        return pids

    def sample(self, minute: int) -> None:
        rss = 0.0
        fds = 0
        pids = self.tree()
        for p in pids:
            try:
                for line in Path(f"/proc/{p}/status").read_text().splitlines():
                    if line.startswith("VmRSS:"):
                        rss += int(line.split()[1]) / 1024.0
                fds += len(os.listdir(f"/proc/{p}/fd"))
            except OSError:
                continue
        self.samples.append(Sample(minute, round(rss, 1), fds, len(pids)))
        self.say(f"  minute {minute}: daemon RSS {rss:.0f} MB, {fds} fds, {len(pids)} processes")

    # ---------------------------------------------------------- faults

    def inject(self, now: float) -> Fault:
        kind = self.rng.choice(self.kinds)
        if kind in ("kill", "stop"):
            pids = self.stage_pids()
            names = [n for n in (KILLABLE if kind == "kill" else PIPELINE) if n in pids]
            if not names:
                kind, names = "video", []
            else:
                name = self.rng.choice(names)
                if kind == "kill":
                    os.kill(pids[name], signal.SIGKILL)
                    self.kills += 1
                    return Fault(kind, name, now, now)
                os.kill(pids[name], signal.SIGSTOP)
                self.pending_cont = (pids[name], now + STOP_S)
                return Fault(kind, name, now, now + STOP_S)
        if kind == "video":
            disturb.send(self.disturb_endpoint, {"kind": "video_dropout", "seconds": VIDEO_STALL_S}, self._ctx)
            return Fault(kind, "sim", now, now + VIDEO_STALL_S)
        if kind == "navdata":
            disturb.send(self.disturb_endpoint, {"kind": "navdata_dropout", "seconds": NAVDATA_DROP_S}, self._ctx)
            return Fault(kind, "sim", now, now + NAVDATA_DROP_S)
        if kind == "garbage":
            port = self.link_navdata_port()
            sent = 0
            if port:
                with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
                    for _ in range(GARBAGE_DATAGRAMS):
                        s.sendto(self.rng.randbytes(self.rng.randint(1, 600)), ("127.0.0.1", port))
                        sent += 1
            return Fault(kind, f"udp/{port} x{sent}", now, time.monotonic())
        # flood: one DEALER, requests as fast as the socket takes them, replies read after
        sock = self._ctx.socket(zmq.DEALER)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.SNDHWM, FLOOD_REQUESTS)
        sock.connect(self.stack.endpoints["api"])
        for i in range(FLOOD_REQUESTS):
            req = messages.OperatorRequest(t=time.monotonic(), action="ping", request_id=f"flood-{i}")
            try:
                sock.send(messages.encode(req) if i % 4 else self.rng.randbytes(40), zmq.NOBLOCK)
            except zmq.Again:
                break
        sock.close(0)
        return Fault(kind, "api", now, time.monotonic())

    def link_navdata_port(self) -> int:
        """The link process's UDP port that navdata arrives on (from /proc: its sockets' inodes)."""
        pid = self.stage_pids().get("link")
        if not pid:
            return 0
        inodes = set()
        for fd in Path(f"/proc/{pid}/fd").glob("*"):
            try:
                target = os.readlink(fd)
            except OSError:
                continue
            if target.startswith("socket:["):
                inodes.add(target[8:-1])
        nav_port = self.stack.ports["navdata"]
        for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
            cols = line.split()
            local, remote, inode = cols[1], cols[2], cols[9]
            if inode in inodes and int(remote.split(":")[1], 16) in (nav_port, 0):
                port = int(local.split(":")[1], 16)
                if port not in (self.stack.ports["at"],):
                    return port
        return 0

    # ---------------------------------------------------------- the hold

    def during_hold(self, tel: messages.Telemetry) -> None:
        now = time.monotonic()
        if self.p0 is None:
            self.t_hold = now
            self.next_fault = now + self.rng.uniform(*self.every_s)
            tr = self.truth.poll()
            self.p0 = [tr["x"], tr["y"]] if tr else None
            self.sample(0)
        tr = self.truth.poll()
        if tr is not None and self.p0 is not None:
            dev = math.dist(self.p0, (tr["x"], tr["y"]))
            self.deviations.append(dev)
            for f in self.faults:
                if f.recovered_at is None:
                    f.max_deviation_m = max(f.max_deviation_m, dev)
        if self.pending_cont is not None and now >= self.pending_cont[1]:
            try:
                os.kill(self.pending_cont[0], signal.SIGCONT)
            except ProcessLookupError:
                pass
            self.pending_cont = None
        good = tel.mode == "HOLD" and tel.quality == "good" and not tel.failsafes
        for f in self.faults:
            if f.recovered_at is None and now >= f.t_end and good:
                f.recovered_at = now
        minute = int((now - self.t_hold) // 60)
        if minute > self.samples[-1].minute:
            self.sample(minute)
        if self.kinds and now >= self.next_fault and self.pending_cont is None:
            f = self.inject(now)
            self.faults.append(f)
            self.say(f"  fault {len(self.faults)}: {f.kind} {f.target}")
            self.next_fault = now + self.rng.uniform(*self.every_s)

    def figures(self, restarts: int, daemon_alive: bool) -> dict:
        rec = [f.recovered_at - f.t_end for f in self.faults if f.recovered_at is not None
               and f.recovered_at - f.t_end <= RECOVERY_LIMIT_S]
        first, last = (self.samples[1] if len(self.samples) > 1 else self.samples[0]), self.samples[-1]
        return {
            "faults": len(self.faults),
            "max_deviation_m": round(max(self.deviations, default=float("nan")), 3),
            "rms_deviation_m": round(math.sqrt(sum(d * d for d in self.deviations) / max(1, len(self.deviations))), 3),
            "median_recovery_s": round(statistics.median(rec), 2) if rec else None,
            "worst_recovery_s": round(max(rec), 2) if rec else None,
            "hold_resumed_all": len(rec) == len(self.faults),
            "rss_growth_pct": round(100.0 * (last.rss_mb - first.rss_mb) / first.rss_mb, 1) if first.rss_mb else None,
            "fd_growth": last.fds - first.fds,
            "crashes": (0 if daemon_alive else 1) + max(0, restarts - self.kills),
            "per_fault": [f.to_dict() for f in self.faults],
            "per_minute": [s.__dict__ for s in self.samples],
        }


def _parse_every(text: str) -> tuple[float, float]:
    lo, _, hi = text.partition("-")
    a, b = float(lo), float(hi or lo)
    if not 0 < a <= b:
        raise DroneholdError(f"--every {text!r}: expected A-B seconds with 0 < A <= B")
    return a, b


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold bench chaos", description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=10.0, help="minutes of HOLD under faults (default 10)")
    ap.add_argument("--seed", type=int, default=1, help="seed of the fault schedule and the simulator")
    ap.add_argument("--faults", default="all", help="all, none (a soak) or a comma list of " + ",".join(FAULTS))
    ap.add_argument("--every", default="15-30", help="seconds between faults, A-B (default 15-30)")
    ap.add_argument("--scene", default=None, help="scene file (default the room)")
    ap.add_argument("--config", default=None)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    kinds = FAULTS if args.faults == "all" else () if args.faults == "none" else tuple(args.faults.split(","))
    bad = [k for k in kinds if k not in FAULTS]
    if bad:
        raise DroneholdError(f"--faults: unknown fault {bad[0]!r} (one of {', '.join(FAULTS)}, all, none)")
    settings = config.load(args.config)
    say = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else (lambda s: print(s, flush=True))
    rundir = tempfile.mkdtemp(prefix="dronehold-chaos-")
    ep = f"tcp://127.0.0.1:{free_port()}"
    # a real pack lasts about 12 minutes: a longer run flies as on a tethered supply (its battery would land it)
    flight_minutes = max(FLIGHT_MINUTES, 2.0 * args.minutes + 5.0)
    stack = DemoStack(settings, args.config, args.scene, args.seed, ephemeral_ports=True, runtime_dir=rundir,
                      sim_args=["--disturb-endpoint", ep, "--flight-minutes", f"{flight_minutes:g}"])
    with stack.connected("bench-chaos", 120.0) as (client, truth):
        chaos = Chaos(stack, client, truth, ep, random.Random(args.seed), kinds, _parse_every(args.every), say)
        mission = fly_mission(client, args.minutes * 60.0, say, truth, during_hold=chaos.during_hold,
                              status_every_s=10.0)
        stages = client.call("status", timeout_s=3.0).get("stages", {})
        restarts = sum(int(s.get("restarts", 0)) for s in stages.values())
        out = chaos.figures(restarts, stack.daemon is not None and stack.daemon.poll() is None)
        out.update(minutes=args.minutes, seed=args.seed, fault_kinds=list(kinds),
                   mode_at_end=mission.get("mode_at_end"), landed=mission.get("landed"),
                   truth_rms_m=mission.get("truth_rms_m"))
    if args.json:
        print(json.dumps(out, indent=2))
    else:
        for k, v in out.items():
            if k not in ("per_fault", "per_minute"):
                print(f"{k:<20} {v}")
        for i, f in enumerate(out["per_fault"], 1):
            print(f"  fault {i:>3} {f['kind']:<8} {f['target']:<14} back in HOLD after {f['recovery_s']} s, "
                  f"max deviation {f['max_deviation_m']:.3f} m")
    return 0

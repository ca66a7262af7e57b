#!/usr/bin/env python3
"""A long HOLD on the simulated drone in the process runtime, with the figures
nobody gets from a short flight: does the true position stay bounded, how
many cores does the whole daemon use (per stage), and what are the
packet-arrival -> command latencies over the run.

    python3 tools/long_hold.py [--hold 300] [--seed 1] [--scene FILE] [--config FILE]
                               [--set section.key=value ...] [--fps 30]

It starts `dronehold sim` + `dronehold daemon` as `dronehold demo` does
(`dronehold.app.demo.DemoStack`, ephemeral ports and a private runtime
directory, so it runs next to other flights), flies `fly_mission` (take off,
initialise the map, HOLD, land) and samples during the HOLD:

- ground truth from the simulator's truth endpoint (never fed to the
  pipeline): horizontal distance of the true position from where it was when
  HOLD began, per minute (max) and over the whole hold, and the true altitude
  change. "Bounded" = the last minute's max is not above the first's by more
  than 0.5 m (a diverging hold grows without end);
- CPU from /proc (utime + stime of the daemon's process tree, the supervisor
  and every stage process, mapped to stage names by the pids in `status`):
  CPU seconds over the hold / wall seconds of the hold = cores used;
- latency p50/p99 (the link's meter, over its newest 600 samples) every
  minute: frame -> command handed to the link, frame -> AT datagram sent,
  navdata -> AT sent;
- the video frame rate the link actually decoded, and the load average.

`--set` passes settings to the daemon (e.g. `--set control.command_on_vision=false
--set link.send_early=false` measures the scheduled-only command path). Exit
code 0 when the flight completed (whatever the figures), 1 on an error.
Not part of the test suite: a 5-minute hold takes about 7 minutes of wall time.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from dronehold import config  # noqa: E402
from dronehold.client import Client  # noqa: E402
from dronehold.errors import DroneholdError  # noqa: E402
from dronehold.messages import Telemetry  # noqa: E402
from dronehold.app.demo import DemoStack, Truth, fly_mission  # noqa: E402

CLK_TCK = os.sysconf("SC_CLK_TCK")
LATENCY_KEYS = ("frame_to_command", "frame_to_at", "navdata_to_at")
BOUNDED_GROWTH_M = 0.5      # last minute's max drift above the first minute's by more: diverging


def proc_cpu_s(pid: int) -> float | None:
    """utime + stime of one process (all its threads), seconds; None if it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK     # fields 14, 15 of stat(5)


def descendants(root: int) -> list[int]:
    """root and every process below it (from the ppid field of /proc/*/stat)."""
    children: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(d.name))
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        todo += children.get(pid, [])
    return out


class CpuSampler:
    """CPU seconds per process of the daemon's tree between `start()` and `stop()`."""

    def __init__(self, daemon_pid: int, sim_pid: int) -> None:
        self.daemon_pid = daemon_pid
        self.sim_pid = sim_pid
        self.t0 = self.t1 = 0.0
        self.cpu0: dict[int, float] = {}
        self.cpu1: dict[int, float] = {}

    def _snapshot(self) -> dict[int, float]:
        snap = {pid: c for pid in descendants(self.daemon_pid) if (c := proc_cpu_s(pid)) is not None}
        sim = proc_cpu_s(self.sim_pid)
        if sim is not None:
            snap[-1] = sim           # the simulator, outside the daemon
        return snap

    def start(self) -> None:
        self.t0, self.cpu0 = time.monotonic(), self._snapshot()

    def stop(self) -> None:
        self.t1, self.cpu1 = time.monotonic(), self._snapshot()

    def per_process(self) -> dict[int, float]:
        """CPU seconds used in the window; a process started inside it counts from 0."""
        return {pid: c - self.cpu0.get(pid, 0.0) for pid, c in self.cpu1.items()}


class HoldWatch:
    """What `fly_mission` hands us during the HOLD: truth drift, latency samples."""

    def __init__(self, client: Client, truth: Truth) -> None:
        self.client = client
        self.truth = truth
        self.t0: float | None = None
        self.p0: tuple[float, float, float] | None = None
        self.minute_max: list[float] = []
        self.z_change_max = 0.0
        self.samples = 0
        self.modes: dict[str, int] = {}
        self.quality: dict[str, int] = {}
        self.failsafes: set[str] = set()
        self.latency_by_minute: list[dict] = []
        self.frames_by_minute: list[float] = []
        self._next_status = 0.0
        self._video0: tuple[float, int] | None = None

    def _status(self, now: float) -> None:
        try:
            st = self.client.call("status", timeout_s=2.0)
        except DroneholdError:
            return
        lat = st.get("latency_ms", {})
        link = st.get("stages", {}).get("link", {}).get("info", {})
        frames = int(link.get("video_frames", 0))
        if self._video0 is not None and now > self._video0[0]:
            self.frames_by_minute.append((frames - self._video0[1]) / (now - self._video0[0]))
        self._video0 = (now, frames)
        if lat:
            self.latency_by_minute.append({k: v for k, v in lat.items()})

    def __call__(self, tel: Telemetry) -> None:
        now = time.monotonic()
        if self.t0 is None:
            self.t0 = now
            self._next_status = now
        tr = self.truth.poll()
        if tr is not None:
            p = (tr["x"], tr["y"], tr["z"])
            if self.p0 is None:
                self.p0 = p
            minute = int((now - self.t0) // 60.0)
            while len(self.minute_max) <= minute:
                self.minute_max.append(0.0)
            d = math.dist(self.p0[:2], p[:2])
            self.minute_max[minute] = max(self.minute_max[minute], d)
            self.z_change_max = max(self.z_change_max, abs(p[2] - self.p0[2]))
            self.samples += 1
        self.modes[tel.mode] = self.modes.get(tel.mode, 0) + 1
        self.quality[tel.quality] = self.quality.get(tel.quality, 0) + 1
        self.failsafes |= set(tel.failsafes)
        if now >= self._next_status:
            self._next_status = now + 60.0
            self._status(now)


def _pct(values: dict[str, int]) -> str:
    n = max(1, sum(values.values()))
    return ", ".join(f"{k} {100.0 * v / n:.0f}%" for k, v in sorted(values.items(), key=lambda kv: -kv[1]))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--hold", type=float, default=300.0, help="seconds of HOLD (default 300)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scene", default=None)
    ap.add_argument("--config", default=None)
    ap.add_argument("--fps", type=int, default=0, help="simulator frame rate (default: the sim's own, 30)")
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="a daemon setting (repeatable)")
    args = ap.parse_args(argv)
    try:
        settings = config.load(args.config)
    except DroneholdError as exc:
        print(f"long_hold: {exc}", file=sys.stderr)
        return 1
    rt = tempfile.mkdtemp(prefix="dronehold-longhold-")
    sets = ["recorder.directory=\"" + rt + "/recordings\"", *args.set]
    stack = DemoStack(settings, args.config, args.scene, args.seed, ephemeral_ports=True, runtime_dir=rt,
                      extra_sets=sets, sim_args=["--fps", str(args.fps)] if args.fps else None)
    print(f"long_hold: hold {args.hold:.0f} s, seed {args.seed}, settings {args.set or 'defaults'}; "
          f"logs in {rt}; load average {os.getloadavg()[0]:.2f}", flush=True)
    client = truth = None
    load0 = os.getloadavg()
    try:
        stack.start()
        client = Client(settings=stack.settings, name="long_hold")
        truth = Truth(stack.truth_endpoint)
        stack.wait_ready(client, 90.0)
        cpu = CpuSampler(stack.daemon.pid, stack.sim.pid)
        watch = HoldWatch(client, truth)
        pids: dict[int, str] = {}

        def during_hold(tel: Telemetry) -> None:
            if watch.t0 is None:
                cpu.start()
                try:
                    st = client.call("status", timeout_s=2.0)
                    pids.update({int(v.get("pid", 0)): name for name, v in st.get("stages", {}).items()})
                except DroneholdError:
                    pass
            watch(tel)
            if watch.t0 is not None and time.monotonic() - watch.t0 >= args.hold - 1.0 and not cpu.t1:
                cpu.stop()
                watch._status(time.monotonic())

        res = fly_mission(client, args.hold, lambda s: print(s, flush=True), truth, during_hold=during_hold,
                          status_every_s=30.0)
        if not cpu.t1:
            cpu.stop()
        st = client.call("status", timeout_s=2.0)
        restarts = {n: v.get("restarts", 0) for n, v in st.get("stages", {}).items() if v.get("restarts")}
    except DroneholdError as exc:
        print(f"long_hold: {exc}", file=sys.stderr)
        return 1
    finally:
        if client is not None:
            client.close()
        if truth is not None:
            truth.close()
        stack.stop()
    load1 = os.getloadavg()

    wall = cpu.t1 - cpu.t0
    used = cpu.per_process()
    sim_s = used.pop(-1, 0.0)
    daemon_pid = stack.daemon.pid
    by_name: dict[str, float] = {}
    for pid, c in used.items():
        name = "supervisor" if pid == daemon_pid else pids.get(pid, "other")   # other: e.g. multiprocessing's resource tracker
        by_name[name] = by_name.get(name, 0.0) + c
    total = sum(by_name.values())
    print("\n=== long hold figures ===")
    print(f"hold {wall:.0f} s wall; load average {load0[0]:.2f} at the start, {load1[0]:.2f} (1 min) / "
          f"{load1[1]:.2f} (5 min) at the end; {os.cpu_count()} cores")
    print("mission: " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in res.items()))
    print("true horizontal drift from the HOLD start, max per minute (m): "
          + " ".join(f"{m:.3f}" for m in watch.minute_max) + f"  ({watch.samples} truth samples)")
    if watch.minute_max:
        overall = max(watch.minute_max)
        bounded = len(watch.minute_max) < 2 or watch.minute_max[-1] <= watch.minute_max[0] + BOUNDED_GROWTH_M
        print(f"  max {overall:.3f} m over the hold, true altitude change max {watch.z_change_max:.3f} m: "
              f"{'bounded' if bounded else 'DIVERGING'}")
    print(f"modes seen: {_pct(watch.modes)}; vision: {_pct(watch.quality)}; "
          f"failsafes seen: {sorted(watch.failsafes) or 'none'}; restarts: {restarts or 'none'}")
    if watch.frames_by_minute:
        print("video frames decoded per second, per minute: " + " ".join(f"{f:.1f}" for f in watch.frames_by_minute))
    print(f"daemon CPU over the hold: {total:.1f} CPU s = {total / wall:.2f} cores "
          f"(simulator, not the daemon: {sim_s / wall:.2f} cores)")
    for name, c in sorted(by_name.items(), key=lambda kv: -kv[1]):
        print(f"  {name:<12} {c:7.1f} CPU s  {c / wall:5.2f} cores")
    for i, lat in enumerate(watch.latency_by_minute):
        parts = [f"{k} p50 {lat[k + '_p50']:.1f} p99 {lat[k + '_p99']:.1f}" for k in LATENCY_KEYS if k + "_p50" in lat]
        print(f"latency ms at sample {i} (newest 600 per figure): " + "; ".join(parts))
    shutil.rmtree(rt, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

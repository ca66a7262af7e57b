#!/usr/bin/env python3
"""A long HOLD on the simulated drone in the process runtime, with the figures
nobody gets from a short flight: does the true position stay bounded, how
many cores does the whole daemon use (per stage), and what are the
packet-arrival -> command latencies over the run.

    python3 tools/long_hold.py [--hold 300] [--seed 1] [--scene FILE] [--config FILE]
                               [--set section.key=value ...] [--fps 30]
                               [--kill-every S [--kill STAGE,STAGE,...]]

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

`--kill-every S` sends SIGKILL to one stage process every S seconds of HOLD
(the stages of `--kill` in turn, default the five pipeline stages), as a crash
would: the supervisor restarts it and it resumes (docs/restart.md). For each
kill it prints the true deviation from the HOLD start in the S seconds that
follow, how long until telemetry showed HOLD with vision good again, whether
the hold point stayed, and the stage's resume Event.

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
import signal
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
from dronehold.bench.proccpu import proc_cpu_s, tree_cpu_s  # noqa: E402

LATENCY_KEYS = ("frame_to_command", "frame_to_at", "navdata_to_at")
REANCHORING = ("map_changed", "vision_reanchor", "self_anchor", "anchor_rejected")   # EKF events a resume must not cause
BOUNDED_GROWTH_M = 0.5      # last minute's max drift above the first minute's by more: diverging


class CpuSampler:
    """CPU seconds per process of the daemon's tree between `start()` and `stop()`."""

    def __init__(self, daemon_pid: int, sim_pid: int) -> None:
        self.daemon_pid = daemon_pid
        self.sim_pid = sim_pid
        self.t0 = self.t1 = 0.0
        self.cpu0: dict[int, float] = {}
        self.cpu1: dict[int, float] = {}

    def _snapshot(self) -> dict[int, float]:
        snap = tree_cpu_s(self.daemon_pid)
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


class Killer:
    """SIGKILL one stage every `every_s` of HOLD (in turn), and what followed each kill:
    `back_s` until telemetry shows the restarted process alive, HOLD, the filter's vision
    good and no failsafe; whether the hold point stayed; `jump_m`, how much the estimate's
    offset from the truth changed across the kill (a re-anchoring moves it)."""

    def __init__(self, client: Client, truth: Truth, every_s: float, stages: list[str],
                 rounds: int = 1000, give_up_s: float = 10.0) -> None:
        self.client, self.truth, self.every_s, self.stages = client, truth, every_s, stages
        self.max_kills = rounds * len(stages)
        self.give_up_s = give_up_s          # the next kill waits this long at most for the last one's recovery
        self.t0: float | None = None
        self.p0: tuple[float, float] | None = None
        self.kills: list[dict] = []
        self._tel: Telemetry | None = None

    def _offset(self, tel: Telemetry) -> tuple[float, float] | None:
        tr = self.truth.poll()
        if tr is None or not tel.state:
            return None
        return (tel.state["x"] - tr["x"], tel.state["y"] - tr["y"])

    def __call__(self, tel: Telemetry) -> None:
        now = time.monotonic()
        if self.t0 is None:
            self.t0 = now
            tr = self.truth.poll()
            self.p0 = (tr["x"], tr["y"]) if tr else None
        k = self.kills[-1] if self.kills else None
        if k is not None:
            k["mode"] = tel.mode
            for ev in tel.events:
                if ev.get("kind") == "resume" and ev.get("source") == k["stage"] and ev.get("t", 0.0) >= k["t"]:
                    k["resumed"], k["resume_name"] = ev.get("text", ""), ev.get("name", "")
                if ev.get("name") in REANCHORING and ev.get("t", 0.0) >= k["t"]:
                    k["reanchored"] = ev.get("text", "")
            stage = tel.stages.get(k["stage"], {})
            up = stage.get("alive") and stage.get("pid") not in (0, k["pid"])
            if k["back_s"] is None and up and tel.mode == "HOLD" and tel.state.get("vision") == "good" \
                    and not tel.failsafes:
                k["back_s"] = now - k["t"]
                k["hold_kept"] = same_point(k["hold"], tel.hold_point)
                off = self._offset(tel)
                if off is not None and k["offset"] is not None:
                    k["jump_m"] = math.dist(off, k["offset"])
        n = len(self.kills)
        if n < self.max_kills and now - (k["t"] if k else self.t0) >= self.every_s \
                and (k is None or k["back_s"] is not None or now - k["t"] > self.give_up_s):
            self._kill(self.stages[n % len(self.stages)], tel, now)

    @property
    def done(self) -> bool:
        """Every kill made, and the last one recovered (or given up on) and followed for every_s."""
        if len(self.kills) < self.max_kills:
            return False
        last, since = self.kills[-1], time.monotonic() - self.kills[-1]["t"]
        return since >= self.every_s and (last["back_s"] is not None or since > self.give_up_s)

    def _kill(self, name: str, tel: Telemetry, now: float) -> None:
        pid = int(tel.stages.get(name, {}).get("pid", 0))
        if pid <= 0:
            return
        offset = self._offset(tel)
        os.kill(pid, signal.SIGKILL)
        self.kills.append({"stage": name, "pid": pid, "t": now, "back_s": None, "hold": list(tel.hold_point),
                           "hold_kept": None, "offset": offset, "jump_m": None, "mode": "", "resumed": "",
                           "resume_name": "", "reanchored": ""})

    def figures(self) -> list[dict]:
        """Per kill, until the next kill (or every_s): the max true deviation from the HOLD
        start (`dev_max_m`) and from where the drone was at the kill (`moved_max_m`: what
        the kill cost, without the hold's own offset)."""
        out = []
        for i, k in enumerate(self.kills):
            t1 = self.kills[i + 1]["t"] if i + 1 < len(self.kills) else k["t"] + self.every_s
            window = self.truth.since(k["t"], t1)
            dev = [math.dist(self.p0, tr.position_m[:2]) for tr in window] if self.p0 else []
            at_kill = window[0].position_m[:2] if window else None
            moved = [math.dist(at_kill, tr.position_m[:2]) for tr in window] if at_kill else []
            out.append({**k, "dev_max_m": max(dev) if dev else float("nan"),
                        "moved_max_m": max(moved) if moved else float("nan")})
        return out


def same_point(a: list[float], b: list[float], tol_m: float = 1e-6) -> bool:
    """Two hold points (x, y, z, yaw_deg) are the same one."""
    return len(a) == len(b) > 0 and all(abs(x - y) <= tol_m for x, y in zip(a, b))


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
    ap.add_argument("--kill-every", type=float, default=0.0, metavar="S",
                    help="SIGKILL a stage process every S seconds of HOLD (0 = never)")
    ap.add_argument("--kill", default="tracker,mapper,ekf,controller,link",
                    help="the stages --kill-every kills, in turn (default: the five pipeline stages)")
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
    load0 = os.getloadavg()
    try:
        with stack.connected("long_hold") as (client, truth):
            cpu = CpuSampler(stack.daemon.pid, stack.sim.pid)
            watch = HoldWatch(client, truth)
            killer = Killer(client, truth, args.kill_every, args.kill.split(",")) if args.kill_every > 0 else None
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
                if killer is not None:
                    killer(tel)
                if watch.t0 is not None and time.monotonic() - watch.t0 >= args.hold - 1.0 and not cpu.t1:
                    cpu.stop()
                    watch._status(time.monotonic())

            res = fly_mission(client, args.hold, lambda s: print(s, flush=True), truth, during_hold=during_hold,
                              status_every_s=30.0 if killer is None else 2.0)
            if not cpu.t1:
                cpu.stop()
            st = client.call("status", timeout_s=2.0)
            restarts = {n: v.get("restarts", 0) for n, v in st.get("stages", {}).items() if v.get("restarts")}
            kills = killer.figures() if killer is not None else []
    except DroneholdError as exc:
        print(f"long_hold: {exc}", file=sys.stderr)
        return 1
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
    if killer is not None:
        for k in kills:
            back = f"{k['back_s']:.1f} s" if k["back_s"] is not None else "never"
            jump = f"{k['jump_m'] * 100:.1f} cm" if k["jump_m"] is not None else "?"
            print(f"kill {k['stage']:<10} at {k['t'] - killer.t0:5.1f} s of HOLD: true deviation max "
                  f"{k['dev_max_m'] * 100:5.1f} cm from the HOLD start, {k['moved_max_m'] * 100:5.1f} cm from the "
                  f"position at the kill, until the next kill; back in HOLD, vision good, no failsafe "
                  f"after {back}; hold point kept {k['hold_kept']}; estimate-truth offset moved {jump}; "
                  f"mode {k['mode']}\n    {k['resumed'] or 'no resume Event seen'}"
                  + (f"\n    RE-ANCHORED: {k['reanchored']}" if k["reanchored"] else ""))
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
    if killer is None:
        shutil.rmtree(rt, ignore_errors=True)
    else:
        print(f"logs kept in {rt} (demo-daemon.log: the supervisor's restarts and the stages' resume lines)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

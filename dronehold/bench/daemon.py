"""`dronehold bench daemon`: what the process runtime costs a companion computer.

    dronehold bench daemon [--seconds N] [--json] [--sim-cpu N] [--seed N] [--scene FILE] [--fps N]
    dronehold bench daemon --codec [--json]

Starts `dronehold sim` and `dronehold daemon` as `dronehold demo` does
(`DemoStack`: ephemeral ports, a private runtime directory) and measures three
phases of N seconds each (default 20):

  idle      landed, the link up, nothing asked of the daemon;
  hold      flying, map initialised, HOLD (`fly_mission`);
  hold_tui  the same HOLD with the operator TUI attached: the real OperatorApp,
            headless (textual's `run_test`), in its own process with the TUI's
            AsyncClient on the daemon's api and telemetry sockets.

Per phase: every daemon process's CPU from /proc (utime + stime; the
supervisor, each stage by the pid its heartbeat names, "other" for the fork
server and multiprocessing's helpers), in % of one core, their sum
(`total_pct`), the messages per second each stage received (its heartbeat's
msgs_in), the simulator's CPU and the video frames per second the link
decoded (`sim_fps`: what the simulator delivered; below 90 % of its target
the run was starved and says so), the TUI's own CPU in hold_tui, the link's
latency figures (frame/navdata arrival -> AT datagram) and the load average. `--sim-cpu N` pins the simulator to core N and this benchmark, the
daemon and the TUI to the other cores (sched_setaffinity; the simulator
through `taskset`), so the daemon's figure is its own and not the cost of
sharing cores with a 30 fps renderer.

JSON (`--json`): {"idle": {"total_pct": …, "stages": {name: {"cpu_pct": …,
"msgs_in_hz": …}}, "sim_pct": …, "sim_fps": …, "load_avg": …, "seconds": …},
"hold": {…}, "hold_tui": {… "tui_pct": …}, "sim_fps": the lowest phase's}.
`--codec` prints only what encoding and decoding one bus frame costs (thread
CPU, so load-independent) for the messages the bus carries most.
Figures only: the machine's load is printed beside them (read them with it).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import timeit
from typing import Any

from dronehold import config
from dronehold.app.demo import DemoStack, fly_mission
from dronehold.bench.proccpu import proc_cpu_s, tree_cpu_s
from dronehold.client import Client
from dronehold.errors import DroneholdError
from dronehold.messages import Heartbeat, LinkBytes, Navdata, State, Telemetry
from dronehold.transport import bus

PHASES = ("idle", "hold", "hold_tui")
SETTLE_S = 3.0            # after a phase change, before measuring (take-off transients, TUI start-up)
STARVED_FRACTION = 0.9    # delivered fps below this fraction of the target: the simulator was starved
DEFAULT_FPS = 30
LATENCY_KEYS = ("frame_to_at_p50", "frame_to_at_p99", "navdata_to_at_p50", "navdata_to_at_p99")   # the link's meter


def _status(client: Client, tries: int = 5) -> dict:
    """The daemon's status; on a loaded machine a call may time out: asked again."""
    for _ in range(tries):
        try:
            return client.call("status", timeout_s=3.0)
        except DroneholdError:
            continue
    raise DroneholdError(f"the daemon did not answer status {tries} times")


def _sample(stack: DemoStack, client: Client, extra_pid: int | None) -> dict:
    st = _status(client)
    stages = st.get("stages", {})
    return {"t": time.monotonic(), "cpu": tree_cpu_s(stack.daemon.pid), "sim": proc_cpu_s(stack.sim.pid) or 0.0,
            "extra": (proc_cpu_s(extra_pid) or 0.0) if extra_pid else 0.0,
            "pids": {int(v.get("pid", 0)): name for name, v in stages.items()},
            "msgs_in": {name: int(v.get("msgs_in", 0)) for name, v in stages.items()},
            "restarts": {name: int(v.get("restarts", 0)) for name, v in stages.items()},
            "frames": int(stages.get("link", {}).get("info", {}).get("video_frames", 0)), "mode": st.get("mode", ""),
            "latency_ms": {k: v for k, v in st.get("latency_ms", {}).items() if k in LATENCY_KEYS}}


def measure(stack: DemoStack, client: Client, seconds: float, extra_pid: int | None = None) -> dict:
    """One phase: CPU of every daemon process (from /proc) and msgs/s into every stage over `seconds`."""
    a = _sample(stack, client, extra_pid)
    time.sleep(seconds)
    b = _sample(stack, client, extra_pid)
    wall = b["t"] - a["t"]
    names = {**a["pids"], **b["pids"]}
    stages: dict[str, dict[str, float]] = {}
    for pid, c in b["cpu"].items():
        name = "supervisor" if pid == stack.daemon.pid else names.get(pid, "other")
        entry = stages.setdefault(name, {"cpu_pct": 0.0})
        entry["cpu_pct"] += 100.0 * (c - a["cpu"].get(pid, 0.0)) / wall
    for pid, name in names.items():
        if name in stages:
            stages[name]["pid"] = pid
        else:                     # a stage process /proc did not show in both samples
            stages[name] = {"cpu_pct": float("nan"), "pid": pid}
    for name, n in b["msgs_in"].items():
        entry = stages.setdefault(name, {"cpu_pct": float("nan")})
        entry["msgs_in_hz"] = max(0, n - a["msgs_in"].get(name, 0)) / wall
        restarted = b["restarts"].get(name, 0) - a["restarts"].get(name, 0)
        if restarted:
            entry["restarted"] = restarted      # its figures are partial
    out = {"total_pct": sum(s["cpu_pct"] for s in stages.values() if s["cpu_pct"] == s["cpu_pct"]),
           "stages": dict(sorted(stages.items(), key=lambda kv: -kv[1]["cpu_pct"])),
           "sim_pct": 100.0 * (b["sim"] - a["sim"]) / wall, "sim_fps": max(0, b["frames"] - a["frames"]) / wall,
           "load_avg": list(os.getloadavg()), "seconds": wall, "mode": b["mode"], "latency_ms": b["latency_ms"]}
    if extra_pid:
        out["tui_pct"] = 100.0 * (b["extra"] - a["extra"]) / wall
    return out


# ------------------------------------------------------------------ the codec

def codec_costs(n: int = 2000, repeat: int = 5) -> dict[str, dict[str, float]]:
    """Thread CPU µs to encode one bus frame (`bus.pack`) and to decode it (`bus.unpack`), best of
    `repeat` rounds of n, for the messages the bus carries most (the per-message cost every stage pays)."""
    samples = {"state": State(t=1.0, seq=5, x=1.0, covariance=[0.1] * 100),
               "navdata": Navdata(t=1.0, seq=3), "link_bytes": LinkBytes(t=1.0, seq=3, data=b"x" * 500),
               "heartbeat": Heartbeat(t=1.0, stage="ekf", pid=1, info={"latency_ms": 1.0, "bus_gaps": 0})}
    out = {}
    for name, msg in samples.items():
        frame = bus.pack(msg)
        enc = min(timeit.Timer(lambda: bus.pack(msg), timer=time.thread_time).repeat(repeat, n)) / n * 1e6
        dec = min(timeit.Timer(lambda: bus.unpack(frame), timer=time.thread_time).repeat(repeat, n)) / n * 1e6
        out[name] = {"bytes": len(frame), "encode_us": enc, "decode_us": dec}
    return out


# ------------------------------------------------------------------ the TUI's process

async def _tui(api: str, telemetry: str, stop: asyncio.Event) -> None:
    from dronehold.client import AsyncClient
    from dronehold.tui.app import OperatorApp
    settings = config.Settings()
    app = OperatorApp(settings, client_factory=lambda: AsyncClient(api_endpoint=api, telemetry_endpoint=telemetry,
                                                                   settings=settings, name="bench-tui"))
    async with app.run_test(headless=True, size=(160, 48)):
        await stop.wait()


def tui_child(api: str, telemetry: str) -> int:
    """The headless TUI until SIGTERM (run in a process of its own by `start_tui`)."""
    async def run() -> None:
        stop = asyncio.Event()
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
        await _tui(api, telemetry, stop)
    asyncio.run(run())
    return 0


def start_tui(stack: DemoStack) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "dronehold.bench.daemon", "--tui-child",
                             stack.endpoints["api"], stack.endpoints["telemetry"]],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def stop_process(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


# ------------------------------------------------------------------------ the run

def pin(sim_cpu: int, stack: DemoStack) -> set[int]:
    """The simulator on core `sim_cpu`, this process (and so the daemon and the TUI it starts) on the rest."""
    allowed = os.sched_getaffinity(0)
    if sim_cpu not in allowed:
        raise DroneholdError(f"--sim-cpu {sim_cpu}: not one of this process's cores {sorted(allowed)}")
    rest = allowed - {sim_cpu}
    if not rest:
        raise DroneholdError(f"--sim-cpu {sim_cpu}: no core left for the daemon")
    if shutil.which("taskset") is None:
        raise DroneholdError("--sim-cpu needs taskset (util-linux)")
    os.sched_setaffinity(0, rest)
    stack.sim_cmd = ["taskset", "-c", str(sim_cpu), *stack.sim_cmd]
    return rest


def run(seconds: float, seed: int, scene: str | None, sim_cpu: int | None, fps: int,
        say: Any = print) -> dict:
    settings = config.load(None)
    rt = tempfile.mkdtemp(prefix="dronehold-bench-daemon-")
    stack = DemoStack(settings, None, scene, seed, ephemeral_ports=True, runtime_dir=rt,
                      extra_sets=[f"recorder.directory=\"{rt}/recordings\""],
                      sim_args=["--fps", str(fps)])
    if sim_cpu is not None:
        rest = pin(sim_cpu, stack)
        say(f"simulator on core {sim_cpu}, daemon on {sorted(rest)}")
    result: dict = {}
    tui: subprocess.Popen | None = None
    try:
        with stack.connected("bench-daemon") as (client, truth):
            time.sleep(SETTLE_S)
            say(f"idle (landed) for {seconds:.0f} s")
            result["idle"] = measure(stack, client, seconds)

            def during_hold(tel: Telemetry) -> bool:
                nonlocal tui
                time.sleep(SETTLE_S)
                say(f"HOLD for {seconds:.0f} s")
                result["hold"] = measure(stack, client, seconds)
                tui = start_tui(stack)
                time.sleep(SETTLE_S)
                say(f"HOLD with the TUI attached for {seconds:.0f} s")
                result["hold_tui"] = measure(stack, client, seconds, extra_pid=tui.pid)
                stop_process(tui)
                return True

            fly_mission(client, 1e9, lambda s: None, truth, during_hold=during_hold)
    finally:
        if tui is not None:
            stop_process(tui)
        shutil.rmtree(rt, ignore_errors=True)
    missing = [p for p in PHASES if p not in result]
    if missing:
        raise DroneholdError(f"the flight ended before the phases {', '.join(missing)}")
    result["sim_fps"] = min(result[p]["sim_fps"] for p in PHASES)
    return result


def starved(result: dict, fps: int) -> list[str]:
    return [p for p in PHASES if result[p]["sim_fps"] < STARVED_FRACTION * fps and p != "idle"]


def print_table(result: dict, fps: int, sim_cpu: int | None) -> None:
    names = sorted({n for p in PHASES for n in result[p]["stages"]},
                   key=lambda n: -result["hold"]["stages"].get(n, {}).get("cpu_pct", 0.0))
    print(f"\n=== daemon CPU, % of one core (from /proc), and messages/s each stage receives; "
          f"{os.cpu_count()} cores, simulator {'on core ' + str(sim_cpu) if sim_cpu is not None else 'unpinned'} ===")
    print(f"{'stage':<12}" + "".join(f"{p:>22}" for p in PHASES))
    for n in names:
        cells = []
        for p in PHASES:
            s = result[p]["stages"].get(n)
            if s is None:
                cells.append(f"{'-':>22}")
            else:
                hz = s.get("msgs_in_hz")
                cells.append(f"{s['cpu_pct']:8.1f} %" + (f"{hz:9.0f}/s" if hz is not None else " " * 11) + "  ")
        print(f"{n:<12}" + "".join(cells))
    print(f"{'TOTAL':<12}" + "".join(f"{result[p]['total_pct']:8.1f} %" + " " * 13 for p in PHASES))
    print(f"{'simulator':<12}" + "".join(f"{result[p]['sim_pct']:8.1f} %" + " " * 13 for p in PHASES))
    print(f"{'sim fps':<12}" + "".join(f"{result[p]['sim_fps']:8.1f}" + " " * 14 for p in PHASES))
    print(f"{'load (1 min)':<12}" + "".join(f"{result[p]['load_avg'][0]:8.2f}" + " " * 14 for p in PHASES))
    print(f"TUI process itself (not in the total): {result['hold_tui'].get('tui_pct', 0.0):.1f} %")
    lat = result["hold"]["latency_ms"]
    if lat:
        print("latency in HOLD (ms, the link's newest samples): " + ", ".join(f"{k} {v:.1f}" for k, v in lat.items()))
    bad = starved(result, fps)
    if bad:
        print(f"STARVED: the simulator delivered below {STARVED_FRACTION:.0%} of {fps} fps in {', '.join(bad)}: "
              f"the daemon had less to do than at {fps} fps (try --sim-cpu)")


def main(argv: list[str]) -> int:
    if argv[:1] == ["--tui-child"] and len(argv) == 3:
        return tui_child(argv[1], argv[2])
    ap = argparse.ArgumentParser(prog="dronehold bench daemon", description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds measured per phase (default 20)")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    ap.add_argument("--sim-cpu", type=int, default=None, metavar="N",
                    help="pin the simulator to core N and the daemon to the others")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--scene", default=None, help="scene file or shipped scene name (default room)")
    ap.add_argument("--fps", type=int, default=DEFAULT_FPS, help=f"simulator frame rate (default {DEFAULT_FPS})")
    ap.add_argument("--codec", action="store_true",
                    help="only the bus codec's CPU per message (load-independent), no flight")
    args = ap.parse_args(argv)
    if args.codec:
        costs = codec_costs()
        if args.json:
            print(json.dumps(costs, indent=2))
        else:
            for name, c in costs.items():
                print(f"{name:<11} {c['bytes']:5d} B  encode {c['encode_us']:5.1f} µs  decode {c['decode_us']:5.1f} µs")
        return 0
    if args.seconds <= 0:
        ap.error("--seconds must be > 0")
    say = (lambda s: print(s, file=sys.stderr, flush=True)) if args.json else (lambda s: print(s, flush=True))
    say(f"bench daemon: load average {os.getloadavg()[0]:.2f}")
    try:
        result = run(args.seconds, args.seed, args.scene, args.sim_cpu, args.fps, say)
    except DroneholdError as exc:
        print(f"bench daemon: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print_table(result, args.fps, args.sim_cpu)
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))

"""`dronehold demo`: the simulated drone, the daemon and the TUI together — the
first thing a new user runs.

    dronehold demo [--headless] [--script] [--scene FILE] [--seconds S] [--seed N] [--config FILE]

`DemoStack` starts `dronehold sim` (a subprocess on 127.0.0.1: the configured
drone ports when free, else free ones) and `dronehold daemon` pointed at it
(a subprocess in its own session, so a Ctrl-C reaches only this program,
which then stops things in order: the daemon lands the drone and stops its
stages, then the simulator goes). The children end with the launcher even
when it is killed outright (`runtime.lifeline`), and the daemon's stages
with the daemon. In the foreground runs the TUI
(`dronehold.tui.app`), or with `--headless` a status line every second;
`--script` flies `fly_mission` (take off, initialise the map, HOLD, land).
Logs of the sim and the daemon go to files in the runtime directory.

Ground truth: the sim publishes `Truth` on a free loopback port (`--truth-endpoint`)
and the daemon's recorder records that stream (`recorder.truth_endpoint`), so
`dronehold log export --truth` works on a demo's recording; `Truth` below reads the
same stream (t on the host monotonic clock, like `time.monotonic()` here) for the
true hold figures `--script` prints (`truth_hold_figures`).

Also used by the end-to-end tests (`tests/test_daemon_flight.py`) and
`tools/hold_script.py` (`fly_mission` against any running daemon).
"""

from __future__ import annotations

import argparse
import contextlib
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections import deque
from pathlib import Path
from typing import Callable, Iterator

import zmq

from dronehold import config, messages
from dronehold.client import Client
from dronehold.errors import DroneholdError, MessageError
from dronehold.messages import Event, Telemetry
from dronehold.runtime.lifeline import preexec_die_with
from dronehold.transport import endpoints as paths

FLYING = ("flying", "hovering", "goto_fix")


def port_free(port: int, udp: bool = False) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM if udp else socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def free_port() -> int:
    """An ephemeral port free for both TCP and UDP right now."""
    for _ in range(50):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = s.getsockname()[1]
        if port_free(port, udp=True):
            return port
    raise DroneholdError("no free local port found")


def choose_ports(settings: config.Settings, ephemeral: bool = False) -> dict[str, int]:
    d = settings.drone
    ports = {"at": d.at_port, "navdata": d.navdata_port, "video": d.video_port, "control": d.control_port}
    taken = not (port_free(ports["at"], True) and port_free(ports["navdata"], True)
                 and port_free(ports["video"]) and port_free(ports["control"]))
    if ephemeral or taken:
        ports = {k: free_port() for k in ports}
    ports["truth"] = free_port()
    return ports


class Truth:
    """The simulator's ground truth (benchmarks and tests only): the newest
    `messages.Truth` the sim publishes, as a dict (t on the host monotonic
    clock, sim_t, x, y, z, vx, vy, vz metres and m/s in the world frame, roll,
    pitch, yaw radians, flying); the last HISTORY messages for figures over a
    time window (`since`)."""

    HISTORY = 6000          # 2 minutes at 50 Hz

    def __init__(self, endpoint: str) -> None:
        self.ctx = zmq.Context()
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.LINGER, 0)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.setsockopt(zmq.RCVHWM, self.HISTORY)    # read seldom (once a second), lose nothing
        self.sub.connect(endpoint)
        self.latest: dict | None = None
        self.history: deque[messages.Truth] = deque(maxlen=self.HISTORY)

    def poll(self) -> dict | None:
        while True:
            try:
                msg = messages.decode(self.sub.recv(zmq.NOBLOCK))
            except zmq.Again:
                return self.latest
            except MessageError:
                continue
            if isinstance(msg, messages.Truth) and len(msg.position_m) == 3 and len(msg.velocity_m_s) == 3:
                (x, y, z), (vx, vy, vz) = msg.position_m, msg.velocity_m_s
                self.history.append(msg)
                self.latest = {"t": msg.t, "sim_t": msg.sim_t, "x": x, "y": y, "z": z, "vx": vx, "vy": vy, "vz": vz,
                               "roll": msg.roll, "pitch": msg.pitch, "yaw": msg.yaw, "flying": msg.flying}

    def since(self, t0: float, t1: float = float("inf")) -> list[messages.Truth]:
        """The messages with t0 <= t <= t1 (host monotonic seconds, as time.monotonic() here)."""
        self.poll()
        return [tr for tr in self.history if t0 <= tr.t <= t1]

    def close(self) -> None:
        self.ctx.destroy(linger=0)


def truth_hold_figures(samples: list[messages.Truth]) -> dict:
    """True hold figures from the Truth samples of a hold, relative to the true position
    when it began (the plumb bob of the reference thesis, Škoda 2014; frame-free: no EKF-to-simulator alignment):
    horizontal RMS and largest distance, and the 3D drift from start to end."""
    if len(samples) < 2:
        return {}
    p0 = samples[0].position_m
    dist = [math.dist(p0[:2], s.position_m[:2]) for s in samples]
    return {"truth_rms_m": math.sqrt(sum(d * d for d in dist) / len(dist)), "truth_max_m": max(dist),
            "truth_drift_m": math.dist(p0, samples[-1].position_m), "truth_samples": len(samples)}


class DemoStack:
    """sim + daemon as subprocesses; `stop()` lands (through the daemon) and stops both."""

    def __init__(self, settings: config.Settings, config_path: str | None = None, scene: str | None = None,
                 seed: int = 1, ephemeral_ports: bool = False, runtime_dir: str | None = None,
                 extra_sets: list[str] | None = None, sim_args: list[str] | None = None,
                 stages: list[str] | None = None) -> None:
        self.ports = choose_ports(settings, ephemeral_ports)
        sets = ["drone.host=\"127.0.0.1\"", f"drone.at_port={self.ports['at']}",
                f"drone.navdata_port={self.ports['navdata']}", f"drone.video_port={self.ports['video']}",
                f"drone.control_port={self.ports['control']}"]
        overrides: dict = {}
        if runtime_dir:
            sets.append(f"runtime.runtime_dir=\"{runtime_dir}\"")
            overrides["runtime"] = {"runtime_dir": runtime_dir}
        self.truth_endpoint = f"tcp://127.0.0.1:{self.ports['truth']}"
        sets.append(f"recorder.truth_endpoint=\"{self.truth_endpoint}\"")    # the recording gets the sim's truth
        sets += extra_sets or []
        self.settings = settings.replace(**overrides) if overrides else settings
        self.endpoints = paths.endpoints(self.settings)
        self.log_dir = paths.runtime_dir(self.settings)
        cfg = ["--config", config_path] if config_path else []
        self.sim_cmd = [sys.executable, "-m", "dronehold", "sim", *cfg, "--seed", str(seed),
                        "--at-port", str(self.ports["at"]), "--navdata-port", str(self.ports["navdata"]),
                        "--video-port", str(self.ports["video"]), "--control-port", str(self.ports["control"]),
                        "--truth-endpoint", self.truth_endpoint, *(["--scene", scene] if scene else []), *(sim_args or [])]
        self.daemon_cmd = [sys.executable, "-m", "dronehold", "daemon", *cfg, *sum((["--set", s] for s in sets), []),
                           *(["--stages", ",".join(stages)] if stages else [])]
        self.sim: subprocess.Popen | None = None
        self.daemon: subprocess.Popen | None = None
        self.sim_log = self.log_dir / "demo-sim.log"
        self.daemon_log = self.log_dir / "demo-daemon.log"

    def start(self, wait_s: float = 90.0) -> None:
        """Daemon first, sim once the stages are up: the stages' start-up (numpy,
        OpenCV, SciPy imports in seven processes) would otherwise starve the
        simulator's first real-time seconds on a small machine."""
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        with open(self.daemon_log, "wb") as log:
            self.daemon = subprocess.Popen(self.daemon_cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                           start_new_session=True, preexec_fn=preexec_die_with(os.getpid()))
        with Client(settings=self.settings, telemetry=False, name="demo-start") as probe:
            self.wait_ready(probe, wait_s, need_link=False)
        with open(self.sim_log, "wb") as log:
            self.sim = subprocess.Popen(self.sim_cmd, stdout=log, stderr=subprocess.STDOUT, env=env, start_new_session=True,
                                        preexec_fn=preexec_die_with(os.getpid()))
        self._wait_port(self.ports["video"], wait_s)

    def _wait_port(self, port: int, wait_s: float) -> None:
        """Until the sim says it listens (its first log line). No probe
        connection: a client that connects and leaves costs the sim a video
        session set-up."""
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            if self.sim is not None and self.sim.poll() is not None:
                raise DroneholdError(f"dronehold sim exited with code {self.sim.returncode}; see {self.sim_log}:\n"
                                     + self._tail(self.sim_log))
            if "listening on" in self._tail(self.sim_log, 50) and not port_free(port):
                return
            time.sleep(0.1)
        raise DroneholdError(f"dronehold sim did not open its video port {port} within {wait_s:.0f} s; see {self.sim_log}")

    @staticmethod
    def _tail(path: Path, lines: int = 8) -> str:
        try:
            return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""

    def check(self) -> None:
        """A DroneholdError with the log's tail if the sim or the daemon died."""
        for name, proc, log in (("sim", self.sim, self.sim_log), ("daemon", self.daemon, self.daemon_log)):
            if proc is not None and proc.poll() is not None:
                raise DroneholdError(f"dronehold {name} exited with code {proc.returncode}; see {log}:\n" + self._tail(log))

    def wait_ready(self, client: Client, timeout_s: float = 60.0, need_link: bool = True) -> dict:
        """Until the daemon answers status with every stage alive (and navdata flowing)."""
        deadline = time.monotonic() + timeout_s
        last: dict = {}
        while time.monotonic() < deadline:
            self.check()
            try:
                last = client.call("status", timeout_s=1.0)
            except DroneholdError:
                time.sleep(0.2)
                continue
            stages = last.get("stages", {})
            if stages and all(s.get("alive") for s in stages.values()) and (last.get("link_ok") or not need_link):
                return last
            time.sleep(0.2)
        raise DroneholdError(f"the daemon was not ready within {timeout_s:.0f} s (last status: {last}); see {self.daemon_log}")

    def stop(self, timeout_s: float | None = None) -> None:
        land_s = self.settings.runtime.land_timeout_s
        if self.daemon is not None and self.daemon.poll() is None:
            self.daemon.send_signal(signal.SIGTERM)        # lands first when flying
            try:
                self.daemon.wait(timeout_s if timeout_s is not None else land_s + 10.0)
            except subprocess.TimeoutExpired:
                self.daemon.kill()
                self.daemon.wait(5)
        if self.sim is not None and self.sim.poll() is None:
            self.sim.send_signal(signal.SIGTERM)
            try:
                self.sim.wait(10)
            except subprocess.TimeoutExpired:
                self.sim.kill()
                self.sim.wait(5)

    @contextlib.contextmanager
    def connected(self, name: str, wait_s: float = 90.0) -> Iterator[tuple[Client, "Truth"]]:
        """Start sim and daemon, connect an operator client and the truth stream, wait for
        the stages; on leaving close both and stop the stack (the daemon lands first)."""
        client = truth = None
        try:
            self.start()
            client = Client(settings=self.settings, name=name)
            truth = Truth(self.truth_endpoint)
            self.wait_ready(client, wait_s)
            yield client, truth
        finally:
            if client is not None:
                client.close()
            if truth is not None:
                truth.close()
            self.stop()

    def __enter__(self) -> "DemoStack":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


# ------------------------------------------------------------------- mission

def latest_telemetry(client: Client, wait_s: float = 0.3) -> Telemetry | None:
    """The newest Telemetry among what is queued (waits up to wait_s for one)."""
    newest = None
    deadline = time.monotonic() + wait_s
    while True:
        msg = client.next_telemetry(0.0 if newest else max(0.0, deadline - time.monotonic()))
        if msg is None:
            return newest
        if isinstance(msg, Telemetry):
            newest = msg


def wait_for(client: Client, pred: Callable[[Telemetry], bool], timeout_s: float,
             on_event: Callable[[Event], None] | None = None) -> Telemetry | None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = client.next_telemetry(0.2)
        if isinstance(msg, Event) and on_event:
            on_event(msg)
        elif isinstance(msg, Telemetry) and pred(msg):
            return msg
    return None


def status_line(tel: Telemetry, truth: dict | None = None) -> str:
    st = tel.state
    pos = f"x {st.get('x', 0.0):+5.2f} y {st.get('y', 0.0):+5.2f} z {st.get('z', 0.0):4.2f} m yaw {st.get('yaw_deg', 0.0):+6.1f}" if st else "no state yet"
    line = (f"{tel.mode:<9} {tel.flight_state:<10} {pos}  vision {tel.quality:<4} map {tel.map_points:4d} pts "
            f"battery {tel.battery_pct:3d}%  link {'ok' if tel.link_ok else 'DOWN'}")
    lat = tel.latency_ms.get("frame_to_at_p50")       # frame arrival -> its command's AT datagram sent
    if lat:
        line += f"  frame->AT {lat:.0f} ms"
    if tel.failsafes:
        line += "  FAILSAFE " + ",".join(tel.failsafes)
    if truth and "x" in truth:
        x, y, z = truth["x"], truth["y"], truth["z"]
        line += f"  [truth {x:+.2f} {y:+.2f} {z:.2f}]"
    return line


INIT_ATTEMPTS = 3        # map initialisations tried before holding on navdata alone
INIT_STEP_M = 0.15       # sideways move between the two init keyframes (the thesis: ~10 cm)
INIT_MOVE_S = 6.0        # longest wait for that move
INIT_WAIT_S = 5.0        # wait this long for the map to track after the second keyframe


def fly_mission(client: Client, hold_s: float = 8.0, say: Callable[[str], None] = print,
                truth: Truth | None = None, during_hold: Callable[[Telemetry], bool | None] | None = None,
                status_every_s: float = 1.0) -> dict:
    """Take off, initialise the map, HOLD for hold_s, land. Returns figures:
    the hold point, the largest and final distance from it (EKF), and the
    true ones over the hold when `truth` is given (`truth_hold_figures`). `during_hold` is
    called with every Telemetry of the hold (tools/long_hold.py samples truth,
    CPU and latency there, and kills stages); when it returns True the hold ends
    before hold_s. A status line is said every `status_every_s`."""
    def event(ev: Event) -> None:
        if ev.kind in ("failsafe", "error", "resume") or ev.name in ("map_ready", "map_initialised", "request_refused"):
            say(f"  event {ev.source}/{ev.name}: {ev.text}")

    out: dict = {}
    say("take off")
    client.call("takeoff", timeout_s=2.0)
    if wait_for(client, lambda t: t.flight_state in FLYING, 20.0, event) is None:
        raise DroneholdError("the drone did not take off within 20 s")
    time.sleep(2.0)                           # let the climb settle
    # the thesis's initialisation: first keyframe, fly ~15 cm sideways, second keyframe;
    # retried from where the drone is (alternating right and left) if the mapper refuses.
    # HOLD only once the map tracks: a hold point set on navdata dead reckoning drifts,
    # and the drone would fly to that drifted point when vision arrives.
    tel = None
    for attempt in range(INIT_ATTEMPTS):
        here = wait_for(client, lambda t: bool(t.state), 5.0, event)
        if here is None:
            raise DroneholdError("no state estimate from the daemon")
        st = here.state
        step = INIT_STEP_M if attempt % 2 == 0 else -INIT_STEP_M
        say(f"initialise the map: keyframe, {step * 100:+.0f} cm sideways, keyframe (attempt {attempt + 1})")
        client.call("init_map", timeout_s=2.0)
        target_x = st["x"] + step * math.cos(math.radians(st["yaw_deg"]))
        target_y = st["y"] - step * math.sin(math.radians(st["yaw_deg"]))
        client.call("goto", timeout_s=2.0, x=target_x, y=target_y, z=st["z"], yaw_deg=st["yaw_deg"])
        wait_for(client, lambda t: bool(t.state) and math.dist((t.state["x"], t.state["y"]), (target_x, target_y)) < 0.03,
                 INIT_MOVE_S, event)
        if wait_for(client, lambda t: t.map_points > 0, 0.5, event) is None:
            client.call("keyframe", timeout_s=2.0)       # the second init keyframe (the thesis's key K)
        tel = wait_for(client, lambda t: t.map_points > 0 and t.quality == "good", INIT_WAIT_S, event)
        if tel is not None:
            break
    say(f"map: {tel.map_points} points, {tel.keyframes} keyframes" if tel else "no map: holding on navdata + EKF only")
    time.sleep(0.5)
    say("HOLD")
    client.call("hold", timeout_s=2.0, on=True)
    tel = wait_for(client, lambda t: len(t.hold_point) >= 3, 3.0, event)
    if tel is None:
        raise DroneholdError("the controller did not enter HOLD")
    hold = tel.hold_point
    out["hold_point"] = hold
    t0 = time.monotonic()
    if truth is not None:
        truth.poll()            # empty the queue now: a full one would drop the hold's first samples
    worst = 0.0
    last = tel
    next_say = 0.0
    while time.monotonic() - t0 < hold_s:
        tel = wait_for(client, lambda t: True, 1.0, event)
        if tel is None:
            continue
        last = tel
        if during_hold is not None and during_hold(tel):
            break
        if tel.state:
            worst = max(worst, math.dist(hold[:2], (tel.state["x"], tel.state["y"])))
        if time.monotonic() >= next_say:
            next_say = time.monotonic() + status_every_s
            say("  " + status_line(tel, truth.poll() if truth else None))
    out["max_dist_m"] = worst
    out["final_dist_m"] = math.dist(hold[:2], (last.state["x"], last.state["y"])) if last.state else float("nan")
    out["mode_at_end"] = last.mode
    if truth is not None:
        figures = truth_hold_figures(truth.since(t0, time.monotonic()))
        out.update(figures)
        if not figures:
            say("  no ground truth from the simulator during the hold")
    say("land")
    client.call("land", timeout_s=2.0)
    landed = wait_for(client, lambda t: t.flight_state == "landed", 20.0, event)
    out["landed"] = landed is not None
    say("landed" if landed else "not landed after 20 s")
    return out


# ---------------------------------------------------------------------- main

def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold demo", description="Start the simulated drone, the daemon and the TUI together.")
    ap.add_argument("--config", default=None, help="configuration file (default: the shipped configuration)")
    ap.add_argument("--scene", default=None, help="scene file, or a shipped scene's name: room (default), facade, corridor")
    ap.add_argument("--seed", type=int, default=1, help="simulator seed")
    ap.add_argument("--seconds", type=float, default=0.0, help="stop by itself after this many seconds (landing first)")
    ap.add_argument("--headless", action="store_true", help="no TUI: print a status line every second")
    ap.add_argument("--script", action="store_true", help="headless: fly a short mission (take off, map, HOLD, land)")
    ap.add_argument("--hold", type=float, default=8.0, help="seconds of HOLD in --script")
    ap.add_argument("--runtime-dir", default=None, help="runtime directory for this demo's sockets and logs (default [runtime] runtime_dir)")
    args = ap.parse_args(argv)
    settings = config.load(args.config)
    stack = DemoStack(settings, args.config, args.scene, args.seed, runtime_dir=args.runtime_dir)
    stop = {"now": False}
    if args.headless or args.script:
        signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))
        signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    print(f"dronehold demo: sim on 127.0.0.1 (AT {stack.ports['at']}, navdata {stack.ports['navdata']}, "
          f"video {stack.ports['video']}); logs in {stack.log_dir}", flush=True)
    client = None
    truth = None
    try:
        stack.start()
        client = Client(settings=stack.settings, name="demo")
        truth = Truth(stack.truth_endpoint)
        print("waiting for the daemon's stages ...", flush=True)
        stack.wait_ready(client, 90.0)
        print(f"daemon up: api {stack.endpoints['api']}  (try `dronehold status` in another terminal)", flush=True)
        t_end = time.monotonic() + args.seconds if args.seconds else float("inf")
        if args.script:
            res = fly_mission(client, args.hold, lambda s: print(s, flush=True), truth)
            print("mission: " + ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in res.items()))
        elif args.headless:
            while not stop["now"] and time.monotonic() < t_end:
                stack.check()
                tel = latest_telemetry(client, 1.0)
                if tel is not None:
                    print(status_line(tel, truth.poll()), flush=True)
                time.sleep(max(0.0, 1.0 - 0.05))
        else:
            # the TUI in the foreground on this terminal; Ctrl-C there is its own key (quit)
            signal.signal(signal.SIGINT, signal.SIG_IGN)
            tui_cmd = [sys.executable, "-m", "dronehold", "tui", *(["--config", args.config] if args.config else []),
                       "--connect", stack.endpoints["api"], "--telemetry", stack.endpoints["telemetry"]]
            tui = subprocess.Popen(tui_cmd, preexec_fn=preexec_die_with(os.getpid()))
            try:
                tui.wait(args.seconds or None)
            except subprocess.TimeoutExpired:
                tui.terminate()
                tui.wait(5)
    finally:
        print("stopping: the daemon lands the drone first ...", flush=True)
        if client is not None:
            client.close()
        if truth is not None:
            truth.close()
        stack.stop()
        print("demo stopped", flush=True)
    return 0

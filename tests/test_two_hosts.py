"""Stages on two hosts: the mapper runs on a "second host" — a network namespace this
test makes, joined to the daemon's by a veth pair — and joins the daemon's tcp bus
with CURVE (`dronehold daemon --join mapper`, `[runtime] remote_stages`). The link
between the hosts has 5 ms +- 2 ms of delay (tests/netdelay.py: `tc netem` needs
sch_netem, which this kernel may lack). A mapped room HOLD (sim + daemon, DemoStack)
holds for 30 s, then the veth is cut for 2 s: the drone keeps its hold (the
tracker's map replica is local), the remote mapper's heartbeat comes back by
itself, and HOLD with good vision goes on. A joiner whose client key the daemon
has not authorised never reaches the bus.

Needs root (namespaces); skips with the reason otherwise. Run as a script it also
flies the same mission on one host and prints both RMS figures side by side.
"""

from __future__ import annotations

import contextlib
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from dronehold import config
from dronehold.app.demo import DemoStack, fly_mission, truth_hold_figures
from dronehold.transport.curve import generate
from net_helpers import consecutive_free_ports

pytestmark = [pytest.mark.slow, pytest.mark.realtime]

HERE = Path(__file__).resolve().parent
HOLD_BEFORE_CUT_S = 30.0
CUT_S = 2.0
GIVE_UP_S = 20.0            # after the cut: back to HOLD with good vision and the mapper alive, within this
AFTER_S = 5.0               # of HOLD once back
RMS_BOUND_M = 0.05          # the restart tests' bound for a whole HOLD
CUT_BOUND_M = 0.10          # true deviation from the hold point during and after the cut


class Namespace:
    """A second host: a network namespace with one veth to this one."""

    def __init__(self) -> None:
        tag = f"{os.getpid() % 100000}"
        self.name, self.host_if, self.remote_if = f"dh{tag}", f"dhh{tag}", f"dhr{tag}"
        net = 16 + os.getpid() % 200
        self.host_ip, self.remote_ip = f"10.231.{net}.1", f"10.231.{net}.2"
        self.procs: list[subprocess.Popen] = []

    def _ip(self, *args: str, ns: bool = False) -> None:
        cmd = ["ip", *(["netns", "exec", self.name, "ip"] if ns else []), *args]
        r = subprocess.run(cmd, capture_output=True, text=True)
        if r.returncode != 0:
            raise OSError(f"{' '.join(cmd)}: {r.stderr.strip()}")

    def __enter__(self) -> "Namespace":
        self._ip("netns", "add", self.name)
        try:
            self._ip("link", "add", self.host_if, "type", "veth", "peer", "name", self.remote_if)
            self._ip("link", "set", self.remote_if, "netns", self.name)
            self._ip("addr", "add", f"{self.host_ip}/30", "dev", self.host_if)
            self._ip("link", "set", self.host_if, "up")
            self._ip("addr", "add", f"{self.remote_ip}/30", "dev", self.remote_if, ns=True)
            self._ip("link", "set", self.remote_if, "up", ns=True)
            self._ip("link", "set", "lo", "up", ns=True)
        except OSError:
            self.__exit__(None, None, None)
            raise
        return self

    def cut(self, down: bool) -> None:
        self._ip("link", "set", self.host_if, "down" if down else "up")

    def run(self, cmd: list[str], log: Path) -> subprocess.Popen:
        with open(log, "wb") as fh:
            p = subprocess.Popen(["ip", "netns", "exec", self.name, *cmd], stdout=fh, stderr=subprocess.STDOUT,
                                 env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.procs.append(p)
        return p

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
        subprocess.run(["ip", "netns", "del", self.name], capture_output=True)
        subprocess.run(["ip", "link", "del", self.host_if], capture_output=True)


@pytest.fixture
def second_host():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("network namespaces need root and iproute2's ip")
    ns = Namespace()
    try:
        ns.__enter__()
    except OSError as exc:
        pytest.skip(f"cannot make a network namespace here: {exc}")
    try:
        yield ns
    finally:
        ns.__exit__(None, None, None)


def _wait_line(log: Path, text: str, proc: subprocess.Popen, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if text in log.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise AssertionError(f"{proc.args} exited {proc.returncode}: {log.read_text(errors='replace')[-2000:]}")
        time.sleep(0.1)
    raise AssertionError(f"no {text!r} in {log} within {timeout_s:.0f} s")


def _rogue_keys(keys: Path, rogue: Path) -> None:
    """A client pair of its own (not authorised by the daemon) that knows the daemon's public key."""
    generate(rogue)
    shutil.copy(keys / "server.key", rogue / "server.key")


def fly_two_hosts(tmp_path: Path, ns: Namespace | None) -> dict:
    """The mission; with `ns` the mapper runs in it (with a rogue joiner beside), else on one host."""
    keys = tmp_path / "keys"
    generate(keys)
    extra = ["recorder.enabled=false"]
    mapper = rogue = None
    if ns is not None:
        port = consecutive_free_ports(ns.host_ip, 3)
        extra += [f'runtime.bus_endpoint="tcp://{ns.host_ip}:{port}"', f'runtime.curve_keys_dir="{keys}"',
                  'runtime.remote_stages=["mapper"]']
        local = consecutive_free_ports("127.0.0.1", 2)            # the proxy's ports inside the namespace
        proxy_log = tmp_path / "netdelay.log"
        proxy = ns.run([sys.executable, str(HERE / "netdelay.py"), "--delay-ms", "5", "--jitter-ms", "2",
                        f"{local}:{ns.host_ip}:{port}", f"{local + 1}:{ns.host_ip}:{port + 1}"], proxy_log)
        _wait_line(proxy_log, "ready", proxy)

        def join(keys_dir: Path, endpoint: str, name: str) -> subprocess.Popen:
            run_dir = tmp_path / f"{name}-run"
            run_dir.mkdir()
            return ns.run([sys.executable, "-m", "dronehold", "daemon", "--join", "mapper",
                           "--set", f'runtime.bus_endpoint="{endpoint}"', "--set", f'runtime.curve_keys_dir="{keys_dir}"',
                           "--set", f'runtime.runtime_dir="{run_dir}"'], tmp_path / f"{name}.log")

        mapper = join(keys, f"tcp://127.0.0.1:{local}", "mapper")
        rogue_dir = tmp_path / "rogue-keys"
        _rogue_keys(keys, rogue_dir)
        rogue = join(rogue_dir, f"tcp://{ns.host_ip}:{port}", "rogue")
    stack = DemoStack(config.Settings(), seed=1, ephemeral_ports=True, runtime_dir=str(tmp_path / "run"),
                      extra_sets=extra)
    seen_pids: set[int] = set()
    phase = {"t0": None, "cut_at": None, "up_at": None, "back_at": None, "back_s": None}

    def during_hold(tel) -> bool:
        now = time.monotonic()
        pid = tel.stages.get("mapper", {}).get("pid")
        if pid:
            seen_pids.add(pid)
        if phase["t0"] is None:
            phase["t0"] = now
        if ns is None:
            return now - phase["t0"] >= HOLD_BEFORE_CUT_S + CUT_S + AFTER_S
        if phase["cut_at"] is None and now - phase["t0"] >= HOLD_BEFORE_CUT_S:
            ns.cut(True)
            phase["cut_at"] = now
        elif phase["cut_at"] is not None and phase["up_at"] is None and now - phase["cut_at"] >= CUT_S:
            ns.cut(False)
            phase["up_at"] = now
        elif phase["up_at"] is not None and phase["back_at"] is None:
            mapper_alive = tel.stages.get("mapper", {}).get("alive", False)
            if tel.mode == "HOLD" and tel.quality == "good" and mapper_alive and not tel.failsafes:
                phase["back_at"] = now
                phase["back_s"] = round(now - phase["up_at"], 2)
            elif now - phase["up_at"] > GIVE_UP_S:
                return True
        elif phase["back_at"] is not None and now - phase["back_at"] >= AFTER_S:
            return True
        return False

    with stack.connected("two-hosts") as (client, truth):
        res = fly_mission(client, HOLD_BEFORE_CUT_S + CUT_S + GIVE_UP_S + AFTER_S, print, truth,
                          during_hold=during_hold, status_every_s=2.0)
        t0 = phase["t0"]
        split = phase["cut_at"] or (t0 + HOLD_BEFORE_CUT_S if t0 else None)
        samples = truth.since(t0, time.monotonic()) if t0 else []
    before = truth_hold_figures([s for s in samples if s.t < split]) if split else {}
    after = [s for s in samples if split and s.t >= split]
    p0 = samples[0].position_m if samples else None     # the true position when HOLD began
    cut_max = max((math.dist(p0[:2], s.position_m[:2]) for s in after), default=None) if p0 else None
    return {"res": res, "rms_before_cut_m": before.get("truth_rms_m"), "cut_max_m": cut_max, "back_s": phase["back_s"],
            "mapper_pid": mapper.pid if mapper else None, "rogue_pid": rogue.pid if rogue else None,
            "seen_pids": seen_pids}


def test_mapper_on_a_second_host_holds_and_rides_out_a_cut(tmp_path, second_host):
    out = fly_two_hosts(tmp_path, second_host)
    print({k: v for k, v in out.items() if k != "res"}, out["res"])
    assert out["seen_pids"] == {out["mapper_pid"]}, ("the mapper on the bus is not the joined one", out["seen_pids"])
    assert out["rogue_pid"] not in out["seen_pids"]
    assert out["rms_before_cut_m"] is not None and out["rms_before_cut_m"] <= RMS_BOUND_M, out
    assert out["back_s"] is not None, "HOLD with good vision and the remote mapper did not come back after the cut"
    assert out["cut_max_m"] is not None and out["cut_max_m"] <= CUT_BOUND_M, out
    assert out["res"]["mode_at_end"] == "HOLD"


if __name__ == "__main__":                     # both missions, for docs/runtime.md's comparison
    import tempfile
    with tempfile.TemporaryDirectory() as one, tempfile.TemporaryDirectory() as two:
        single = fly_two_hosts(Path(one), None)
        with contextlib.ExitStack() as stack:
            ns = stack.enter_context(Namespace())
            double = fly_two_hosts(Path(two), ns)
    print(f"one host: true RMS over the first {HOLD_BEFORE_CUT_S:.0f} s of HOLD {single['rms_before_cut_m']}")
    print(f"two hosts: {double['rms_before_cut_m']}; after the {CUT_S:.0f} s cut: max {double['cut_max_m']}, "
          f"back in {double['back_s']} s")

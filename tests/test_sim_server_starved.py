"""The real-time server under CPU starvation: with a renderer slowed to 60 ms per frame (CPU-bound,
holding the GIL like the real one mostly does), every AT datagram a client sends at 30 ms cadence
is read promptly, navdata keeps its 200 Hz, truth keeps publishing, late video frames are skipped
and counted; SIGTERM/SIGINT stop `dronehold sim` within 2 s even while rendering is slow.

`run_starved` is also the measurement used for the figures in docs/results.md (run this file as a
script: `python3 tests/test_sim_server_starved.py`)."""

import json
import os
import re
import select
import signal
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from dronehold.config import Settings
from dronehold.protocol import at
from dronehold.protocol.pave import PaveFramer
from dronehold.sim.core import SimDrone
from dronehold.sim.scene import Scene
from dronehold.sim.server import SimServer

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)

REPO = Path(__file__).resolve().parents[1]
SLOW_RENDER_S = 0.06


def _scene():
    s = Scene(light=0.6)
    s.add_room((6.0, 6.0, 3.0), floor="wood", walls="posters")
    return s


def slow_down(render, seconds=SLOW_RENDER_S):
    """render, then burn CPU until `seconds` have passed since the call (a slow machine's render)."""
    def slow(*args, **kw):
        t0 = time.perf_counter()
        img = render(*args, **kw)
        while time.perf_counter() - t0 < seconds:
            pass
        return img
    return slow


def _percentile(xs, q):
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(round(q / 100.0 * (len(xs) - 1))))]


def run_starved(tmp_dir: Path, *, slow_render_s: float | None, duration_s: float = 3.0, fps: int = 30) -> dict:
    """Run a SimServer in a thread with AT, navdata, video and truth clients; return the figures."""
    drone = SimDrone(_scene(), Settings(), seed=3, video=True, video_fps=fps)
    if slow_render_s:
        drone._renderer.render = slow_down(drone._renderer.render, slow_render_s)
    arrivals = {}                      # datagram bytes -> monotonic time the server applied it
    receive_at = drone.receive_at

    def recording_receive_at(data, t):
        arrivals[data] = time.monotonic()
        receive_at(data, t)
    drone.receive_at = recording_receive_at
    truth_file = tmp_dir / "truth.jsonl"
    srv = SimServer(drone, at_port=0, navdata_port=0, video_port=0, control_port=0,
                    truth_file=str(truth_file), truth_hz=50.0)
    th = threading.Thread(target=srv.serve, daemon=True)
    nav = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    nav.bind(("127.0.0.1", 0))
    nav.settimeout(0.2)
    cmd = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    video = None
    sent = {}
    cpu0 = os.times()
    th.start()
    try:
        nav.sendto(b"\x01\x00\x00\x00", ("127.0.0.1", srv.ports["navdata"]))
        enc = at.AtEncoder()
        for dg in at.pack_datagrams([enc.config("general:navdata_demo", "FALSE")]):
            cmd.sendto(dg, ("127.0.0.1", srv.ports["at"]))
        video = socket.create_connection(("127.0.0.1", srv.ports["video"]), timeout=0.2)
        ctl = socket.create_connection(("127.0.0.1", srv.ports["control"]), timeout=0.2)
        # full-mode navdata flowing: start measuring from here
        end = time.monotonic() + 10.0
        while time.monotonic() < end:
            try:
                if len(nav.recvfrom(65535)[0]) > 500:
                    break
            except socket.timeout:
                pass
        counts = {"navdata": 0, "video": 0}
        config = {"text": b"", "t_done": None}
        stop_readers = threading.Event()

        def read_navdata():
            while not stop_readers.is_set():
                try:
                    nav.recvfrom(65535)
                    counts["navdata"] += 1
                except socket.timeout:
                    pass

        def read_video():
            framer = PaveFramer()
            while not stop_readers.is_set():
                try:
                    counts["video"] += len(framer.feed(video.recv(65536)))
                except socket.timeout:
                    pass
        def read_config():          # the TCP 5559 dump after AT*CTRL=4, ending in a NUL
            while not stop_readers.is_set() and config["t_done"] is None:
                try:
                    config["text"] += ctl.recv(65536)
                except socket.timeout:
                    continue
                if config["text"].endswith(b"\0"):
                    config["t_done"] = time.monotonic()
        readers = [threading.Thread(target=read_navdata, daemon=True),
                   threading.Thread(target=read_video, daemon=True),
                   threading.Thread(target=read_config, daemon=True)]
        skipped0, frames0 = drone.counters.video_skipped_late, drone.counters.video_frames
        truth0 = srv.counters.truth_published
        for r in readers:
            r.start()
        t_start = time.monotonic()
        n = int(duration_s / 0.03)
        for k in range(n):          # 30 ms cadence, like the link's AT sender
            due = t_start + 0.03 * k
            while time.monotonic() < due:
                time.sleep(max(0.0, min(0.005, due - time.monotonic())))
            commands = [enc.pcmd(1, 0.0, 0.0, 0.0, 0.0)]
            if k == 10:
                commands.append(enc.ctrl(at.CTRL_GET_CONFIG))
                t_config_asked = time.monotonic()
            dg = at.pack_datagrams(commands)[0]
            sent[dg] = time.monotonic()
            cmd.sendto(dg, ("127.0.0.1", srv.ports["at"]))
        time.sleep(0.3)             # let the last ones arrive
        window_s = time.monotonic() - t_start
        stop_readers.set()
        for r in readers:
            r.join(2)
        cpu1 = os.times()
        skipped = drone.counters.video_skipped_late - skipped0
        frames = drone.counters.video_frames - frames0
        truth = srv.counters.truth_published - truth0
    finally:
        srv.stop()
        th.join(5)
        srv.close()
        nav.close()
        cmd.close()
        if video is not None:
            video.close()
            ctl.close()
    delays = [arrivals[dg] - t for dg, t in sent.items() if dg in arrivals]
    rows = [json.loads(line) for line in truth_file.read_text().splitlines()]
    truth_gaps = [b["t"] - a["t"] for a, b in zip(rows, rows[1:])]
    return {"at_sent": len(sent), "at_received": len(delays),
            "at_delay_p50_ms": 1e3 * statistics.median(delays) if delays else None,
            "at_delay_p99_ms": 1e3 * _percentile(delays, 99) if delays else None,
            "at_delay_max_ms": 1e3 * max(delays) if delays else None,
            "navdata_hz": counts["navdata"] / window_s, "video_fps_delivered": counts["video"] / window_s,
            "video_rendered_fps": frames / window_s, "video_skipped_late": skipped,
            "truth_hz": truth / window_s, "truth_max_gap_s": max(truth_gaps),
            "loop_max_gap_ms": 1e3 * srv.counters.loop_max_gap_s,
            "sim_lag_at_end_ms": 1e3 * (srv.now() - drone.time),
            "config_text": config["text"],
            "config_ms": None if config["t_done"] is None else 1e3 * (config["t_done"] - t_config_asked),
            "cpu_pct": 100.0 * ((cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)) / window_s}


@pytest.mark.slow
def test_starved_server_keeps_at_navdata_and_truth_on_time_and_drops_video(tmp_path):
    r = run_starved(tmp_path, slow_render_s=SLOW_RENDER_S, duration_s=3.0, fps=30)
    # every datagram is read, none waits behind a backlog (bounds generous for a loaded 2-core machine;
    # before the fix the server read 16 per wake and rendered in between: seconds behind)
    assert r["at_received"] == r["at_sent"] == 100, r
    assert r["at_delay_p99_ms"] < 300, r
    # 200 Hz full-mode navdata keeps its rate (it is generated on simulated time, so only a server
    # falling behind real time loses rate)
    assert 150 <= r["navdata_hz"] <= 230, r
    assert r["truth_hz"] >= 30 and r["truth_max_gap_s"] < 0.5, r
    # 30 fps at 60 ms per frame cannot be rendered: late frames are skipped and counted, some still go out
    assert r["video_skipped_late"] >= 20, r
    assert r["video_fps_delivered"] >= 3, r
    assert r["sim_lag_at_end_ms"] < 200, r
    # the config read-back on TCP 5559 works while starved
    text = r.pop("config_text")
    assert r["config_ms"] is not None and text.endswith(b"\0"), r
    assert b"general:navdata_demo = FALSE" in text and b"control:euler_angle_max = " in text


def _start_sim(extra_code: str, *args: str) -> subprocess.Popen:
    code = ("import sys, time\n" + extra_code +
            "from dronehold import cli\nsys.exit(cli.main(['sim'] + sys.argv[1:]))\n")
    p = subprocess.Popen([sys.executable, "-c", code, "--at-port", "0", "--navdata-port", "0", "--video-port", "0",
                          "--control-port", "0", "--fps", "30", *args],
                         cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    ready, _, _ = select.select([p.stdout], [], [], 60.0)     # a start-up that hangs fails, not hangs
    if not ready:
        p.kill()
        p.wait()
        pytest.fail("dronehold sim printed nothing within 60 s")
    line = p.stdout.readline()
    assert "listening on" in line, (line, p.stderr.read() if p.poll() is not None else "")
    return p


SLOW_RENDERER = (
    "from dronehold.sim import render\n"
    "_render = render.Renderer.render\n"
    "def _slow(self, *a, **k):\n"
    "    t0 = time.perf_counter(); img = _render(self, *a, **k)\n"
    f"    while time.perf_counter() - t0 < {SLOW_RENDER_S}: pass\n"
    "    return img\n"
    "render.Renderer.render = _slow\n")


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_stops_the_sim_within_2_s_while_rendering_is_slow(signum):
    p = _start_sim(SLOW_RENDERER)
    try:
        time.sleep(1.0)             # deep in the render/catch-up loop by now
        assert p.poll() is None
        t0 = time.monotonic()
        p.send_signal(signum)
        rc = p.wait(10)
        took = time.monotonic() - t0
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    err = p.stderr.read()
    p.stdout.close()
    p.stderr.close()
    assert rc == 0 and "Traceback" not in err, err
    assert took < 2.0, f"took {took:.2f} s to stop"
    # it reports what it did on the way out, including the frames it skipped to keep real time
    assert re.search(r"\d+ frames skipped to keep real time", err), err


@pytest.mark.slow
def test_seconds_is_honoured_while_rendering_is_slow():
    p = _start_sim(SLOW_RENDERER, "--seconds", "1.5")
    t0 = time.monotonic()            # it prints "listening" just before serving (start-up is not timed)
    try:
        rc = p.wait(10)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    took = time.monotonic() - t0
    p.stdout.close()
    p.stderr.close()
    assert rc == 0 and took < 1.5 + 2.0, took


if __name__ == "__main__":
    import tempfile
    for slow in (None, SLOW_RENDER_S):
        with tempfile.TemporaryDirectory() as d:
            fig = run_starved(Path(d), slow_render_s=slow, duration_s=float(os.environ.get("DURATION_S", "6")))
        fig.pop("config_text")
        print(f"slow_render_s={slow}: " + ", ".join(f"{k}={v:.1f}" if isinstance(v, float) else f"{k}={v}"
                                                     for k, v in fig.items()), flush=True)

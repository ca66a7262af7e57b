"""`dronehold bench sim [--json] [--seconds S]`: what the simulated drone costs.

Prints render ms/frame per shipped scene (the camera moving through the scene),
H.264 encode ms/frame, lockstep speed (simulated seconds per wall second, with
and without video), and the CPU share of a real `dronehold sim` process at
30 fps with full-mode navdata (200 Hz) and one video client, measured from the
child's rusage; and FAST-20 corner counts of each scene after H.264 next to the
real drone's capture (`video-pave64.bin`, ~180). Figures only; nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import resource
import socket
import subprocess
import sys
import threading
import time

import numpy as np

from dronehold.camera import Camera
from dronehold.config import SCENES_DIR, Settings
from dronehold.geometry import T_world_from_cam
from dronehold.protocol import at
from dronehold.sim.core import SimDrone
from dronehold.bench.pilot import Pilot
from dronehold.sim.render import Renderer
from dronehold.sim.scene import Scene
from dronehold.sim.video import VideoEncoder

SCENES = ("room", "facade", "corridor")


def _poses(n: int) -> list[np.ndarray]:
    out = []
    for i in range(n):
        a = 2 * math.pi * i / n
        out.append(T_world_from_cam(np.array([0.3 * math.sin(a), 0.3 * math.cos(a), 0.9 + 0.1 * math.sin(2 * a)]),
                                    0.05 * math.sin(a), -0.05 * math.cos(a), 0.4 * math.sin(a), 0.2))
    return out


def bench_render(frames: int) -> dict:
    cam = Camera.from_settings(Settings().camera)
    poses = _poses(frames)
    res = {}
    for name in SCENES:
        r = Renderer(Scene.load(SCENES_DIR / f"{name}.toml"), cam)
        r.render(poses[0])
        t0 = time.perf_counter()
        imgs = [r.render(T, angular_rate_rad_s=(0.0, 0.3, 0.0), noise_seed=i) for i, T in enumerate(poses)]
        res[name] = (time.perf_counter() - t0) / frames * 1e3
        if name == "room":
            room_imgs = imgs
    enc = VideoEncoder(30)
    t0 = time.perf_counter()
    sizes = [len(enc.encode(img, i, i * 33)) for i, img in enumerate(room_imgs)]
    encode_ms = (time.perf_counter() - t0) / frames * 1e3
    return {"render_ms": res, "encode_ms": encode_ms, "bitrate_mbit_s": sum(sizes) * 8 * 30 / frames / 1e6}


def _real_capture_frames() -> list[np.ndarray]:
    """Decoded frames of the real drone's capture video-pave64.bin, if the shared data is here."""
    import os
    from pathlib import Path

    import av

    from dronehold.config import REPO_ROOT
    from dronehold.protocol.pave import PaveFramer
    env = os.environ.get("DRONEHOLD_SHARED")
    for base in ([Path(env)] if env else []) + [REPO_ROOT.parent / "shared", Path("/work/shared")]:
        f = base / "data" / "ardrone2" / "video-pave64.bin"
        if f.exists():
            codec = av.CodecContext.create("h264", "r")
            frames = []
            for h, payload in PaveFramer().feed(f.read_bytes()):
                try:
                    frames += [fr.to_ndarray(format="gray")[:360] for fr in codec.decode(av.Packet(payload))]
                except av.error.InvalidDataError:
                    pass   # P frames before the first IDR
            return frames
    return []


def bench_fast_corners() -> dict:
    """FAST-20 corners per frame: each scene rendered, H.264-encoded and decoded, vs the real capture."""
    import av
    import cv2
    fast = cv2.FastFeatureDetector_create(20)
    cam = Camera.from_settings(Settings().camera)
    out = {}
    real = _real_capture_frames()
    if real:
        out["real_capture"] = float(np.mean([len(fast.detect(f)) for f in real]))
    for name in SCENES:
        r = Renderer(Scene.load(SCENES_DIR / f"{name}.toml"), cam)
        enc, dec = VideoEncoder(30), av.CodecContext.create("h264", "r")
        counts = []
        for i, T in enumerate(_poses(20)):
            rec = enc.encode(r.render(T, noise_seed=i), i, i * 33)
            for fr in dec.decode(av.Packet(rec[64:])):
                counts.append(len(fast.detect(fr.to_ndarray(format="gray")[:360])))
        out[name] = float(np.mean(counts))
    return out


def bench_lockstep(seconds: float) -> dict:
    out = {}
    for video in (False, True):
        d = SimDrone.from_scene_file(SCENES_DIR / "room.toml", Settings(), seed=1, video=video)
        p = Pilot(d)
        p.configure(navdata_demo=False)
        p.takeoff()
        t0 = time.perf_counter()
        p.fly(seconds)
        out["with_video" if video else "no_video"] = seconds / (time.perf_counter() - t0)
    return out


def _proc_cpu_s(pid: int) -> float | None:
    """utime + stime of a live process (Linux /proc), seconds."""
    import os
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def bench_server_cpu(seconds: float) -> dict:
    """CPU share of a real `dronehold sim` child: 30 fps video to one client, full navdata."""
    cmd = [sys.executable, "-m", "dronehold", "sim", "--fps", "30", "--seconds", str(seconds + 2.0),
           "--at-port", "0", "--navdata-port", "0", "--video-port", "0", "--control-port", "0"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = proc.stdout.readline()
    m = re.search(r"AT udp/(\d+), navdata udp/(\d+), video tcp/(\d+)", line)
    if not m:
        proc.kill()
        proc.wait()
        return {"error": f"simulator did not start: {line.strip()!r}"}
    at_port, nav_port, video_port = (int(x) for x in m.groups())
    got = {"video_bytes": 0, "navdata": 0, "video_records": 0}
    stop = threading.Event()

    def video_reader():
        try:
            with socket.create_connection(("127.0.0.1", video_port), timeout=2.0) as s:
                while not stop.is_set():
                    try:
                        data = s.recv(1 << 16)
                    except socket.timeout:
                        continue
                    if not data:
                        return
                    got["video_bytes"] += len(data)
                    got["video_records"] += data.count(b"PaVE")   # a signature split by a chunk boundary is rare
        except OSError:
            return

    th = threading.Thread(target=video_reader, daemon=True)
    th.start()
    nav = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    nav.bind(("127.0.0.1", 0))
    nav.setblocking(False)
    cmd_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    enc = at.AtEncoder()
    nav.sendto(b"\x01\x00\x00\x00", ("127.0.0.1", nav_port))
    for dg in at.pack_datagrams([enc.config("general:navdata_demo", "FALSE")]):
        cmd_sock.sendto(dg, ("127.0.0.1", at_port))
    t_start = time.monotonic()
    t_end = t_start + seconds
    acked = False
    cpu_mark = None    # (wall, cpu) once the simulator is in its steady state
    while time.monotonic() < t_end:
        if cpu_mark is None and time.monotonic() - t_start > 1.0:
            c = _proc_cpu_s(proc.pid)
            cpu_mark = None if c is None else (time.monotonic(), c)
        cmds = [enc.ctrl(at.CTRL_ACK)] if not acked else []
        acked = acked or got["navdata"] > 20
        cmds += [enc.ref(False), enc.pcmd(0, 0, 0, 0, 0)]
        for dg in at.pack_datagrams(cmds):
            cmd_sock.sendto(dg, ("127.0.0.1", at_port))
        time.sleep(0.03)
        while True:
            try:
                nav.recvfrom(65535)
                got["navdata"] += 1
            except BlockingIOError:
                break
    steady = None
    if cpu_mark is not None:
        c = _proc_cpu_s(proc.pid)
        if c is not None:
            steady = 100.0 * (c - cpu_mark[1]) / (time.monotonic() - cpu_mark[0])
    stop.set()
    try:
        proc.wait(timeout=90)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        return {"error": "the simulator did not stop within 90 s of its --seconds (machine overloaded?)"}
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    wall = seconds + 2.0
    return {"cpu_pct_of_one_core": steady if steady is not None else 100.0 * cpu / wall,
            "cpu_pct_including_startup": 100.0 * cpu / wall, "navdata_hz": got["navdata"] / seconds,
            "video_mbit_s": got["video_bytes"] * 8 / seconds / 1e6, "video_fps": got["video_records"] / seconds,
            "seconds": wall}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold bench sim", description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    ap.add_argument("--frames", type=int, default=60, help="frames per render/encode measurement")
    ap.add_argument("--seconds", type=float, default=8.0, help="length of the server CPU measurement")
    ap.add_argument("--no-server", action="store_true", help="skip the real-time server CPU measurement")
    args = ap.parse_args(argv)
    import cv2
    cv2.setNumThreads(1)     # the figures are for one core
    res = {"render": bench_render(max(5, args.frames)), "fast20_corners": bench_fast_corners(),
           "lockstep_x_realtime": bench_lockstep(5.0)}
    if not args.no_server:
        res["server"] = bench_server_cpu(max(2.0, args.seconds))
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    r = res["render"]
    print("simulator benchmark (one core per figure)")
    for name, ms in r["render_ms"].items():
        print(f"  render {name:<9} {ms:6.1f} ms/frame")
    print(f"  H.264 encode     {r['encode_ms']:6.1f} ms/frame  ({r['bitrate_mbit_s']:.2f} Mbit/s at 30 fps)")
    fc = res["fast20_corners"]
    print("  FAST-20 corners  " + ", ".join(f"{k} {v:.0f}" for k, v in fc.items()) + "  (after H.264)")
    ls = res["lockstep_x_realtime"]
    print(f"  lockstep         {ls['no_video']:6.1f}x real time without video, {ls['with_video']:.1f}x with 30 fps video")
    if "server" in res:
        s = res["server"]
        if "error" in s:
            print(f"  server           {s['error']}")
        else:
            print(f"  server CPU       {s['cpu_pct_of_one_core']:6.1f} % of one core at 30 fps + full navdata, steady state "
                  f"({s['cpu_pct_including_startup']:.0f} % with start-up; {s['navdata_hz']:.0f} Hz navdata, "
                  f"{s['video_fps']:.0f} fps / {s['video_mbit_s']:.2f} Mbit/s video received; frames the machine "
                  f"cannot render in time are skipped)")
    return 0

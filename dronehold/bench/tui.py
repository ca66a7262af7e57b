"""`python3 -m dronehold.bench.tui`: does the TUI keep up with 10 Hz telemetry?

Runs the real OperatorApp headless against the in-memory FakeClient fed with
`sample_telemetry` at a given rate (10 Hz = the daemon's default
telemetry_hz, plus faster rates for headroom) and prints, per rate: frames
rendered per second (renders of the trajectory and camera panes, which redraw
once per telemetry message), how many messages were processed, the backlog
left, the queue delay (fed -> taken by the app, p50 / max) and CPU use; then
the cost of drawing one frame of each pane at 80x24 and 160x48 sizes. Frames
are counted over the whole run (feed + draining the queue), so a feed that is
kept up with shows one frame per message. Figures only, no assertions (tests
never time things). Mind the machine's load when reading them.
"""

from __future__ import annotations

import argparse
import asyncio
import time

import numpy as np

from dronehold import config
from dronehold.tui.app import OperatorApp
from dronehold.tui.camera_view import CameraView, render_camera
from dronehold.tui.fake import FakeClient, sample_telemetry
from dronehold.tui.indicators import render_indicators
from dronehold.tui.trajectory import TrajectoryView, render_trajectory


async def measure(hz: float, seconds: float, size: tuple[int, int]) -> dict:
    client = FakeClient()
    app = OperatorApp(config.Settings(), client=client)
    async with app.run_test(size=size) as pilot:
        loop = asyncio.get_running_loop()
        traj, cam = app.query_one(TrajectoryView), app.query_one(CameraView)
        await pilot.pause()
        r_traj, r_cam, cpu0 = traj.renders, cam.renders, time.process_time()
        t0 = loop.time()
        step = 0
        while True:
            due = t0 + step / hz
            now = loop.time()
            if due - t0 >= seconds:
                break
            if due > now:
                await asyncio.sleep(due - now)
            client.feed(sample_telemetry(step, hz))
            step += 1
        for _ in range(500):            # let the app take what is still queued
            if client.pending() == 0:
                break
            await asyncio.sleep(0.01)
        await pilot.pause()
        elapsed = loop.time() - t0
        cpu = time.process_time() - cpu0
        delays = np.array(client.t_taken) - np.array(client.t_fed[: len(client.t_taken)])
        frames = traj.renders - r_traj
        return {"hz": hz, "fed": step, "taken": len(client.t_taken), "backlog": client.pending(),
                "view_updates": app.view.n_telemetry, "frames": frames, "elapsed_s": elapsed,
                "traj_fps": frames / elapsed, "cam_fps": (cam.renders - r_cam) / elapsed,
                "delay_p50_ms": float(np.median(delays) * 1e3),
                "delay_max_ms": float(delays.max() * 1e3), "cpu_pct": 100.0 * cpu / elapsed}


def pane_costs(repeat: int = 50) -> list[str]:
    tel = sample_telemetry(200)
    out = []
    for name, (tw, th, iw, cw, ch) in {"80x24": (37, 18, 42, 42, 8), "160x48": (95, 42, 64, 64, 27)}.items():
        costs = []
        for fn in (lambda: render_trajectory(tw, th, tel), lambda: render_indicators(iw, tel, 10.0),
                   lambda: render_camera(cw, ch, tel, True)):
            t = time.perf_counter()
            for _ in range(repeat):
                fn()
            costs.append((time.perf_counter() - t) / repeat * 1e3)
        out.append(f"  {name:>7}: trajectory {costs[0]:.2f} ms, indicators {costs[1]:.2f} ms, "
                   f"camera {costs[2]:.2f} ms per frame")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m dronehold.bench.tui", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rates", type=float, nargs="+", default=[10.0, 30.0, 60.0])
    ap.add_argument("--size", default="160x48", help="terminal size COLSxROWS")
    args = ap.parse_args(argv)
    cols, rows = (int(v) for v in args.size.lower().split("x"))
    print(f"TUI frame rate under a fake telemetry feed, headless {cols}x{rows}, {args.seconds:g} s per rate")
    for hz in args.rates:
        r = asyncio.run(measure(hz, args.seconds, (cols, rows)))
        print(f"  feed {r['hz']:5.1f} Hz: {r['frames']} frames for {r['taken']} messages in {r['elapsed_s']:.2f} s: "
              f"trajectory {r['traj_fps']:5.1f} fps, camera {r['cam_fps']:5.1f} fps, "
              f"processed {r['taken']}/{r['fed']} (backlog {r['backlog']}), "
              f"queue delay p50 {r['delay_p50_ms']:.1f} ms max {r['delay_max_ms']:.1f} ms, CPU {r['cpu_pct']:.0f} %")
    print("pane drawing cost (pure renderers):")
    print("\n".join(pane_costs()))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

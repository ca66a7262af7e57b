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

`--layout map|split --map-points N` shows the 3D map view (key M) with an
N-point map summary (`fake.sample_map_view`, the daemon's own summarizer)
fed at 2 Hz beside the telemetry, and counts the map pane's frames. `--api`
adds what the map summary costs the daemon: the API stage with the map view
on and off — its CPU (thread time, load-independent) per second and the
telemetry bytes per second, the encoding included as the api process does it —
under a synthetic 5000-point map that grows by 50 points five times a second,
and with `--api-seeds` in lockstep hold flights (the real mapper).
"""

from __future__ import annotations

import argparse
import asyncio
import time

import numpy as np

from dronehold import config, messages
from dronehold.api.stage import ApiStage
from dronehold.mapview import MapScene
from dronehold.messages import MapUpdate, Message, State
from dronehold.tui.app import OperatorApp
from dronehold.tui.camera_view import CameraView, render_camera
from dronehold.tui.fake import MAP_EVERY, FakeClient, sample_map_update, sample_map_view, sample_telemetry
from dronehold.tui.indicators import render_indicators
from dronehold.tui.map_view import MapPane, Orbit, render_map, scene_from
from dronehold.tui.trajectory import TrajectoryView, render_trajectory


async def measure(hz: float, seconds: float, size: tuple[int, int], layout: str = "camera",
                  map_points: int = 0) -> dict:
    client = FakeClient()
    app = OperatorApp(config.Settings(), client=client)
    map_view = sample_map_view(map_points) if map_points else None
    async with app.run_test(size=size) as pilot:
        loop = asyncio.get_running_loop()
        traj, cam = app.query_one(TrajectoryView), app.query_one(CameraView)
        app.set_map_layout(layout)
        mp = app.query_one("#map_split" if layout == "split" else "#map_side", MapPane)
        await pilot.pause()
        r_traj, r_cam, r_map, cpu0 = traj.renders, cam.renders, mp.renders, time.process_time()
        t0 = loop.time()
        step = 0
        while True:
            due = t0 + step / hz
            now = loop.time()
            if due - t0 >= seconds:
                break
            if due > now:
                await asyncio.sleep(due - now)
            if map_view is not None and step % MAP_EVERY == 0:
                client.feed(map_view)       # building it is the daemon's work, not the TUI's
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
                "map_fps": (mp.renders - r_map) / elapsed, "map_shown": app.view.map.n_points,
                "delay_p50_ms": float(np.median(delays) * 1e3),
                "delay_max_ms": float(delays.max() * 1e3), "cpu_pct": 100.0 * cpu / elapsed,
                # the whole app's CPU (messages, every pane, textual's compositing) per frame drawn:
                # what a loaded machine cannot inflate much, and 1000 / it = the frame rate one free core allows
                "cpu_ms_per_frame": 1e3 * cpu / max(frames, 1)}


def pane_costs(repeat: int = 50, map_points: int = 2000) -> list[str]:
    tel = sample_telemetry(200)
    scene = MapScene()
    scene.apply(sample_map_view(map_points))
    trail = [(float(x), float(y), 1.0) for x, y in zip(tel.trajectory[::2], tel.trajectory[1::2])]
    map_scene = scene_from(scene, trail, tel)
    orbit = Orbit()
    out = []
    # pane sizes in cells: trajectory, indicators width, camera, map (in the camera's place at 80x24,
    # beside the trajectory at 160x48)
    for name, (tw, th, iw, cw, ch, mw, mh) in {"80x24": (37, 18, 42, 42, 8, 42, 8),
                                               "160x48": (95, 42, 64, 64, 27, 47, 42)}.items():
        costs = []
        for fn in (lambda: render_trajectory(tw, th, tel), lambda: render_indicators(iw, tel, 10.0),
                   lambda: render_camera(cw, ch, tel, True), lambda: render_map(mw, mh, map_scene, orbit)):
            t = time.thread_time()         # CPU time: a loaded machine does not inflate it
            for _ in range(repeat):
                fn()
            costs.append((time.thread_time() - t) / repeat * 1e3)
        out.append(f"  {name:>7}: trajectory {costs[0]:.2f} ms, indicators {costs[1]:.2f} ms, "
                   f"camera {costs[2]:.2f} ms, map ({map_points} points) {costs[3]:.2f} ms per frame")
    return out


class _MeasuredApi(ApiStage):
    """The API stage with its outputs encoded as the api process does, bytes counted per type."""

    def __init__(self, settings: config.Settings) -> None:
        super().__init__(settings)
        self.bytes_out: dict[str, int] = {}

    def tick(self, now: float) -> list[Message]:
        out = super().tick(now)
        for msg in out:
            self.bytes_out[msg.TYPE] = self.bytes_out.get(msg.TYPE, 0) + len(messages.encode(msg))
        return out


def _api_flight(settings: config.Settings, seed: int, seconds: float) -> dict:
    from dronehold.bench import hold as bench_hold
    from dronehold.runtime.lockstep import DEFAULT_STAGES

    api = _MeasuredApi(bench_hold.variant_settings(settings, "dronehold"))
    stages = [s for s in DEFAULT_STAGES if not s.endswith(":ApiStage")] + [api]
    trace = bench_hold.fly(settings, config.SCENES_DIR / "room.toml", bench_hold.PROFILES["calm"], "dronehold",
                           seed, push_m=0.0, push_dir_deg=90.0, duration_s=seconds, stages=stages)
    frames = trace.compute.get("pipeline", {}).get("frames", 0)
    cpu_ms = trace.compute["api"]["cpu_ms_per_frame"] * frames
    return {"cpu_pct": cpu_ms / 10.0 / trace.sim_s, "kb_s": {k: v / 1e3 / trace.sim_s for k, v in api.bytes_out.items()},
            "points": len(api.map_summary.points), "summaries": api.map_summary.summaries}


def _api_synthetic(settings: config.Settings, seconds: float = 60.0) -> dict:
    """A 5000-point map growing by 50 points at 5 Hz, telemetry at 10 Hz: the bound at work."""
    api = _MeasuredApi(settings)
    api.handle(sample_map_update(5000))
    rng = np.random.default_rng(5)
    next_id = 5000
    cpu0 = time.thread_time()
    for k in range(int(seconds * 10)):
        now = k / 10.0
        api.handle(State(t=now, scale=1.0 + 0.002 * k))
        if k % 2 == 0:
            ids = list(range(next_id, next_id + 50))
            next_id += 50
            api.handle(MapUpdate(t=now, map_id=1, point_ids=ids, point_xyz=rng.uniform(-4, 4, 150).tolist()))
        api.tick(now)
    cpu = time.thread_time() - cpu0
    return {"cpu_pct": 100.0 * cpu / seconds, "kb_s": {k: v / 1e3 / seconds for k, v in api.bytes_out.items()},
            "points": len(api.map_summary.points), "summaries": api.map_summary.summaries}


def _api_line(label: str, r: dict) -> str:
    return (f"  {label}: api CPU {r['cpu_pct']:.2f} % of a core, telemetry {r['kb_s'].get('telemetry', 0.0):.1f} kB/s, "
            f"map_view {r['kb_s'].get('map_view', 0.0):.2f} kB/s ({r['summaries']} summaries, map {r['points']} points)")


def api_costs(seeds: list[int], seconds: float) -> list[str]:
    """The API stage with the map view on and off: a synthetic growing map, then
    lockstep flights for `seeds` (each flight is a full pipeline run: slow)."""
    out = []
    runs = {}
    for label, hz in (("on ", 2.0), ("off", 0.0)):
        settings = config.Settings().replace(runtime={"map_view_hz": hz})
        runs[label] = _api_synthetic(settings)
        out.append(_api_line(f"synthetic 5000 points +250/s, map view {label}", runs[label]))
    out.append(f"  map view's share: {runs['on ']['cpu_pct'] - runs['off']['cpu_pct']:.2f} % of a core")
    for seed in seeds:
        for label, hz in (("on ", 2.0), ("off", 0.0)):
            settings = config.Settings().replace(runtime={"map_view_hz": hz})
            out.append(_api_line(f"flight seed {seed}, map view {label}", _api_flight(settings, seed, seconds)))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m dronehold.bench.tui", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--rates", type=float, nargs="+", default=[10.0, 30.0, 60.0])
    ap.add_argument("--size", default="160x48", help="terminal size COLSxROWS")
    ap.add_argument("--layout", default="camera", choices=("camera", "map", "split"),
                    help="map: the 3D map in the camera's place; split: beside the trajectory")
    ap.add_argument("--map-points", type=int, default=2000, help="points of the fake map summary (0 = none)")
    ap.add_argument("--api", action="store_true", help="also the map summary's cost in the API stage")
    ap.add_argument("--api-seeds", type=int, nargs="*", default=[], help="--api: also lockstep flights with these seeds")
    ap.add_argument("--api-seconds", type=float, default=20.0, help="HOLD seconds per --api flight")
    args = ap.parse_args(argv)
    cols, rows = (int(v) for v in args.size.lower().split("x"))
    print(f"TUI frame rate under a fake telemetry feed, headless {cols}x{rows}, layout {args.layout}, "
          f"{args.map_points}-point map, {args.seconds:g} s per rate")
    for hz in args.rates:
        r = asyncio.run(measure(hz, args.seconds, (cols, rows), args.layout, args.map_points))
        map_fps = f"map {r['map_fps']:5.1f} fps ({r['map_shown']} points), " if args.layout != "camera" else ""
        print(f"  feed {r['hz']:5.1f} Hz: {r['frames']} frames for {r['taken']} messages in {r['elapsed_s']:.2f} s: "
              f"trajectory {r['traj_fps']:5.1f} fps, camera {r['cam_fps']:5.1f} fps, {map_fps}"
              f"processed {r['taken']}/{r['fed']} (backlog {r['backlog']}), "
              f"queue delay p50 {r['delay_p50_ms']:.1f} ms max {r['delay_max_ms']:.1f} ms, CPU {r['cpu_pct']:.0f} %, "
              f"{r['cpu_ms_per_frame']:.1f} ms CPU per frame")
    print("pane drawing cost (pure renderers, CPU time per frame):")
    print("\n".join(pane_costs(map_points=max(args.map_points, 1))))
    if args.api:
        print("map summary in the API stage (CPU is thread time, encoding included; flights: lockstep, room, calm):")
        print("\n".join(api_costs(args.api_seeds, args.api_seconds)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

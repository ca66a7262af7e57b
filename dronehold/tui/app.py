"""`dronehold tui`: the operator's terminal, a textual app that is a client of
the daemon's operator API and telemetry (through `dronehold.client.AsyncClient`,
or any object with its `request` / `next_telemetry` / `close` coroutines — the
tests pass `dronehold.tui.fake.FakeClient`). It never talks to the drone.

Layout (usable at 80x24 over SSH, roomier from 120 columns): a status line;
the top-down trajectory (trajectory.py) beside the indicators (indicators.py)
and the camera (camera_view.py); the event log (event_log.py); a footer with
the keys, emergency first. Key M switches the layout: the camera (default),
the 3D map (map_view.py) in the camera's place, or the map as a third pane
beside the trajectory with the camera kept. Keys come from keys.py and are
handled by the app before any widget or screen, so they work with the help
overlay open.

Requests go out one at a time over the client's single DEALER socket (the
client matches replies by id and would drop a reply another coroutine was
waiting for): emergency first, then other commands in order, then the newest
teleop only — a held key repeats, so older teleops are worth nothing, and a
teleop older than `tui.release_s` when its turn comes is dropped rather than
sent late. When repeats stop for `tui.release_s` the app sends a zero teleop.
No telemetry for `tui.no_telemetry_s` -> NO TELEMETRY / DISCONNECTED, with
every pane blanked.
"""

from __future__ import annotations

import argparse
import asyncio
import inspect
import time
from collections import deque
from typing import Any, Callable, TextIO

from rich.style import Style
from rich.text import Text
from textual import events
from textual.app import App, ComposeResult
from textual.containers import Horizontal, Vertical
from textual.css.query import NoMatches
from textual.widgets import Static

from dronehold import config
from dronehold.errors import DroneholdError
from dronehold.messages import MapView, Telemetry
from dronehold.tui import keys
from dronehold.tui.camera_view import CameraView
from dronehold.tui.event_log import EventLog
from dronehold.tui.help import HelpScreen
from dronehold.tui.indicators import Indicators
from dronehold.tui.map_view import TURN_STEP_DEG, ZOOM_STEP, MapPane, Orbit, scene_from
from dronehold.tui.start import StartChoice, StartScreen, choice_from_options
from dronehold.tui.trajectory import TrajectoryView
from dronehold.tui.view import LogEntry, OperatorView

WIDE_COLUMNS = 120          # from here on the side column and the log grow
TICK_S = 0.05               # release / disconnect checks
MAP_LAYOUTS = ("camera", "map", "split")   # key M cycles: camera | map in the camera's place | map beside the trajectory


class OperatorApp(App[None]):
    TITLE = "dronehold"
    CSS = """
    Screen { layout: vertical; }
    #status { height: 1; background: $boost; }
    #main { height: 1fr; }
    #trajectory { width: 1fr; border-right: solid $primary-darken-2; }
    #side { width: 42; max-width: 55%; }
    #indicators { height: auto; }
    #camera { height: 1fr; }
    #map_side { height: 1fr; display: none; }
    #map_split { width: 1fr; display: none; border-right: solid $primary-darken-2; }
    Screen.layout-map #camera { display: none; }
    Screen.layout-map #map_side { display: block; }
    Screen.layout-split #map_split { display: block; }
    #log { height: 4; border-top: solid $primary-darken-2; }
    #footer { height: 1; }
    Screen.wide #side { width: 64; }
    Screen.wide #log { height: 9; }
    """

    def __init__(self, settings: config.Settings | None = None, client: Any = None,
                 client_factory: Callable[[], Any] | None = None, *, start: StartChoice | None = None,
                 interactive: bool = False, on_start: Callable[[StartChoice], None] | None = None,
                 clock: Callable[[], float] = time.monotonic, tick_s: float | None = TICK_S,
                 log_file: TextIO | None = None) -> None:
        super().__init__()
        if client is None and client_factory is None:
            raise DroneholdError("OperatorApp needs a client or a client_factory")
        self.settings = settings if settings is not None else config.Settings()
        self.client = client
        self.client_factory = client_factory
        self.start_choice = start or StartChoice("flight", self.settings.application.replay_file)
        self.interactive = interactive
        self.on_start = on_start
        self.clock = clock
        self.tick_s = tick_s
        self.log_file = log_file
        self.view = OperatorView(self.settings.tui.no_telemetry_s, clock(),
                                 sink=self._write_log if log_file is not None else None)
        self.started = not interactive
        # request queue (see the module docstring)
        self._urgent: deque[tuple[str, dict]] = deque()
        self._commands: deque[tuple[str, dict]] = deque()
        self._teleop: tuple[dict, float] | None = None
        self._wake = asyncio.Event()
        self._motion_active = False
        self._last_motion_t = 0.0
        self._teleop_failing = False
        self._shown_logged = -1
        self._shown_connected: bool | None = None
        self.teleops_dropped = 0
        self._closing = False
        self.rtt_ms: float | None = None     # round trip of the last answered request
        self.startup_error = ""              # why the client could not be created (main reports it)
        self.orbit = Orbit()                 # shared by both map panes
        self.map_layout = "camera"

    def _write_log(self, entry: LogEntry) -> None:
        """The event log, also to the --log file (a record of the session; scripts grep it)."""
        try:
            self.log_file.write(f"{time.strftime('%Y-%m-%dT%H:%M:%S')} {entry.t_s:8.1f}s {entry.severity:<8} "
                                f"{entry.source}: {entry.text}\n")
            self.log_file.flush()
        except (OSError, ValueError):       # disk full, file closed: the screen still has it
            pass

    # ------------------------------------------------------------------ layout

    def compose(self) -> ComposeResult:
        yield Static(id="status")
        with Horizontal(id="main"):
            yield TrajectoryView(id="trajectory")
            yield MapPane(self.orbit, id="map_split")
            with Vertical(id="side"):
                yield Indicators(id="indicators")
                yield CameraView((self.settings.camera.width, self.settings.camera.height),
                                 self.settings.tui.show_points, id="camera")
                yield MapPane(self.orbit, id="map_side")
        yield EventLog(id="log")
        yield Static(self._footer(), id="footer")

    @staticmethod
    def _footer() -> Text:
        t = Text(f" {keys.FOOTER_EMERGENCY} ", Style(color="white", bgcolor="red", bold=True))
        t.append(" " + keys.FOOTER, Style(dim=True))
        t.no_wrap = True
        t.overflow = "ellipsis"
        return t

    async def on_mount(self) -> None:
        if self.client is None:
            try:
                self.client = self.client_factory()
            except DroneholdError as exc:    # bad endpoint, keys refused, ...: leave, then report
                self.startup_error = str(exc)
                self.exit(return_code=1)
                return
        self.screen.set_class(self.size.width >= WIDE_COLUMNS, "wide")
        self.run_worker(self._telemetry_loop(), group="telemetry", exit_on_error=False)
        self.run_worker(self._request_loop(), group="requests", exit_on_error=False)
        if self.tick_s:
            self.set_interval(self.tick_s, self.tick)
        self.refresh_view()
        if self.interactive:
            self.push_screen(StartScreen(self.start_choice), self._started)
        else:
            self._started(self.start_choice)

    def _started(self, choice: StartChoice | None) -> None:
        self.start_choice = choice or self.start_choice
        self.started = True
        self.view.add_log(self.clock(), "info", "tui", f"start: {self.start_choice.mode} {self.start_choice.name}")
        if self.on_start is not None:
            self.on_start(self.start_choice)
        self.refresh_view()

    def on_resize(self, event: events.Resize) -> None:
        self.screen.set_class(event.size.width >= WIDE_COLUMNS, "wide")

    async def on_unmount(self) -> None:
        self._closing = True                 # the panes are gone: log, do not draw
        if self.client is not None:
            if self._motion_active:          # quitting with a key held: stop now, not at the expiry
                self._motion_active = False
                await self._send("teleop", keys.zero_teleop(), self.settings.tui.release_s)
            result = self.client.close()
            if inspect.isawaitable(result):
                await result

    # ------------------------------------------------------------------ telemetry

    async def _telemetry_loop(self) -> None:
        while True:
            try:
                msg = await self.client.next_telemetry(0.25)
            except DroneholdError as exc:
                self.view.add_log(self.clock(), "error", "tui", f"telemetry: {exc}")
                await asyncio.sleep(0.25)
                continue
            if msg is not None:
                try:
                    self.handle_message(msg)
                except Exception as exc:     # a drawing bug must not stop the telemetry (logged, visible)
                    self.view.add_log(self.clock(), "error", "tui", f"cannot show {type(msg).__name__}: "
                                      f"{type(exc).__name__}: {exc}")

    def handle_message(self, msg: object) -> None:
        self.view.on_message(msg, self.clock())
        self.refresh_view(telemetry=isinstance(msg, Telemetry), map_changed=isinstance(msg, MapView))

    def tick(self) -> None:
        """Periodic: zero teleop after the last repeat; the disconnect check."""
        now = self.clock()
        if self._motion_active and now - self._last_motion_t >= self.settings.tui.release_s:
            self._motion_active = False
            self._queue_teleop(keys.zero_teleop(), now)
        connected = self.view.check(now)
        if connected != self._shown_connected or not connected or self.view.n_logged != self._shown_logged:
            self.refresh_view()

    def refresh_view(self, telemetry: bool = False, map_changed: bool = False) -> None:
        """Push the view into the panes. Panes redraw only when their input changed."""
        if not self.is_mounted or self._closing:
            return
        try:
            status_line = self.query_one("#status", Static)
        except NoMatches:        # a late timer while the screen is torn down at exit
            return
        now = self.clock()
        connected = self.view.connected(now)
        live = self.view.live(now)
        if telemetry or map_changed or connected != self._shown_connected:
            status = "" if connected else self._disconnected_text(now)
            if telemetry or connected != self._shown_connected:
                self.query_one(TrajectoryView).show(live, status)
                self.query_one(Indicators).show(live, self.view.rate_hz(), self.rtt_ms)
                self.query_one(CameraView).show(live, "DISCONNECTED" if self.view.t_received is not None
                                                else "WAITING FOR TELEMETRY")
            scene = scene_from(self.view.map, list(self.view.trail3d), live) if live is not None else None
            for pane in self.query(MapPane):
                pane.show(scene, status)
            self._shown_connected = connected
        if self.view.n_logged != self._shown_logged:
            self.query_one(EventLog).show(list(self.view.log))
            self._shown_logged = self.view.n_logged
        status_line.update(self._status_line(now, live))

    def _disconnected_text(self, now: float) -> str:
        if self.view.t_received is None:
            return "NO TELEMETRY — WAITING FOR THE DAEMON"
        return "NO TELEMETRY / DISCONNECTED"

    def _status_line(self, now: float, live: Telemetry | None) -> Text:
        if live is None:
            age = self.view.age_s(now)
            when = "never received" if age is None else f"last {age:.1f} s ago"
            t = Text(f" NO TELEMETRY / DISCONNECTED — {when} ", Style(color="white", bgcolor="red", bold=True))
            t.append(f" {self.start_choice.describe()}", Style(dim=True))
            return t
        t = Text(" dronehold ", Style(bold=True))
        t.append(f" {live.mode} ", Style(reverse=True, bold=True))
        t.append(f" {live.flight_state} ")
        t.append(f" bat {live.battery_pct}% ", Style(color="red", bold=True) if live.battery_pct <= 20 else None)
        t.append(" drone ok " if live.link_ok else " DRONE LINK LOST ",
                 Style(color="green") if live.link_ok else Style(color="white", bgcolor="red", bold=True))
        if live.failsafes:
            t.append(f" FAILSAFE {' '.join(live.failsafes)} ", Style(color="black", bgcolor="yellow", bold=True))
        t.append(f" {self.start_choice.describe()}", Style(dim=True))
        return t

    # ------------------------------------------------------------------ keys

    async def on_key(self, event: events.Key) -> None:
        if not self.started:
            return      # the start screen's fields take the keys
        binding = keys.lookup(keys.token_from_textual(event.key, event.character))
        if binding is None:
            return
        event.stop()
        event.prevent_default()
        self.press(binding)

    def press(self, binding: keys.Binding) -> None:
        now = self.clock()
        if binding.command == "quit":
            if isinstance(self.screen, HelpScreen):
                self.pop_screen()
                return
            self.exit()
        elif binding.command == "help":
            if isinstance(self.screen, HelpScreen):
                self.pop_screen()
            else:
                self.push_screen(HelpScreen())
        elif binding.command == "toggle_points":
            shown = self.query_one(CameraView).toggle_points()
            self.view.add_log(now, "info", "tui", f"tracked points {'shown' if shown else 'hidden'}")
            self.refresh_view()
        elif binding.command.startswith("map_"):
            self._map_key(binding)
        elif binding.motion:
            _, args = keys.request_for(binding, self.settings)
            self._motion_active = True
            self._last_motion_t = now
            self._queue_teleop(args, now)
        else:
            action, args = keys.request_for(binding, self.settings)
            if action == "emergency":
                self._urgent.append((action, args))
            else:
                self._commands.append((action, args))
            self._wake.set()

    def _map_key(self, binding: keys.Binding) -> None:
        if binding.command == "map_layout":
            self.set_map_layout(MAP_LAYOUTS[(MAP_LAYOUTS.index(self.map_layout) + 1) % len(MAP_LAYOUTS)])
            return
        if binding.command == "map_turn":
            step = binding.sign * TURN_STEP_DEG
            self.orbit.turn(step if binding.axis == "az" else 0.0, step if binding.axis == "el" else 0.0)
        elif binding.command == "map_zoom":
            self.orbit.zoom_by(ZOOM_STEP if binding.sign > 0 else 1.0 / ZOOM_STEP)
        elif binding.command == "map_reset":
            self.orbit.reset()
        for pane in self.query(MapPane):
            pane.refresh()

    def set_map_layout(self, layout: str) -> None:
        """camera | map (in the camera's place) | split (map beside the trajectory)."""
        if layout not in MAP_LAYOUTS:
            raise ValueError(f"map layout {layout!r} is not one of {', '.join(MAP_LAYOUTS)}")
        self.map_layout = layout
        for name in MAP_LAYOUTS:
            self.screen.set_class(name == layout, f"layout-{name}")
        self.view.add_log(self.clock(), "info", "tui", f"layout: {layout}")
        self.refresh_view(map_changed=True)

    async def action_quit(self) -> None:
        self.exit()

    # ------------------------------------------------------------------ requests

    def _queue_teleop(self, args: dict, now: float) -> None:
        self._teleop = (args, now)
        self._wake.set()

    def _next_request(self) -> tuple[str, dict, float] | None:
        if self._urgent:
            return (*self._urgent.popleft(), self.settings.tui.request_timeout_s)
        if self._commands:
            return (*self._commands.popleft(), self.settings.tui.request_timeout_s)
        while self._teleop is not None:
            args, t_queued = self._teleop
            self._teleop = None
            moving = any(v != 0.0 for v in args.values())
            if moving and self.clock() - t_queued > self.settings.tui.release_s:
                self.teleops_dropped += 1      # too old: the key was already released
                continue
            return "teleop", args, self.settings.tui.release_s
        return None

    async def _request_loop(self) -> None:
        while True:
            req = self._next_request()
            if req is None:
                self._wake.clear()
                await self._wake.wait()
                continue
            action, args, timeout_s = req
            try:
                await self._send(action, args, timeout_s)
            except Exception as exc:         # e.g. a socket error: log it and keep serving (emergency!)
                self.view.add_log(self.clock(), "error", "tui", f"{action}: {type(exc).__name__}: {exc}")
                self.refresh_view()

    async def _send(self, action: str, args: dict, timeout_s: float) -> None:
        now = self.clock
        t_sent = time.monotonic()        # wall clock on purpose: the round trip is a real duration
        try:
            reply = await self.client.request(action, timeout_s=timeout_s, **args)
            self.rtt_ms = (time.monotonic() - t_sent) * 1e3
        except DroneholdError as exc:
            if action != "teleop" or not self._teleop_failing:
                self.view.add_log(now(), "error", "tui", f"{action}: {exc}")
            self._teleop_failing = self._teleop_failing or action == "teleop"
            self.refresh_view()
            return
        if action == "teleop":
            if not reply.ok and not self._teleop_failing:
                self.view.add_log(now(), "warning", "daemon", f"teleop refused: {reply.error}")
            self._teleop_failing = not reply.ok
        elif reply.ok:
            self.view.add_log(now(), "info", "tui", f"{action}{_args_text(args)}: ok")
        else:
            self.view.add_log(now(), "error", "daemon", f"{action} refused: {reply.error}")
        self.refresh_view()


def _args_text(args: dict) -> str:
    return "" if not args else " " + " ".join(f"{k}={v}" for k, v in args.items())


# ---------------------------------------------------------------------- helpers

def screen_text(app: App) -> str:
    """The screen as plain text, one line per row (snapshot tests, tmux checks)."""
    strips = app.screen._compositor.render_strips()
    return "\n".join(strip.text.rstrip() for strip in strips) + "\n"


def build_parser(prog: str = "dronehold tui") -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog=prog, description="The operator's terminal UI: a client of the daemon "
                                 "(keys as in the reference thesis, Škoda 2014: X hold, WASD tilt, Shift-Q take off, SPACE/Shift-E emergency).")
    ap.add_argument("--connect", metavar="ENDPOINT", help="the daemon's operator API (default from the config)")
    ap.add_argument("--telemetry", metavar="ENDPOINT", help="the daemon's telemetry PUB (default from the config)")
    ap.add_argument("--config", metavar="FILE", help="configuration file (default: the shipped configuration)")
    ap.add_argument("--replay", metavar="FILE", help="start choice: replay this recording (the thesis's start dialog)")
    ap.add_argument("--record", metavar="NAME", help="start choice: fly and record under NAME")
    ap.add_argument("--no-interactive", action="store_true", help="skip the start screen")
    ap.add_argument("--fake", action="store_true", help="no daemon: show a built-in simulated telemetry feed")
    ap.add_argument("--log", metavar="FILE", help="also append the event log to FILE (a record of the session)")
    return ap


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    settings = config.load(args.config)
    choice = choice_from_options(args.replay, args.record, settings.application.replay_file)
    interactive = not (args.no_interactive or settings.application.no_interactive)
    try:
        log_file = open(args.log, "a", encoding="utf-8") if args.log else None
    except OSError as exc:
        raise DroneholdError(f"--log {args.log}: cannot open: {exc.strerror}") from None
    try:
        return _run(args, settings, choice, interactive, log_file)
    finally:
        if log_file is not None:
            log_file.close()


def _run(args: argparse.Namespace, settings: config.Settings, choice: StartChoice, interactive: bool,
         log_file: TextIO | None) -> int:
    if args.fake:
        from dronehold.tui.fake import FakeClient
        app = OperatorApp(settings, client=FakeClient(autofeed_hz=settings.runtime.telemetry_hz, map_points=2000),
                          start=choice, interactive=interactive, log_file=log_file)
    else:
        from dronehold.client import AsyncClient
        from dronehold.transport import endpoints as paths

        def factory() -> Any:
            return AsyncClient(api_endpoint=args.connect, telemetry_endpoint=args.telemetry,
                               settings=settings, name="tui")
        # endpoint mistakes are reported before the screen is taken over
        for endpoint, key in ((args.connect, "--connect"), (args.telemetry, "--telemetry")):
            if endpoint:
                paths.check_endpoint(endpoint, key)
        app = OperatorApp(settings, client_factory=factory, start=choice, interactive=interactive,
                          log_file=log_file)
    app.run()
    if app.startup_error:
        raise DroneholdError(app.startup_error)
    return 0

"""`dronehold teleop`: the minimal keyboard client — the same key map as the TUI
(`dronehold.tui.keys`), one status line, no TUI framework — for a second
operator or a tiny screen. It puts the terminal in raw mode (termios/tty),
waits on stdin and the clock with select, and restores the terminal on exit,
on an exception and on SIGTERM/SIGHUP.

`TeleopSession` is the logic without the terminal (tests drive it with bytes
and a hand-made clock): it decodes key bytes into tokens, sends requests
through a blocking `dronehold.client.Client` (or anything with its
`request` / `next_telemetry` / `close`), sends a zero teleop when key repeats
stop for `tui.release_s`, and folds telemetry into an `OperatorView` for the
status line, which says NO TELEMETRY / DISCONNECTED after
`tui.no_telemetry_s` of silence.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import select
import signal
import sys
import termios
import time
import tty
from typing import Any, Callable, Iterator

from dronehold import config
from dronehold.errors import DroneholdError
from dronehold.messages import Telemetry
from dronehold.tui import keys
from dronehold.tui.view import OperatorView, state_value

ESC = b"\x1b"
ESCAPE_WAIT_S = 0.03        # a lone ESC is the Esc key only if nothing follows this soon
F1_SEQUENCES = (b"\x1bOP", b"\x1b[11~", b"\x1b[[A")
CTRL_C = b"\x03"


def split_keys(buf: bytes, final: bool) -> tuple[list[str], bytes]:
    """Key bytes -> (tokens, unconsumed tail). Escape sequences (arrows, F-keys)
    are consumed whole: F1 -> "f1", others ignored. A trailing lone ESC stays in
    the tail unless `final` (nothing more arrived in ESCAPE_WAIT_S) -> "escape".
    Ctrl-C -> "escape" too: raw mode turns off the terminal's signal keys."""
    tokens: list[str] = []
    i = 0
    while i < len(buf):
        b = buf[i:i + 1]
        if b == ESC:
            rest = buf[i:]
            if len(rest) == 1:
                if not final:
                    return tokens, rest
                tokens.append("escape")
                i += 1
                continue
            seq = next((s for s in F1_SEQUENCES if rest.startswith(s)), None)
            if seq is not None:
                tokens.append("f1")
                i += len(seq)
                continue
            if rest[1:2] in (b"[", b"O"):
                # CSI / SS3: parameters then one final byte in 0x40..0x7e
                j = 2
                while j < len(rest) and not (0x40 <= rest[j] <= 0x7E):
                    j += 1
                if j >= len(rest) and not final:
                    return tokens, rest
                i += j + 1
                continue
            i += 2                      # ESC + key = Alt-key: not ours, and never a surprise quit
            continue
        if b == CTRL_C:
            tokens.append("escape")
            i += 1
            continue
        ch = b.decode("latin-1")
        if ch.isprintable():
            tokens.append(ch)
        i += 1
    return tokens, b""


class TeleopSession:
    def __init__(self, client: Any, settings: config.Settings, clock: Callable[[], float] = time.monotonic) -> None:
        self.client = client
        self.settings = settings
        self.clock = clock
        self.view = OperatorView(settings.tui.no_telemetry_s, clock())
        self.last_result = "ready: ? for keys"
        self.quit = False
        self.help_requested = False
        self._pending = b""
        self._pending_t = 0.0
        self._motion_active = False
        self._last_motion_t = 0.0

    # ------------------------------------------------------------------ input

    def feed_bytes(self, data: bytes) -> None:
        now = self.clock()
        tokens, self._pending = split_keys(self._pending + data, final=False)
        self._pending_t = now
        for tok in tokens:
            self.press(tok)

    def press(self, token: str) -> None:
        binding = keys.lookup(token)
        if binding is None:
            return
        if binding.command == "quit":
            self.quit = True
        elif binding.command == "help":
            self.help_requested = True
        elif binding.local:         # camera and map keys: only the textual TUI has those views
            self.last_result = "no camera or map view in teleop (use dronehold tui)"
        elif binding.motion:
            _, args = keys.request_for(binding, self.settings)
            self._motion_active = True
            self._last_motion_t = self.clock()
            self._send("teleop", args, self.settings.tui.release_s)
        else:
            action, args = keys.request_for(binding, self.settings)
            self._send(action, args, self.settings.tui.request_timeout_s)

    def poll(self) -> None:
        """Periodic: a lone ESC that stayed alone, the zero teleop, telemetry."""
        now = self.clock()
        if self._pending and now - self._pending_t >= ESCAPE_WAIT_S:
            tokens, self._pending = split_keys(self._pending, final=True)
            for tok in tokens:
                self.press(tok)
        if self._motion_active and now - self._last_motion_t >= self.settings.tui.release_s:
            self._motion_active = False
            self._send("teleop", keys.zero_teleop(), self.settings.tui.release_s)
        for _ in range(100):       # drain what arrived, never block
            try:
                msg = self.client.next_telemetry(0.0)
            except DroneholdError as exc:
                self.last_result = f"telemetry: {exc}"
                break
            if msg is None:
                break
            self.view.on_message(msg, self.clock())
        self.view.check(self.clock())

    def stop_motion(self) -> None:
        """On exit: a held key must not keep the drone moving until the daemon's expiry."""
        if self._motion_active:
            self._motion_active = False
            self._send("teleop", keys.zero_teleop(), self.settings.tui.release_s)

    def _send(self, action: str, args: dict, timeout_s: float) -> None:
        try:
            reply = self.client.request(action, timeout_s=timeout_s, **args)
        except DroneholdError as exc:
            self.last_result = f"{action}: {exc}"
            return
        if action == "teleop":
            if not reply.ok:
                self.last_result = f"teleop refused: {reply.error}"
            return
        self.last_result = f"{action}: ok" if reply.ok else f"{action} refused: {reply.error}"

    # ------------------------------------------------------------------ output

    def status_line(self, width: int = 80) -> str:
        now = self.clock()
        tel = self.view.live(now)
        if tel is None:
            age = self.view.age_s(now)
            head = "NO TELEMETRY / DISCONNECTED" + ("" if age is None else f" ({age:.1f} s)")
        else:
            head = _summary(tel)
        return f"{head} | {self.last_result}"[:max(width - 1, 10)]


def _summary(tel: Telemetry) -> str:
    parts = [tel.mode, tel.flight_state, f"bat {tel.battery_pct}%", f"alt {state_value(tel, 'z'):.2f} m",
             f"yaw {state_value(tel, 'yaw_deg') % 360:.0f}°", f"track {tel.quality}"]
    if not tel.link_ok:
        parts.append("DRONE LINK LOST")
    if tel.failsafes:
        parts.append("FAILSAFE " + ",".join(tel.failsafes))
    return " ".join(parts)


# ---------------------------------------------------------------------- terminal

@contextlib.contextmanager
def raw_terminal(fd: int) -> Iterator[None]:
    """Raw mode on `fd` for the block; the old settings come back on any exit,
    including SIGTERM/SIGHUP (turned into SystemExit so the finally runs)."""
    saved = termios.tcgetattr(fd)
    old_handlers = {}

    def _exit(signum, frame):          # noqa: ARG001
        raise SystemExit(128 + signum)

    for sig in (signal.SIGTERM, signal.SIGHUP):
        old_handlers[sig] = signal.signal(sig, _exit)
    try:
        tty.setraw(fd, termios.TCSANOW)
        yield
    finally:
        termios.tcsetattr(fd, termios.TCSAFLUSH, saved)
        for sig, handler in old_handlers.items():
            signal.signal(sig, handler)


def run(session: TeleopSession, fd_in: int, out: Any, period_s: float = 0.05) -> int:
    def show(line: str) -> None:
        out.write("\r\x1b[K" + line)
        out.flush()

    try:
        width = os.get_terminal_size(out.fileno()).columns
    except (OSError, ValueError, AttributeError):
        width = 0
    width = width if width >= 20 else 80       # a pty nobody sized reports 0 columns
    out.write("dronehold teleop — keys as the TUI; ? help, Esc quit, SPACE/Shift-E EMERGENCY\r\n")
    with raw_terminal(fd_in):
        last_line = ""
        while not session.quit:
            ready, _, _ = select.select([fd_in], [], [], period_s)
            if ready:
                data = os.read(fd_in, 64)
                if not data:            # stdin closed
                    break
                session.feed_bytes(data)
            session.poll()
            if session.help_requested:
                session.help_requested = False
                out.write("\r\x1b[K" + "\r\n".join(keys.help_lines()) + "\r\n")
                last_line = ""
            line = session.status_line(width)
            if line != last_line:
                show(line)
                last_line = line
        session.stop_motion()
    out.write("\r\n")
    out.flush()
    return 0


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold teleop", description="Minimal keyboard teleop: the TUI's keys, "
                                 "one status line.\n\n" + "\n".join(keys.help_lines()),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--connect", metavar="ENDPOINT", help="the daemon's operator API (default from the config)")
    ap.add_argument("--telemetry", metavar="ENDPOINT", help="the daemon's telemetry PUB (default from the config)")
    ap.add_argument("--config", metavar="FILE", help="configuration file (default: the shipped configuration)")
    args = ap.parse_args(argv)
    try:
        fd_in = sys.stdin.fileno()
    except (OSError, ValueError):       # stdin replaced by something without a descriptor
        fd_in = -1
    if fd_in < 0 or not os.isatty(fd_in):
        raise DroneholdError("teleop needs a terminal on stdin (it reads single key presses)")
    settings = config.load(args.config)
    from dronehold.client import Client
    client = Client(api_endpoint=args.connect, telemetry_endpoint=args.telemetry, settings=settings, name="teleop")
    try:
        return run(TeleopSession(client, settings), fd_in, sys.stdout)
    finally:
        client.close()

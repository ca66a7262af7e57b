"""sd_notify for the daemon under systemd (Type=notify, WatchdogSec).

The supervisor calls `Notifier.ready()`, `.status(text)`, `.watchdog()` (at
`watchdog_period_s`, half of WatchdogSec) and `.stopping()`. Without
$NOTIFY_SOCKET every call is a no-op, so the same code runs from a terminal.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    def __init__(self, environ: dict[str, str] | None = None) -> None:
        env = os.environ if environ is None else environ
        addr = env.get("NOTIFY_SOCKET", "")
        if addr.startswith("@"):
            addr = "\0" + addr[1:]        # abstract namespace socket
        self.address = addr
        usec = env.get("WATCHDOG_USEC", "")
        pid = env.get("WATCHDOG_PID", "")
        ok_pid = not pid or pid == str(os.getpid())
        self.watchdog_period_s = int(usec) / 2e6 if usec.isdigit() and int(usec) > 0 and ok_pid else 0.0
        self._sock: socket.socket | None = None

    @property
    def enabled(self) -> bool:
        return bool(self.address)

    def send(self, text: str) -> bool:
        if not self.address:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
                # never block the supervisor: a unix datagram queue holds ~10 messages
                # and a stalled reader would otherwise stop supervision
                self._sock.setblocking(False)
            self._sock.sendto(text.encode(), self.address)
            return True
        except OSError:
            return False      # systemd gone, busy or not ours: flight goes on

    def ready(self) -> bool:
        return self.send("READY=1")

    def status(self, text: str) -> bool:
        return self.send("STATUS=" + text.replace("\n", " "))

    def watchdog(self) -> bool:
        return self.send("WATCHDOG=1")

    def stopping(self) -> bool:
        return self.send("STOPPING=1")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

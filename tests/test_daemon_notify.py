"""sd_notify: a no-op without NOTIFY_SOCKET; under a (fake) systemd the
supervisor sends READY=1 once its stages run, WATCHDOG=1 at half
WatchdogSec, STATUS lines, and STOPPING=1 on shutdown."""

from __future__ import annotations

import os
import socket
import time

from dronehold import config
from dronehold.runtime.notify import Notifier
from dronehold.app.daemon import spec_for
from dronehold.runtime.supervisor import Supervisor
import pytest

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)


def test_without_notify_socket_nothing_is_sent():
    n = Notifier({})
    assert not n.enabled and not n.ready() and n.watchdog_period_s == 0.0


def test_watchdog_period_is_half_watchdog_sec_and_respects_pid():
    assert Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "10000000"}).watchdog_period_s == 5.0
    assert Notifier({"NOTIFY_SOCKET": "/x", "WATCHDOG_USEC": "10000000", "WATCHDOG_PID": "1"}).watchdog_period_s == 0.0


def test_a_reader_that_never_reads_cannot_block_the_sender(tmp_path):
    path = str(tmp_path / "stuck.sock")
    stuck = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    stuck.bind(path)
    n = Notifier({"NOTIFY_SOCKET": path})
    results = [n.watchdog() for _ in range(200)]     # far beyond the datagram queue
    stuck.close()
    n.close()
    assert results[0] and not all(results)


def test_supervisor_talks_to_systemd(tmp_path):
    path = str(tmp_path / "notify.sock")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(0.0)
    notifier = Notifier({"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000", "WATCHDOG_PID": str(os.getpid())})
    settings = config.Settings().replace(runtime={"runtime_dir": str(tmp_path / "rt"), "heartbeat_s": 0.1})
    sup = Supervisor(settings, [spec_for("api")], notifier=notifier)
    sup.start()
    try:
        got = []

        def drain():
            while True:
                try:
                    got.append(sock.recv(4096).decode())
                except BlockingIOError:
                    return
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline and not sup.ready_sent:
            sup.poll(0.05)
            drain()
        for _ in range(10):
            sup.poll(0.05)
            drain()
    finally:
        sup.shutdown()
    drain()
    sock.close()
    assert "READY=1" in got and "STOPPING=1" in got
    assert got.count("WATCHDOG=1") >= 2
    assert any(m.startswith("STATUS=1/1 stages running") for m in got)
    assert got.index("READY=1") < got.index("STOPPING=1")

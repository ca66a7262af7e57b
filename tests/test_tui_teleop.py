"""The raw-terminal teleop: key bytes -> the same requests as the TUI, release
by silence, the one-line status (DISCONNECTED when telemetry stops), and the
terminal restored after the loop, an exception or a quit. Uses a pty and a
fake blocking client; the clock is driven by hand except in the pty run."""

from __future__ import annotations

import io
import os
import pty
import termios
import threading
import time

import pytest

from dronehold import config
from dronehold.errors import DroneholdError
from dronehold.messages import OperatorReply, Telemetry
from dronehold.tui.teleop import ESCAPE_WAIT_S, TeleopSession, raw_terminal, run

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)

S = config.Settings()
ZERO = {"roll": 0.0, "pitch": 0.0, "gaz": 0.0, "yaw": 0.0}


class SyncFake:
    def __init__(self) -> None:
        self.requests: list[tuple[str, dict]] = []
        self.telemetry: list[object] = []
        self.silent = False
        self.closed = False

    def request(self, action, timeout_s=1.0, **args):
        self.requests.append((action, args))
        if self.silent:
            raise DroneholdError(f"no reply to {action!r} within {timeout_s:g} s")
        return OperatorReply(request_id="1", ok=action != "hold", error="no map" if action == "hold" else "")

    def next_telemetry(self, timeout_s):
        return self.telemetry.pop(0) if self.telemetry else None

    def close(self):
        self.closed = True


class Clock:
    def __init__(self) -> None:
        self.t = 50.0

    def __call__(self) -> float:
        return self.t


def session():
    client, clock = SyncFake(), Clock()
    return TeleopSession(client, S, clock), client, clock


def test_keys_send_the_tui_requests():
    s, client, clock = session()
    s.feed_bytes(b"QtkiEY ")
    assert [a for a, _ in client.requests] == ["takeoff", "ftrim", "keyframe", "init_map", "emergency", "land",
                                               "emergency"]
    assert s.last_result == "emergency: ok"
    s.feed_bytes(b"x")
    assert client.requests[-1] == ("hold", {"on": True}) and s.last_result == "hold refused: no map"


def test_repeats_then_zero_teleop_after_release():
    s, client, clock = session()
    for _ in range(4):
        s.feed_bytes(b"d")
        clock.t += 0.03
        s.poll()
    assert client.requests == [("teleop", {**ZERO, "roll": S.control.teleop_tilt})] * 4
    clock.t += S.tui.release_s
    s.poll()
    s.poll()
    assert client.requests[4:] == [("teleop", ZERO)]


def test_lone_escape_quits_after_the_wait_but_arrows_do_not():
    s, client, clock = session()
    s.feed_bytes(b"\x1b[A")            # arrow up: ignored
    s.feed_bytes(b"\x1b")
    s.poll()
    assert not s.quit                  # might still be the start of a sequence
    clock.t += ESCAPE_WAIT_S
    s.poll()
    assert s.quit and client.requests == []


def test_help_and_points_keys_are_local():
    s, client, _ = session()
    s.feed_bytes(b"?p")
    assert s.help_requested and "no camera" in s.last_result and client.requests == []


def test_status_line_and_disconnect():
    s, client, clock = session()
    s.poll()
    assert s.status_line().startswith("NO TELEMETRY / DISCONNECTED")
    client.telemetry.append(Telemetry(mode="HOLD", flight_state="hovering", battery_pct=71,
                                      state={"z": 1.2, "yaw_deg": -90.0}, quality="good", link_ok=True))
    s.poll()
    line = s.status_line()
    assert line.startswith("HOLD hovering bat 71% alt 1.20 m yaw 270° track good")
    clock.t += S.tui.no_telemetry_s + 0.5
    s.poll()
    assert s.status_line().startswith("NO TELEMETRY / DISCONNECTED (1.5 s)")
    assert len(s.status_line(30)) <= 29


def test_timeouts_are_reported_not_raised():
    s, client, _ = session()
    client.silent = True
    s.feed_bytes(b"Q")
    assert "takeoff: no reply" in s.last_result


def test_raw_terminal_restored_after_exception():
    master, slave = pty.openpty()
    try:
        before = termios.tcgetattr(slave)
        with pytest.raises(RuntimeError):
            with raw_terminal(slave):
                assert not termios.tcgetattr(slave)[3] & termios.ICANON
                raise RuntimeError("crash inside the loop")
        assert termios.tcgetattr(slave) == before
    finally:
        os.close(master)
        os.close(slave)


def test_run_in_a_pty_flies_and_quits():
    master, slave = pty.openpty()
    s = TeleopSession(SyncFake(), S)
    before = termios.tcgetattr(slave)
    out = io.StringIO()
    out.fileno = lambda: slave          # noqa: E731  (terminal size comes from the pty)

    def typist():
        time.sleep(0.1)
        os.write(master, b"Q")
        time.sleep(0.1)
        os.write(master, b"\x1b")
        time.sleep(5.0)                  # safety: never hang the test run
        if not s.quit:
            os.write(master, b"\x03")

    threading.Thread(target=typist, daemon=True).start()
    try:
        assert run(s, slave, out) == 0
        assert s.client.requests == [("takeoff", {})]
        assert termios.tcgetattr(slave) == before
        assert "takeoff: ok" in out.getvalue()
    finally:
        os.close(master)
        os.close(slave)


def test_cli_errors_are_clear(capsys, monkeypatch):
    from dronehold import cli
    monkeypatch.setattr("sys.stdin", io.StringIO(""))
    monkeypatch.setattr("os.isatty", lambda fd: False)
    assert cli.main(["teleop"]) == 1
    assert "teleop needs a terminal" in capsys.readouterr().err
    assert cli.main(["tui", "--replay", "a.mcap", "--record", "b", "--no-interactive"]) == 1
    assert "exclude each other" in capsys.readouterr().err


class ThreadedStandInDaemon:
    """ROUTER + PUB per the API contract, served from a thread (the teleop is blocking)."""

    def __init__(self, api: str, telemetry: str) -> None:
        import zmq
        from dronehold import messages
        from dronehold.tui.fake import sample_telemetry
        self.requests: list = []
        self._stop = threading.Event()
        self._ctx = zmq.Context()

        def serve():
            router = self._ctx.socket(zmq.ROUTER)
            router.setsockopt(zmq.LINGER, 0)
            router.bind(api)
            pub = self._ctx.socket(zmq.PUB)
            pub.setsockopt(zmq.LINGER, 0)
            pub.bind(telemetry)
            step, next_pub = 0, time.monotonic()
            while not self._stop.is_set():
                if router.poll(20):
                    ident, frame = router.recv_multipart()
                    req = messages.decode(frame)
                    self.requests.append(req)
                    router.send_multipart([ident, messages.encode(OperatorReply(request_id=req.request_id))])
                if time.monotonic() >= next_pub:
                    pub.send(messages.encode(sample_telemetry(step)))
                    step, next_pub = step + 1, next_pub + 0.1
            router.close(0)
            pub.close(0)

        self._thread = threading.Thread(target=serve, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self._ctx.term()


def test_teleop_command_over_real_sockets(tmp_path):
    import subprocess
    import sys
    api, tel = f"ipc://{tmp_path}/api", f"ipc://{tmp_path}/tel"
    daemon = ThreadedStandInDaemon(api, tel)
    master, slave = pty.openpty()
    before = termios.tcgetattr(slave)
    proc = subprocess.Popen([sys.executable, "-m", "dronehold", "teleop", "--connect", api, "--telemetry", tel],
                            stdin=slave, stdout=slave, stderr=subprocess.PIPE, close_fds=True)
    screen = b""

    def read_until(pattern: bytes, timeout_s: float = 20.0) -> bool:
        nonlocal screen
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            r, _, _ = __import__("select").select([master], [], [], 0.1)
            if r:
                screen += os.read(master, 4096)
            if pattern in screen:
                return True
        return False

    try:
        assert read_until(b"track good"), screen          # telemetry reached the status line
        os.write(master, b"Q")
        assert read_until(b"takeoff: ok"), screen
        os.write(master, b"w")
        os.write(master, b"\x1b")
        assert proc.wait(20) == 0, proc.stderr.read()
        actions = [r.action for r in daemon.requests]
        assert actions[:2] == ["takeoff", "teleop"] and daemon.requests[1].args["pitch"] < 0
        assert actions[2:] == ["teleop"] and daemon.requests[2].args == ZERO   # released at the latest on quit
        assert termios.tcgetattr(slave) == before          # terminal restored
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stderr.close()
        daemon.stop()
        os.close(master)
        os.close(slave)


def test_quit_while_moving_sends_a_zero_teleop():
    s, client, clock = session()
    s.feed_bytes(b"a")
    s.stop_motion()
    s.stop_motion()
    assert client.requests == [("teleop", {**ZERO, "roll": -S.control.teleop_tilt}), ("teleop", ZERO)]

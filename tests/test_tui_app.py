"""The textual app against the in-memory FakeClient (`App.run_test` + Pilot):
keys send the right requests, held keys repeat and are released by silence,
telemetry moves the drone glyph and the indicators, HOLD marks appear, a
silent daemon is shown at once as DISCONNECTED with every pane blanked, and
request timeouts reach the log. The clock is a hand-driven fake: no
wall-clock assertions."""

from __future__ import annotations

import pytest

from dronehold import config
from dronehold.messages import Event, Telemetry
from dronehold.tui.app import OperatorApp, screen_text
from dronehold.tui.fake import FakeClient, sample_telemetry
from dronehold.tui.help import HelpScreen
from dronehold.tui.start import StartChoice, StartScreen
from dronehold.tui.trajectory import ARROWS, TrajectoryView

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)

S = config.Settings()


class Clock:
    def __init__(self, t: float = 1000.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def make_app(**kw):
    client, clock = FakeClient(), Clock()
    app = OperatorApp(S, client=client, clock=clock, tick_s=None, **kw)
    return app, client, clock


def tel(x=0.0, y=0.0, yaw=0.0, **kw) -> Telemetry:
    return Telemetry(state={"x": x, "y": y, "yaw_deg": yaw, "z": kw.pop("z", 1.0)}, link_ok=True,
                     flight_state="flying", **kw)


async def settle(pilot, client):
    for _ in range(50):
        await pilot.pause()
        if client.pending() == 0:
            break
    await pilot.pause()


def drone_cell(app) -> tuple[int, int]:
    plain = app.query_one(TrajectoryView).render().plain
    cells = [(r, c) for r, line in enumerate(plain.split("\n")[:-1]) for c, ch in enumerate(line) if ch in ARROWS]
    assert len(cells) == 1, plain
    return cells[0]


KEY_REQUESTS = [
    ("Q", "takeoff", {}), ("x", "hold", {"on": True}), ("Y", "land", {}), ("Z", "land", {}),
    ("E", "emergency", {}), ("space", "emergency", {}), ("t", "ftrim", {}), ("k", "keyframe", {}),
    ("i", "init_map", {}),
    ("w", "teleop", {"roll": 0.0, "pitch": -S.control.teleop_tilt, "gaz": 0.0, "yaw": 0.0}),
    ("s", "teleop", {"roll": 0.0, "pitch": S.control.teleop_tilt, "gaz": 0.0, "yaw": 0.0}),
    ("a", "teleop", {"roll": -S.control.teleop_tilt, "pitch": 0.0, "gaz": 0.0, "yaw": 0.0}),
    ("d", "teleop", {"roll": S.control.teleop_tilt, "pitch": 0.0, "gaz": 0.0, "yaw": 0.0}),
    ("q", "teleop", {"roll": 0.0, "pitch": 0.0, "gaz": S.tui.teleop_gaz, "yaw": 0.0}),
    ("y", "teleop", {"roll": 0.0, "pitch": 0.0, "gaz": -S.tui.teleop_gaz, "yaw": 0.0}),
    ("z", "teleop", {"roll": 0.0, "pitch": 0.0, "gaz": -S.tui.teleop_gaz, "yaw": 0.0}),
    ("e", "teleop", {"roll": 0.0, "pitch": 0.0, "gaz": 0.0, "yaw": -S.tui.teleop_yaw}),
    ("r", "teleop", {"roll": 0.0, "pitch": 0.0, "gaz": 0.0, "yaw": S.tui.teleop_yaw}),
]


@pytest.mark.parametrize("key,action,args", KEY_REQUESTS, ids=[k for k, _, _ in KEY_REQUESTS])
async def test_key_sends_request(key, action, args):
    app, client, _ = make_app()
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press(key)
        await settle(pilot, client)
        assert client.requests == [(action, args)]


async def test_held_key_repeats_then_released_by_silence():
    app, client, clock = make_app()
    async with app.run_test(size=(80, 24)) as pilot:
        for _ in range(5):                         # a held key: the terminal repeats it
            await pilot.press("w")
            await settle(pilot, client)
            clock.t += 0.03
        assert client.actions() == ["teleop"] * 5
        clock.t += S.tui.release_s - 0.1           # still inside the release window
        app.tick()
        await settle(pilot, client)
        assert len(client.requests) == 5
        clock.t += 0.2                             # repeats stopped: one zero teleop
        app.tick()
        await settle(pilot, client)
        app.tick()
        await settle(pilot, client)
        assert client.requests[5:] == [("teleop", {"roll": 0.0, "pitch": 0.0, "gaz": 0.0, "yaw": 0.0})]


async def test_late_teleop_is_dropped_not_sent(monkeypatch):
    app, client, clock = make_app()
    async with app.run_test(size=(80, 24)) as pilot:
        app._queue_teleop({"roll": 0.0, "pitch": -0.3, "gaz": 0.0, "yaw": 0.0}, clock.t - 1.0)
        await settle(pilot, client)
        assert client.requests == [] and app.teleops_dropped == 1


async def test_emergency_goes_before_queued_commands():
    app, client, clock = make_app()
    async with app.run_test(size=(80, 24)):
        app._commands.extend([("keyframe", {}), ("ftrim", {})])
        app._teleop = ({"roll": 0.0, "pitch": -0.3, "gaz": 0.0, "yaw": 0.0}, clock.t)
        app._urgent.append(("emergency", {}))
        order = [app._next_request()[0] for _ in range(4)]
        assert order == ["emergency", "keyframe", "ftrim", "teleop"] and app._next_request() is None


async def test_telemetry_moves_drone_and_indicators():
    app, client, clock = make_app()
    async with app.run_test(size=(80, 24)) as pilot:
        client.feed(tel(0.0, 0.0, battery_pct=90, mode="MANUAL", z=0.5))
        await settle(pilot, client)
        r0, c0 = drone_cell(app)
        text0 = screen_text(app)
        assert "0.50 m" in text0 and "90 %" in text0 and "MANUAL" in text0
        clock.t += 0.1
        client.feed(tel(0.0, 0.8, yaw=90.0, battery_pct=85, mode="HOLD", z=1.5))
        await settle(pilot, client)
        r1, c1 = drone_cell(app)
        text1 = screen_text(app)
        assert r1 < r0 and c1 == c0                # forward = up the screen
        assert "→" in text1                        # yaw 90 points right
        assert "1.50 m" in text1 and "85 %" in text1 and "HOLD" in text1


async def test_hold_marks_appear():
    app, client, _ = make_app()
    async with app.run_test(size=(80, 24)) as pilot:
        client.feed(tel(0.5, 0.5))
        await settle(pilot, client)
        assert "■" not in app.query_one(TrajectoryView).render().plain.split("\n")[-2]
        plot = "\n".join(app.query_one(TrajectoryView).render().plain.split("\n")[:-1])
        assert "■" not in plot and "H" not in plot
        client.feed(tel(0.5, 0.5, hold_history=[0.5, 0.5, -0.5, -0.5], hold_point=[0.5, 0.5, 1.0, 0.0]))
        await settle(pilot, client)
        plot = "\n".join(app.query_one(TrajectoryView).render().plain.split("\n")[:-1])
        assert plot.count("■") == 1                # (0.5, 0.5) is under the drone itself
        client.feed(tel(0.0, 0.0, hold_history=[0.5, 0.5, -0.5, -0.5], hold_point=[0.5, 0.5, 1.0, 0.0]))
        await settle(pilot, client)
        plot = "\n".join(app.query_one(TrajectoryView).render().plain.split("\n")[:-1])
        assert plot.count("■") == 1 and plot.count("H") == 1


async def test_disconnect_is_shown_and_everything_blanked():
    app, client, clock = make_app()
    async with app.run_test(size=(80, 24)) as pilot:
        client.feed(tel(0.3, 0.3, battery_pct=66, mode="HOLD"))
        await settle(pilot, client)
        assert "66 %" in screen_text(app)
        clock.t += S.tui.no_telemetry_s + 0.1
        app.tick()
        await settle(pilot, client)
        text = screen_text(app)
        assert "NO TELEMETRY / DISCONNECTED" in text and "last 1.1 s ago" in text
        assert "66 %" not in text and "HOLD" not in text.split("\n", 1)[1].split("────")[0]
        assert not any(ch in app.query_one(TrajectoryView).render().plain for ch in ARROWS)
        assert "DISCONNECTED" in app.query_one("#log").render().plain
        clock.t += 0.1
        client.feed(tel(0.3, 0.3, battery_pct=65))
        await settle(pilot, client)
        text = screen_text(app)
        assert "NO TELEMETRY" not in text and "65 %" in text and "reconnected" in text


async def test_waiting_for_telemetry_at_start():
    app, client, _ = make_app()
    async with app.run_test(size=(80, 24)) as pilot:
        await settle(pilot, client)
        text = screen_text(app)
        assert "NO TELEMETRY" in text and "never received" in text


async def test_request_timeout_and_refusal_reach_the_log():
    app, client, _ = make_app()
    async with app.run_test(size=(80, 24)) as pilot:
        client.silent = True
        await pilot.press("Q")
        await settle(pilot, client)
        log = app.query_one("#log").render().plain
        assert "takeoff: no reply from the daemon" in log
        client.silent = False
        client.refuse["hold"] = "no map yet"
        await pilot.press("x")
        await settle(pilot, client)
        assert "hold refused: no map yet" in app.query_one("#log").render().plain


async def test_daemon_events_reach_the_log():
    app, client, _ = make_app()
    async with app.run_test(size=(80, 24)) as pilot:
        client.feed(Event(t=5.0, source="controller", kind="failsafe", name="link_lost", severity="error"))
        client.feed(Event(t=6.0, source="mapper", kind="keyframe", text="keyframe 3 added"))
        await settle(pilot, client)
        log = app.query_one("#log").render().plain
        assert "failsafe link_lost ON" in log and "keyframe 3 added" in log


async def test_help_overlay_keeps_flight_keys_alive():
    app, client, _ = make_app()
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("question_mark")
        await pilot.pause()
        assert isinstance(app.screen, HelpScreen)
        text = screen_text(app)
        assert "tilt forward" in text and "EMERGENCY: motors off" in text and "Shift-Q" in text
        await pilot.press("space")                  # emergency works with help open
        await settle(pilot, client)
        assert client.actions() == ["emergency"]
        await pilot.press("escape")                 # Esc closes help first ...
        await pilot.pause()
        assert not isinstance(app.screen, HelpScreen) and app.is_running
        await pilot.press("f1")
        await pilot.pause()
        assert isinstance(app.screen, HelpScreen)
        await pilot.press("f1")
        await pilot.pause()
        await pilot.press("escape")                 # ... then quits
        await pilot.pause()
    assert client.closed


async def test_toggle_points():
    app, client, _ = make_app()
    async with app.run_test(size=(80, 24)) as pilot:
        client.feed(sample_telemetry(10))
        await settle(pilot, client)
        cam = app.query_one("#camera")
        assert "+" in cam.render().plain
        await pilot.press("p")
        await pilot.pause()
        assert "+" not in cam.render().plain and client.requests == []


async def test_start_screen_then_flight_keys():
    chosen = []
    app, client, _ = make_app(interactive=True, start=StartChoice("flight", "morning"), on_start=chosen.append)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        assert isinstance(app.screen, StartScreen)
        # typed into the name field (replacing the pre-filled name), not flown
        await pilot.press("d", "a", "y", "Q", "2")
        await pilot.press("enter")                  # one Enter accepts from the name field
        await pilot.pause()
        assert not isinstance(app.screen, StartScreen)
        assert chosen == [StartChoice("flight", "dayQ2")] and client.requests == []
        await pilot.press("Q")
        await settle(pilot, client)
        assert client.actions() == ["takeoff"]
        assert "rec dayQ2" in screen_text(app)


async def test_start_screen_replay_choice():
    chosen = []
    app, client, _ = make_app(interactive=True, on_start=chosen.append)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        await pilot.click("#replay")
        await pilot.click("#ok")
        await pilot.pause()
        assert chosen == [StartChoice("replay", S.application.replay_file)]


@pytest.mark.parametrize("keys,mode", [
    (("shift+tab", "enter"), "flight"),                    # Enter in the mode list accepts, it does not toggle
    (("shift+tab", "down", "space", "enter"), "replay"),   # Space picks the highlighted mode, Enter accepts
    (("tab", "enter"), "flight"),                          # Enter on OK
], ids=["mode-list", "pick-replay", "ok-button"])
async def test_one_enter_accepts_the_start_screen_from_any_field(keys, mode):
    chosen = []
    app, client, _ = make_app(interactive=True, start=StartChoice("flight", "noon"), on_start=chosen.append)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        await pilot.press(*keys)
        await pilot.pause()
        assert not isinstance(app.screen, StartScreen)
        assert chosen == [StartChoice(mode, "noon")] and client.requests == []


async def test_escape_on_start_screen_keeps_the_prefilled_choice_and_does_not_quit():
    chosen = []
    app, client, _ = make_app(interactive=True, start=StartChoice("replay", "flight7"), on_start=chosen.append)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        await pilot.press("escape")
        await pilot.pause()
        await pilot.pause()
        assert chosen == [StartChoice("replay", "flight7")] and app.is_running
        assert "REPLAY flight7" in screen_text(app)


async def test_start_screen_alone_returns_the_choice():
    from dronehold.tui.start import _StartApp
    app = _StartApp(StartChoice("flight", "a"))
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
        await pilot.click("#replay")
        await pilot.click("#ok")
        await pilot.pause()
    assert app.return_value == StartChoice("replay", "a")


def test_start_options():
    from dronehold.errors import DroneholdError
    from dronehold.tui.start import choice_from_options
    assert choice_from_options(None, None, "replay123") == StartChoice("flight", "replay123")
    assert choice_from_options("old.mcap", None, "x") == StartChoice("replay", "old.mcap")
    assert choice_from_options(None, "today", "x") == StartChoice("flight", "today")
    with pytest.raises(DroneholdError):
        choice_from_options("a", "b", "x")
    with pytest.raises(DroneholdError):
        StartChoice("fly", "x")


async def test_quit_while_moving_sends_a_zero_teleop():
    app, client, _ = make_app()
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("d")
        await settle(pilot, client)
        await pilot.press("escape")
        await pilot.pause()
    assert client.requests[-1] == ("teleop", {"roll": 0.0, "pitch": 0.0, "gaz": 0.0, "yaw": 0.0})
    assert client.actions() == ["teleop", "teleop"] and client.closed


async def test_client_that_cannot_be_created_ends_the_app_with_its_error():
    from dronehold.errors import ConfigError

    def factory():
        raise ConfigError("tcp://10.0.0.1:1 is a network endpoint: it needs CURVE keys")
    app = OperatorApp(S, client_factory=factory, tick_s=None)
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.pause()
    assert app.startup_error.startswith("tcp://10.0.0.1:1 is a network endpoint") and app.return_code == 1


async def test_an_unexpected_client_error_is_logged_and_the_next_request_still_goes_out():
    app, client, _ = make_app()
    original = client.request
    calls = []

    async def flaky(action, timeout_s=1.0, **args):
        calls.append(action)
        if len(calls) == 1:
            raise RuntimeError("socket closed under us")
        return await original(action, timeout_s=timeout_s, **args)
    client.request = flaky
    async with app.run_test(size=(80, 24)) as pilot:
        await pilot.press("Q")
        await settle(pilot, client)
        await pilot.press("space")
        await settle(pilot, client)
        log = app.query_one("#log").render().plain
        assert "takeoff: RuntimeError: socket closed under us" in log and "emergency: ok" in log
        assert calls == ["takeoff", "emergency"]


async def test_log_file_records_the_session(tmp_path):
    path = tmp_path / "session.log"
    with open(path, "a", encoding="utf-8") as f:
        client, clock = FakeClient(), Clock()
        app = OperatorApp(S, client=client, clock=clock, tick_s=None, log_file=f)
        async with app.run_test(size=(80, 24)) as pilot:
            await pilot.press("Q")
            await settle(pilot, client)
            client.feed(Event(t=1.0, source="controller", kind="failsafe", name="link_lost", severity="error"))
            await settle(pilot, client)
    lines = path.read_text(encoding="utf-8").splitlines()
    assert any(line.endswith("info     tui: takeoff: ok") for line in lines)
    assert any(line.endswith("error    controller: failsafe link_lost ON") for line in lines)

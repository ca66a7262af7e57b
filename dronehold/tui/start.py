"""The start dialog of the reference thesis (Škoda 2014, §6.1): fly (and record under a name) or replay a
recording. On the command line it is `--record NAME` / `--replay FILE`; without
`--no-interactive` (or `[application] no_interactive = true`) the TUI first
shows this screen, pre-filled from those options and from
`[application] replay_file`. Enter accepts the dialog from any field; in the
mode list the arrows move and Space (or a click) picks the mode; Esc takes the
pre-filled choice.

The choice itself is a `StartChoice`; the TUI shows it in its header and hands
it to its `on_start` callback — whoever starts the daemon or the replay
(`dronehold demo`) decides what to do with it, and `ask_start(initial)` shows
the screen alone and returns the choice for a launcher that must know it
before it starts anything. The TUI only ever talks to the daemon's API.
"""

from __future__ import annotations

from dataclasses import dataclass

from textual import events
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import ModalScreen
from textual.widgets import Button, Input, Label, RadioButton, RadioSet

from dronehold.errors import DroneholdError

MODES = ("flight", "replay")


@dataclass(frozen=True)
class StartChoice:
    mode: str = "flight"        # "flight" (record under `name`) | "replay" (play recording `name`)
    name: str = "replay123"

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise DroneholdError(f"start mode must be one of {', '.join(MODES)}, got {self.mode!r}")

    def describe(self) -> str:
        return f"rec {self.name}" if self.mode == "flight" else f"REPLAY {self.name}"


def choice_from_options(replay: str | None, record: str | None, default_name: str) -> StartChoice:
    if replay and record:
        raise DroneholdError("--replay and --record exclude each other (replay a recording or fly and record)")
    if replay:
        return StartChoice("replay", replay)
    return StartChoice("flight", record or default_name)


class StartScreen(ModalScreen[StartChoice]):
    DEFAULT_CSS = """
    StartScreen { align: center middle; }
    StartScreen > Vertical { width: 60; max-width: 100%; height: auto; border: round $accent;
                             background: $panel; padding: 0 1; }
    StartScreen Horizontal { height: auto; }
    StartScreen RadioSet { width: 100%; }
    """
    # priority: the focused widget must not take Enter first (the name field
    # would only submit, the mode list would only toggle its highlighted row)
    BINDINGS = [Binding("enter", "accept", "Start", priority=True, show=False)]

    def __init__(self, initial: StartChoice) -> None:
        super().__init__()
        self.initial = initial

    def compose(self) -> ComposeResult:
        with Vertical():
            yield Label("dronehold — start")
            with RadioSet(id="mode"):
                yield RadioButton("flight (fly and record)", value=self.initial.mode == "flight", id="flight")
                yield RadioButton("replay (play a recording)", value=self.initial.mode == "replay", id="replay")
            yield Label("recording name / file:")
            yield Input(value=self.initial.name, id="name")
            with Horizontal():
                yield Button("OK", id="ok", variant="primary")

    def on_mount(self) -> None:
        self.query_one("#name", Input).focus()

    def current(self) -> StartChoice:
        mode = "replay" if self.query_one("#replay", RadioButton).value else "flight"
        name = self.query_one("#name", Input).value.strip() or self.initial.name
        return StartChoice(mode, name)

    def action_accept(self) -> None:
        self.dismiss(self.current())

    def on_button_pressed(self, event: Button.Pressed) -> None:
        self.dismiss(self.current())

    def on_key(self, event: events.Key) -> None:
        if event.key == "escape":
            event.stop()            # not on to the app, where Esc means quit
            self.dismiss(self.initial)


class _StartApp(App[StartChoice]):
    """Only the start screen, for a launcher that must know the choice before it
    starts anything (the thesis asks first, then connects or replays)."""

    def __init__(self, initial: StartChoice) -> None:
        super().__init__()
        self.initial = initial

    def on_mount(self) -> None:
        self.push_screen(StartScreen(self.initial), self.exit)


def ask_start(initial: StartChoice) -> StartChoice:
    """Show the start screen in the terminal and return the operator's choice
    (the pre-filled one if the screen is closed some other way)."""
    return _StartApp(initial).run() or initial

"""The help overlay (key ? or F1): the key map from `dronehold.tui.keys`, on a
modal screen over the live view. Flight keys keep working while it is open —
the app handles keys before any screen does — so emergency is never hidden
behind it. ?, F1 or Esc closes it.
"""

from __future__ import annotations

from rich.text import Text
from textual.app import ComposeResult
from textual.containers import Vertical
from textual.screen import ModalScreen
from textual.widgets import Static

from dronehold.tui import keys


class HelpScreen(ModalScreen[None]):
    DEFAULT_CSS = """
    HelpScreen { align: center middle; }
    HelpScreen > Vertical { width: auto; max-width: 100%; height: auto; max-height: 100%;
                            border: round $accent; background: $panel; padding: 0 1; }
    HelpScreen #help-text { width: auto; }
    """

    def compose(self) -> ComposeResult:
        text = Text("dronehold — keys\n", style="bold")
        text.append("\n".join(keys.help_lines()))
        text.append("\n\nHeld keys repeat; motion stops ~0.3 s after the last repeat."
                    "\nThe picture: +y up, x right; □ start, ■ HOLD points, H hold point.", style="dim")
        with Vertical():
            yield Static(text, id="help-text")

"""The event log pane: the newest `OperatorView.log` entries (failsafes,
keyframes, errors from the daemon's Event messages, plus the TUI's own notes:
request replies, timeouts, connect/disconnect), newest at the bottom, one line
each, coloured by severity. It draws whatever fits; nothing scrolls, so a
glance shows the latest.
"""

from __future__ import annotations

from rich.style import Style
from rich.text import Text
from textual.widget import Widget

from dronehold.tui.view import LogEntry

SEVERITY_STYLES = {"info": Style(), "warning": Style(color="yellow"), "error": Style(color="red", bold=True),
                   "critical": Style(color="white", bgcolor="red", bold=True)}


def render_log(entries: list[LogEntry], width: int, height: int) -> Text:
    shown = entries[-height:] if height > 0 else []
    out = Text(no_wrap=True, overflow="ellipsis")
    for i, e in enumerate(shown):
        line = Text(f"{e.t_s:7.1f}s ", Style(dim=True))
        line.append(f"{e.source:<10.10} ", Style(dim=True))
        line.append(e.text, SEVERITY_STYLES.get(e.severity, Style()))
        line.truncate(width, overflow="ellipsis")
        out.append_text(line)
        if i < len(shown) - 1:
            out.append("\n")
    return out


class EventLog(Widget):
    DEFAULT_CSS = "EventLog { height: 4; }"

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.entries: list[LogEntry] = []

    def show(self, entries: list[LogEntry]) -> None:
        self.entries = entries
        self.refresh()

    def render(self) -> Text:
        return render_log(self.entries, self.size.width, self.size.height)

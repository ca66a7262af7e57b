"""The top-down ASCII trajectory (window 2 of the reference thesis, Škoda 2014, §6.1.1), drawn into a
character grid by `render_trajectory` and shown by `TrajectoryView`.

Orientation follows the thesis: the picture is world-fixed, not heading-up — the
world frame's +y (forward at yaw 0, compass "N" in the indicators) points up the
screen and +x right, so flying forward with the compass pointing up draws the
trail upwards from the centre. The start square is the world origin at the
centre; the trail is `Telemetry.trajectory`; green squares mark every point
where HOLD was engaged (`hold_history`); `H` is the current hold point and `◇`
the GOTO waypoint; the drone is an arrow pointing along its yaw (clockwise
positive, so yaw 90° points right). The scale grows automatically to keep
everything on screen, in 1-2-2.5-5 steps, with a scale bar in metres. Terminal
cells are about twice as tall as wide, so a row spans twice the metres of a
column and the picture is not stretched.
"""

from __future__ import annotations

import math

from rich.style import Style
from rich.text import Text
from textual.widget import Widget

from dronehold.messages import Telemetry
from dronehold.tui.view import finite_pairs, state_value

CELL_ASPECT = 2.0       # a character cell's height / width
MIN_EXTENT_M = 1.0      # smallest half-width shown: hovering in place still has a scale

ARROWS = "↑↗→↘↓↙←↖"     # yaw 0, 45, ... 315 degrees (clockwise)

STYLE_TRAIL = Style(color="cyan", dim=True)
STYLE_HOLD_HISTORY = Style(color="green", bold=True)
STYLE_HOLD_NOW = Style(color="black", bgcolor="green", bold=True)
STYLE_WAYPOINT = Style(color="magenta", bold=True)
STYLE_START = Style(color="white", bold=True)
STYLE_DRONE = Style(color="yellow", bold=True)
STYLE_STALE = Style(color="grey50")
STYLE_BANNER = Style(color="white", bgcolor="red", bold=True)


def heading_arrow(yaw_deg: float) -> str:
    return ARROWS[int(round((yaw_deg % 360.0) / 45.0)) % 8]


def nice_step(x: float) -> float:
    """The smallest of 1, 2, 2.5, 5 x 10^k that is >= x."""
    if x <= 0:
        return 1.0
    k = math.floor(math.log10(x))
    for m in (1.0, 2.0, 2.5, 5.0, 10.0):
        step = m * 10.0 ** k
        if step >= x * (1 - 1e-9):
            return step
    return 10.0 ** (k + 1)


class _Grid:
    def __init__(self, width: int, height: int, m_per_col: float) -> None:
        self.width, self.height = width, height
        self.m_per_col = m_per_col
        self.cx, self.cy = (width - 1) // 2, (height - 1) // 2
        self.chars = [[" "] * width for _ in range(height)]
        self.styles: list[list[Style | None]] = [[None] * width for _ in range(height)]

    def cell(self, x_m: float, y_m: float) -> tuple[int, int]:
        col = self.cx + int(round(x_m / self.m_per_col))
        row = self.cy - int(round(y_m / (self.m_per_col * CELL_ASPECT)))
        return col, row

    def put(self, col: int, row: int, ch: str, style: Style | None) -> None:
        if 0 <= col < self.width and 0 <= row < self.height:
            self.chars[row][col] = ch
            self.styles[row][col] = style

    def plot(self, x_m: float, y_m: float, ch: str, style: Style | None) -> None:
        self.put(*self.cell(x_m, y_m), ch, style)

    def line(self, a: tuple[float, float], b: tuple[float, float], ch: str, style: Style | None) -> None:
        (c0, r0), (c1, r1) = self.cell(*a), self.cell(*b)
        n = max(abs(c1 - c0), abs(r1 - r0), 1)
        for i in range(n + 1):
            self.put(c0 + round((c1 - c0) * i / n), r0 + round((r1 - r0) * i / n), ch, style)

    def text_at(self, col: int, row: int, s: str, style: Style | None) -> None:
        for i, ch in enumerate(s):
            self.put(col + i, row, ch, style)

    def to_text(self) -> Text:
        out = Text(no_wrap=True, overflow="crop")
        for r in range(self.height):
            row_chars, row_styles = self.chars[r], self.styles[r]
            start = 0
            for c in range(1, self.width + 1):   # merge runs of one style into one span
                if c == self.width or row_styles[c] is not row_styles[start]:
                    out.append("".join(row_chars[start:c]), row_styles[start])
                    start = c
            if r < self.height - 1:
                out.append("\n")
        return out


def choose_scale(points: list[tuple[float, float]], width: int, plot_rows: int) -> float:
    """Metres per column so every point fits with the origin at the centre."""
    extent_x = max([MIN_EXTENT_M] + [abs(x) for x, _ in points]) * 1.1
    extent_y = max([MIN_EXTENT_M] + [abs(y) for _, y in points]) * 1.1
    half_cols = max((width - 1) // 2, 1)
    half_rows = max((plot_rows - 1) // 2, 1)
    return nice_step(max(extent_x / half_cols, extent_y / (half_rows * CELL_ASPECT)))


def scale_bar(m_per_col: float, max_cols: int) -> tuple[str, float]:
    """A bar of a round number of metres (1, 2 or 5 x 10^k) spanning at most
    max_cols columns between its end ticks: (text, metres)."""
    limit_m = m_per_col * max(max_cols - 1, 1)
    k = math.floor(math.log10(limit_m))
    length_m = max(m * 10.0 ** e for e in (k - 1, k) for m in (1.0, 2.0, 5.0) if m * 10.0 ** e <= limit_m * (1 + 1e-9))
    cols = max(int(round(length_m / m_per_col)), 1)
    return "├" + "─" * (cols - 1) + "┤", length_m


def _fmt_m(v: float) -> str:
    return f"{v:g} m" if v >= 1 else f"{v * 100:g} cm"


def render_trajectory(width: int, height: int, tel: Telemetry | None, status: str = "") -> Text:
    """The view as rich Text of exactly `height` lines of `width` cells.
    `tel` None = no live telemetry: draw only the frame and `status` as a banner."""
    width, height = max(width, 8), max(height, 3)
    plot_rows = height - 1          # the last row holds the scale bar and legend
    if tel is None:
        grid = _Grid(width, plot_rows, 1.0)
        grid.plot(0.0, 0.0, "□", STYLE_STALE)
        banner = f" {status or 'NO TELEMETRY'} "[:width]
        grid.text_at(max((width - len(banner)) // 2, 0), max(grid.cy - 1, 0), banner, STYLE_BANNER)
        text = grid.to_text()
        text.append("\n" + "scale --".ljust(width)[:width], STYLE_STALE)
        return text

    trail = finite_pairs(tel.trajectory)
    holds = finite_pairs(tel.hold_history)
    hold_now = finite_pairs(tel.hold_point[:2])
    waypoint = finite_pairs(tel.waypoint[:2])
    x, y = state_value(tel, "x"), state_value(tel, "y")
    yaw = state_value(tel, "yaw_deg")
    has_state = isinstance(tel.state, dict) and bool(tel.state)   # the EKF may not have published yet
    marks = trail + holds + ([(x, y)] if has_state else [])
    marks += hold_now + waypoint
    m_per_col = choose_scale(marks, width, plot_rows)
    grid = _Grid(width, plot_rows, m_per_col)

    for a, b in zip(trail, trail[1:]):
        grid.line(a, b, "·", STYLE_TRAIL)
    if len(trail) == 1:
        grid.plot(*trail[0], "·", STYLE_TRAIL)
    grid.plot(0.0, 0.0, "□", STYLE_START)
    for px, py in holds:                    # a HOLD engaged at the start shows as HOLD
        grid.plot(px, py, "■", STYLE_HOLD_HISTORY)
    for wx, wy in waypoint:
        grid.plot(wx, wy, "◇", STYLE_WAYPOINT)
    for hx, hy in hold_now:
        grid.plot(hx, hy, "H", STYLE_HOLD_NOW)
    if has_state:
        grid.plot(x, y, heading_arrow(yaw), STYLE_DRONE)
    else:
        note = " no position estimate "[:width]
        grid.text_at(max((width - len(note)) // 2, 0), max(grid.cy - 2, 0), note, STYLE_STALE)
    grid.text_at(0, 0, "+y", Style(dim=True))   # which way is up (world +y)

    text = grid.to_text()
    bar, length_m = scale_bar(m_per_col, max(width // 3, 4))
    legend = "  □start ■HOLD Hhold ◇goto"
    bottom = f"{bar} {_fmt_m(length_m)}"
    text.append("\n")
    text.append(bottom[:width], Style(bold=True))
    rest = width - len(bottom)
    if rest > 0:
        text.append(legend[:rest].ljust(rest), Style(dim=True))
    return text


class TrajectoryView(Widget):
    """Draws the operator view's live telemetry; `renders` counts frames drawn."""

    DEFAULT_CSS = "TrajectoryView { height: 1fr; }"

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.telemetry: Telemetry | None = None
        self.status = "WAITING FOR TELEMETRY"
        self.renders = 0

    def show(self, tel: Telemetry | None, status: str = "") -> None:
        self.telemetry, self.status = tel, status
        self.refresh()

    def render(self) -> Text:
        self.renders += 1
        return render_trajectory(self.size.width, self.size.height, self.telemetry, self.status)

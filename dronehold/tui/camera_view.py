"""The camera pane: `Telemetry.thumbnail` (gray bytes of `thumbnail_size`) drawn
with half-block characters — each cell is "▀" with the upper pixel as the
foreground colour and the lower pixel as the background, so a W x H cell pane
shows W x 2H pixels — and the tracker's matched points (`Telemetry.points_2d`,
in full-image pixels of the settings' camera size, 640x360) overlaid as "+".
The image keeps its aspect ratio inside the pane. Points toggle with key P.

`render_camera` returns a rich renderable made of pre-built segments (styles
cached per quantised gray pair) because this pane is the most cells to draw at
10 Hz.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from rich.color import Color
from rich.console import Console, ConsoleOptions, RenderResult
from rich.segment import Segment
from rich.style import Style
from textual.widget import Widget

from dronehold.messages import Telemetry

GRAY_LEVELS = 32            # quantisation of the gray values (keeps the style cache small)
POINT_STYLE = Style(color="bright_yellow", bold=True)
MESSAGE_STYLE = Style(color="grey50")


@lru_cache(maxsize=GRAY_LEVELS * GRAY_LEVELS)
def _half_block_style(top: int, bottom: int) -> Style:
    def gray(level: int) -> Color:
        v = int(round(level * 255 / (GRAY_LEVELS - 1)))
        return Color.from_rgb(v, v, v)
    return Style(color=gray(top), bgcolor=gray(bottom))


class CellLines:
    """A rich renderable of ready-made lines of segments, one per row."""

    def __init__(self, lines: list[list[Segment]]) -> None:
        self.lines = lines

    def __rich_console__(self, console: Console, options: ConsoleOptions) -> RenderResult:
        for i, line in enumerate(self.lines):
            yield from line
            if i < len(self.lines) - 1:
                yield Segment.line()

    @property
    def plain(self) -> str:
        return "\n".join("".join(seg.text for seg in line) for line in self.lines)


def fit(img_w: int, img_h: int, cols: int, rows: int) -> tuple[int, int]:
    """Largest (cols, pixel rows) with the image's aspect inside cols x 2*rows pixels."""
    px_rows = 2 * rows
    if img_w <= 0 or img_h <= 0 or cols <= 0 or rows <= 0:
        return 0, 0
    if cols * img_h <= px_rows * img_w:
        w, h = cols, max(int(round(cols * img_h / img_w)), 1)
    else:
        w, h = max(int(round(px_rows * img_w / img_h)), 1), px_rows
    return min(w, cols), min(h + (h & 1), px_rows)   # even pixel rows: whole cells


def _message(cols: int, rows: int, text: str) -> CellLines:
    lines = []
    for r in range(rows):
        s = text.center(cols)[:cols] if r == rows // 2 else " " * cols
        lines.append([Segment(s, MESSAGE_STYLE)])
    return CellLines(lines)


def render_camera(cols: int, rows: int, tel: Telemetry | None, show_points: bool,
                  camera_size: tuple[int, int] = (640, 360), status: str = "") -> CellLines:
    cols, rows = max(cols, 1), max(rows, 1)
    if tel is None:
        return _message(cols, rows, status or "NO VIDEO")
    size = tel.thumbnail_size
    if len(size) != 2 or size[0] <= 0 or size[1] <= 0 or len(tel.thumbnail) != size[0] * size[1]:
        return _message(cols, rows, "no camera image")
    img_w, img_h = int(size[0]), int(size[1])
    img = np.frombuffer(tel.thumbnail, dtype=np.uint8).reshape(img_h, img_w)
    w, h = fit(img_w, img_h, cols, rows)
    # nearest-neighbour resample to w x h pixels, then quantise
    ys = ((np.arange(h) + 0.5) * img_h / h).astype(np.intp).clip(0, img_h - 1)
    xs = ((np.arange(w) + 0.5) * img_w / w).astype(np.intp).clip(0, img_w - 1)
    levels = (img[np.ix_(ys, xs)].astype(np.uint16) * (GRAY_LEVELS - 1) + 127) // 255
    cell_rows = h // 2
    points = np.zeros((cell_rows, w), dtype=bool)
    if show_points and len(tel.points_2d) >= 2:
        uv = np.asarray(tel.points_2d[: len(tel.points_2d) // 2 * 2], dtype=float).reshape(-1, 2)
        uv = uv[np.isfinite(uv).all(axis=1) & (np.abs(uv) < 1e6).all(axis=1)]
        c = np.floor(uv[:, 0] * w / camera_size[0]).astype(int)
        r = np.floor(uv[:, 1] * h / camera_size[1] / 2).astype(int)
        ok = (c >= 0) & (c < w) & (r >= 0) & (r < cell_rows)
        points[r[ok], c[ok]] = True
    pad_l = (cols - w) // 2
    pad_r = cols - w - pad_l
    top_pad = (rows - cell_rows) // 2
    blank = [Segment(" " * cols)]
    lines: list[list[Segment]] = [blank] * top_pad
    for r in range(cell_rows):
        top, bottom = levels[2 * r].tolist(), levels[2 * r + 1].tolist()
        line = [Segment(" " * pad_l)] if pad_l else []
        for c in range(w):
            style = _half_block_style(top[c], bottom[c])
            if points[r, c]:
                line.append(Segment("+", POINT_STYLE + Style(bgcolor=style.bgcolor)))
            else:
                line.append(Segment("▀", style))
        if pad_r:
            line.append(Segment(" " * pad_r))
        lines.append(line)
    lines += [blank] * (rows - len(lines))
    return CellLines(lines)


class CameraView(Widget):
    DEFAULT_CSS = "CameraView { height: 1fr; }"

    def __init__(self, camera_size: tuple[int, int], show_points: bool = True, **kw) -> None:
        super().__init__(**kw)
        self.camera_size = camera_size
        self.show_points = show_points
        self.telemetry: Telemetry | None = None
        self.status = "NO VIDEO"
        self.renders = 0

    def show(self, tel: Telemetry | None, status: str = "") -> None:
        self.telemetry, self.status = tel, status
        self.refresh()

    def toggle_points(self) -> bool:
        self.show_points = not self.show_points
        self.refresh()
        return self.show_points

    def render(self) -> CellLines:
        self.renders += 1
        return render_camera(self.size.width, self.size.height, self.telemetry, self.show_points,
                             self.camera_size, self.status)

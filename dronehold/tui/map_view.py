"""The map in 3D (the third window of the operator UI in the reference thesis,
Škoda 2014, §6.1): the map's points, the keyframes as small camera frusta, the
drone with its heading and its 3D trail,
and the world axes at the origin (x red, y green, z blue), drawn with braille
cells — each cell holds 2 x 4 dots, so a W x H pane has 2W x 4H nearly square
dots — by `render_map`, shown by `MapPane`.

The projection is an orbit camera around a centre (`Orbit`): azimuth about the
world's up axis, elevation above the horizon, a zoom factor, and a mild
perspective (far things shrink) for depth. At azimuth 0 and elevation 90 the
picture is the top-down trajectory's (world +y up the screen, +x right). The
scene is fitted to the pane from its points, keyframes and trail (the 90th
percentile of their distance from their median, so a few wild points do not
shrink the map to a dot). Mouse drag turns, the wheel zooms; the keys are in
`keys.py` (arrows turn, +/- zoom, 0 resets, M switches the layout).

Each cell takes the colour of the most important thing in it: drone > keyframes
> axes > trail > map points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from rich.segment import Segment
from rich.style import Style
from textual import events
from textual.widget import Widget

from dronehold.mapview import MapScene
from dronehold.messages import Telemetry
from dronehold.tui.camera_view import CellLines
from dronehold.tui.view import state_value

TURN_STEP_DEG = 15.0          # per arrow key
DRAG_DEG_PER_CELL = 4.0       # per cell the mouse moves while dragging
ZOOM_STEP = 1.25              # per wheel notch or +/- key
DEFAULT_AZ_DEG, DEFAULT_EL_DEG = -30.0, 35.0
MIN_EXTENT_M = 1.0
MAX_LINE_DOTS = 400           # samples along one drawn segment at most

# layers, lowest priority first; a cell shows the colour of its highest layer
LAYERS = ("points", "trail", "axis_x", "axis_y", "axis_z", "keyframes", "drone")
LAYER_STYLES = {
    "points": Style(color="grey70"), "trail": Style(color="yellow", dim=True),
    "axis_x": Style(color="red"), "axis_y": Style(color="green"), "axis_z": Style(color="blue"),
    "keyframes": Style(color="cyan", bold=True), "drone": Style(color="bright_yellow", bold=True),
}
LEGEND_STYLE = Style(dim=True)
MESSAGE_STYLE = Style(color="grey50")
BANNER_STYLE = Style(color="white", bgcolor="red", bold=True)
DRONE_GLYPH = "◆"
# braille dot bits: row r (0..3) and column c (0..1) of a cell
_DOT_BITS = np.array([[0x01, 0x08], [0x02, 0x10], [0x04, 0x20], [0x40, 0x80]], dtype=np.int64)


@dataclass
class Orbit:
    """How the map is looked at; shared by every map pane of the app."""
    az_deg: float = DEFAULT_AZ_DEG
    el_deg: float = DEFAULT_EL_DEG
    zoom: float = 1.0

    def turn(self, d_az: float, d_el: float) -> None:
        self.az_deg = (self.az_deg + d_az + 180.0) % 360.0 - 180.0
        self.el_deg = min(89.0, max(-89.0, self.el_deg + d_el))

    def zoom_by(self, factor: float) -> None:
        self.zoom = min(50.0, max(0.05, self.zoom * factor))

    def reset(self) -> None:
        self.az_deg, self.el_deg, self.zoom = DEFAULT_AZ_DEG, DEFAULT_EL_DEG, 1.0

    def rotation(self) -> np.ndarray:
        """World -> view axes (right, up, depth away from the viewer)."""
        a, e = math.radians(self.az_deg), math.radians(self.el_deg)
        ca, sa, ce, se = math.cos(a), math.sin(a), math.cos(e), math.sin(e)
        right = np.array([ca, -sa, 0.0])
        fwd = np.array([sa, ca, 0.0])                   # horizontal direction into the screen
        up = np.array([0.0, 0.0, ce]) + fwd * se
        depth = fwd * ce - np.array([0.0, 0.0, se])
        return np.stack([right, up, depth])


@dataclass(frozen=True)
class Scene:
    """Everything the map pane draws, in world metres."""
    points: np.ndarray                  # (N, 3)
    keyframes: list[np.ndarray]         # 4x4 T_world_from_cam
    trail: np.ndarray                   # (M, 3)
    drone: np.ndarray | None            # (3,) or None before the first state
    yaw_deg: float = 0.0
    shown: int = 0
    total: int = 0
    in_sync: bool = True


def scene_from(map_scene: MapScene, trail: list[tuple[float, float, float]], tel: Telemetry | None) -> Scene:
    has_state = tel is not None and isinstance(tel.state, dict) and bool(tel.state)
    drone = np.array([state_value(tel, "x"), state_value(tel, "y"), state_value(tel, "z")]) if has_state else None
    return Scene(map_scene.world_points(), map_scene.keyframe_poses_world(),
                 np.asarray(trail, float).reshape(-1, 3), drone, state_value(tel, "yaw_deg") if has_state else 0.0,
                 map_scene.n_points, map_scene.points_total, map_scene.in_sync or map_scene.map_id is None)


def frustum_segments(T: np.ndarray, size: float) -> np.ndarray:
    """A camera symbol: its centre joined to the four corners of an image
    rectangle `size` in front (camera z forward, x right, y down), plus the rectangle."""
    c = T[:3, 3]
    corners = np.array([[-1.0, -0.6, 1.2], [1.0, -0.6, 1.2], [1.0, 0.6, 1.2], [-1.0, 0.6, 1.2]]) * size
    w = corners @ T[:3, :3].T + c
    segs = [(c, w[i]) for i in range(4)] + [(w[i], w[(i + 1) % 4]) for i in range(4)]
    return np.array(segs)


def _robust_fit(p: np.ndarray) -> tuple[np.ndarray, float]:
    """Median centre and the 90th percentile distance from it."""
    p = p[np.isfinite(p).all(axis=1)]
    if not len(p):
        return np.zeros(3), 0.0
    centre = np.median(p, axis=0)
    return centre, float(np.percentile(np.linalg.norm(p - centre, axis=1), 90))


_MAP_FIT: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}   # id(points) -> (points, centre, radius)


def fit_extent(scene: Scene) -> tuple[np.ndarray, float]:
    """Centre and half-size (metres) that keep most of the scene in the pane:
    the map's robust fit (cached per map summary), grown to hold the trail and the drone."""
    moving = [p for p in (scene.trail, scene.drone[None, :] if scene.drone is not None else None)
              if p is not None and len(p)]
    moving_p = np.concatenate(moving) if moving else np.zeros((0, 3))
    fixed = scene.points
    if scene.keyframes:
        fixed = np.concatenate([fixed, np.array([T[:3, 3] for T in scene.keyframes])])
    if len(fixed):
        cached = _MAP_FIT.get(id(scene.points))
        if cached is None or cached[0] is not scene.points:
            _MAP_FIT.clear()
            cached = (scene.points, *_robust_fit(fixed))
            _MAP_FIT[id(scene.points)] = cached
        centre, radius = cached[1], cached[2]
        if len(moving_p):
            radius = max(radius, float(np.abs(moving_p - centre).max()))
    elif len(moving_p):
        centre, radius = _robust_fit(moving_p)
        radius = max(radius, float(np.abs(moving_p - centre).max()))
    else:
        return np.zeros(3), MIN_EXTENT_M
    return centre, max(radius * 1.15, MIN_EXTENT_M)


class _Canvas:
    """Braille dot layers of a cols x rows pane, projected through an Orbit."""

    def __init__(self, cols: int, rows: int, orbit: Orbit, centre: np.ndarray, extent: float) -> None:
        self.cols, self.rows = cols, rows
        self.w, self.h = 2 * cols, 4 * rows
        self.dots = np.zeros((len(LAYERS), self.h, self.w), dtype=bool)
        self.R = orbit.rotation()
        self.centre = centre
        self.k = orbit.zoom * (min(self.w, self.h) / 2.0) / extent     # dots per metre at the centre
        self.persp_d = 4.0 * extent                                     # viewer distance (mild perspective)

    def project(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world -> (N, 2) dot coordinates and a mask of the drawable ones."""
        v = (np.asarray(p, float).reshape(-1, 3) - self.centre) @ self.R.T
        f = self.persp_d / np.maximum(self.persp_d + v[:, 2], 1e-6)
        ok = (v[:, 2] > -0.9 * self.persp_d) & np.isfinite(v).all(axis=1)
        x = self.w / 2.0 + v[:, 0] * f * self.k
        y = self.h / 2.0 - v[:, 1] * f * self.k
        return np.stack([x, y], axis=1), ok

    def _set(self, layer: int, xy: np.ndarray) -> None:
        xi, yi = np.floor(xy[:, 0]).astype(np.int64), np.floor(xy[:, 1]).astype(np.int64)
        inside = (xi >= 0) & (xi < self.w) & (yi >= 0) & (yi < self.h)
        self.dots[layer, yi[inside], xi[inside]] = True

    def points(self, layer: str, p: np.ndarray) -> None:
        if len(p):
            xy, ok = self.project(p)
            self._set(LAYERS.index(layer), xy[ok])

    def segments(self, layer: str, segs: np.ndarray) -> None:
        """(S, 2, 3) world segments drawn as dotted lines."""
        if not len(segs):
            return
        a, ok_a = self.project(segs[:, 0])
        b, ok_b = self.project(segs[:, 1])
        ok = ok_a & ok_b
        a, b = a[ok], b[ok]
        if not len(a):
            return
        span = np.abs(b - a).max(axis=1)
        span = span[np.isfinite(span)]
        n = int(min(max(span.max() if len(span) else 1.0, 1.0), MAX_LINE_DOTS)) + 1
        t = np.linspace(0.0, 1.0, n)[None, :, None]
        self._set(LAYERS.index(layer), (a[:, None, :] + (b - a)[:, None, :] * t).reshape(-1, 2))

    def cell_of(self, p: np.ndarray) -> tuple[int, int] | None:
        xy, ok = self.project(p)
        if not ok[0]:
            return None
        c, r = int(xy[0, 0] // 2), int(xy[0, 1] // 4)
        return (c, r) if 0 <= c < self.cols and 0 <= r < self.rows else None

    def cells(self) -> tuple[np.ndarray, np.ndarray]:
        """Per cell: the braille code of every layer's dots, and the highest layer present (-1: none)."""
        d = self.dots.reshape(len(LAYERS), self.rows, 4, self.cols, 2)
        per_layer = np.einsum("lrycx,yx->lrc", d.astype(np.int64), _DOT_BITS)
        code = np.bitwise_or.reduce(per_layer, axis=0)
        present = per_layer > 0
        top = np.where(present.any(axis=0), len(LAYERS) - 1 - np.argmax(present[::-1], axis=0), -1)
        return code, top


@lru_cache(maxsize=256)
def _braille(code: int) -> str:
    return chr(0x2800 + code) if code else " "


def _line_segments(chars: list[str], tops: list[int]) -> list[Segment]:
    """One row of cells as segments, merging runs of one style."""
    out, start = [], 0
    for c in range(1, len(chars) + 1):
        if c == len(chars) or tops[c] != tops[start]:
            style = LAYER_STYLES[LAYERS[tops[start]]] if tops[start] >= 0 else None
            out.append(Segment("".join(chars[start:c]), style))
            start = c
    return out


def _fmt_m(v: float) -> str:
    return f"{v:.3g} m" if v >= 1 else f"{v * 100:.3g} cm"


def legend(scene: Scene, orbit: Orbit, extent: float) -> str:
    pts = f"{scene.shown}" if scene.shown == scene.total else f"{scene.shown}/{scene.total}"
    sync = "" if scene.in_sync else " (catching up)"
    return (f" map {pts} pts {len(scene.keyframes)} kf{sync}  az {orbit.az_deg:.0f}° el {orbit.el_deg:.0f}°"
            f" ↔{_fmt_m(2 * extent / orbit.zoom)}  drag/←→↑↓ turn, wheel/+- zoom, 0 reset")


def render_map(cols: int, rows: int, scene: Scene | None, orbit: Orbit, status: str = "") -> CellLines:
    """The pane as exactly `rows` lines of `cols` cells (the last one a legend).
    `scene` None = no live telemetry: only `status` as a banner."""
    cols, rows = max(cols, 4), max(rows, 2)
    plot_rows = rows - 1
    if scene is None:
        lines = [[Segment(" " * cols)] for _ in range(plot_rows)]
        banner = f" {status or 'NO TELEMETRY'} "[:cols]
        pad = max((cols - len(banner)) // 2, 0)
        lines[plot_rows // 2] = [Segment(" " * pad), Segment(banner, BANNER_STYLE),
                                 Segment(" " * (cols - pad - len(banner)))]
        lines.append([Segment("map --".ljust(cols)[:cols], MESSAGE_STYLE)])
        return CellLines(lines)

    centre, extent = fit_extent(scene)
    cv = _Canvas(cols, plot_rows, orbit, centre, extent)
    cv.points("points", scene.points)
    if len(scene.trail) >= 2:
        cv.segments("trail", np.stack([scene.trail[:-1], scene.trail[1:]], axis=1))
    axis = 0.25 * extent
    for name, d in (("axis_x", (axis, 0, 0)), ("axis_y", (0, axis, 0)), ("axis_z", (0, 0, axis))):
        cv.segments(name, np.array([[(0.0, 0.0, 0.0), d]]))
    if scene.keyframes:
        cv.segments("keyframes", np.concatenate([frustum_segments(T, 0.04 * extent) for T in scene.keyframes]))
    drone_cell = None
    if scene.drone is not None:
        yaw = math.radians(scene.yaw_deg)           # clockwise from +y
        nose = scene.drone + 0.12 * extent * np.array([math.sin(yaw), math.cos(yaw), 0.0])
        cv.segments("drone", np.array([[scene.drone, nose]]))
        drone_cell = cv.cell_of(scene.drone[None, :])

    code, top = cv.cells()
    code_rows, top_rows = code.tolist(), top.tolist()
    lines = []
    for r in range(plot_rows):
        chars = [_braille(c) for c in code_rows[r]]
        tops = top_rows[r]
        if drone_cell is not None and drone_cell[1] == r:
            chars[drone_cell[0]] = DRONE_GLYPH
            tops[drone_cell[0]] = len(LAYERS) - 1
        lines.append(_line_segments(chars, tops))
    if scene.drone is None and not len(scene.points):
        note = " no map and no position yet "[:cols]
        pad = max((cols - len(note)) // 2, 0)
        lines[plot_rows // 2] = [Segment(" " * pad), Segment(note, MESSAGE_STYLE),
                                 Segment(" " * (cols - pad - len(note)))]
    lines.append([Segment(legend(scene, orbit, extent)[:cols].ljust(cols), LEGEND_STYLE)])
    return CellLines(lines)


class MapPane(Widget):
    """Draws the map scene through the app's shared Orbit; drag turns it, the wheel zooms."""

    DEFAULT_CSS = "MapPane { height: 1fr; }"

    def __init__(self, orbit: Orbit, **kw) -> None:
        super().__init__(**kw)
        self.orbit = orbit
        self.scene: Scene | None = None
        self.status = "WAITING FOR TELEMETRY"
        self.renders = 0
        self._drag: tuple[int, int] | None = None

    def show(self, scene: Scene | None, status: str = "") -> None:
        self.scene, self.status = scene, status
        if self.display:
            self.refresh()

    def render(self) -> CellLines:
        self.renders += 1
        return render_map(self.size.width, self.size.height, self.scene, self.orbit, self.status)

    def _changed(self) -> None:
        """The orbit is shared: every map pane redraws."""
        for pane in self.app.query(MapPane):
            pane.refresh()

    def on_mouse_down(self, event: events.MouseDown) -> None:
        self._drag = (event.screen_x, event.screen_y)
        self.capture_mouse()

    def on_mouse_move(self, event: events.MouseMove) -> None:
        if self._drag is None:
            return
        dx, dy = event.screen_x - self._drag[0], event.screen_y - self._drag[1]
        if dx or dy:
            self._drag = (event.screen_x, event.screen_y)
            self.orbit.turn(dx * DRAG_DEG_PER_CELL, dy * DRAG_DEG_PER_CELL)
            self._changed()

    def on_mouse_up(self, event: events.MouseUp) -> None:
        self._drag = None
        self.release_mouse()

    def on_mouse_scroll_up(self, event: events.MouseScrollUp) -> None:
        self.orbit.zoom_by(ZOOM_STEP)
        self._changed()
        event.stop()

    def on_mouse_scroll_down(self, event: events.MouseScrollDown) -> None:
        self.orbit.zoom_by(1.0 / ZOOM_STEP)
        self._changed()
        event.stop()

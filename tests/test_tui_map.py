"""The 3D map view (tui/map_view.py): the projection puts things where they
belong, keyframes and the drone are drawn in their colours, the orbit turns,
zooms and resets with keys, the mouse drag and the wheel; key M cycles the
layouts; a stale feed blanks the map; a missed summary is caught up."""

from __future__ import annotations

import numpy as np
import pytest

from dronehold import config
from dronehold.mapview import MapScene
from dronehold.messages import Telemetry
from dronehold.tui import keys
from dronehold.tui.app import OperatorApp, screen_text
from dronehold.tui.fake import FakeClient, sample_map_view, sample_telemetry
from dronehold.tui.map_view import (DEFAULT_AZ_DEG, DRONE_GLYPH, LAYER_STYLES, MapPane, Orbit, Scene,
                                    render_map, scene_from)


def _scene(points=(), keyframes=(), trail=(), drone=None) -> Scene:
    return Scene(np.asarray(points, float).reshape(-1, 3), list(keyframes), np.asarray(trail, float).reshape(-1, 3),
                 None if drone is None else np.asarray(drone, float), shown=len(points), total=len(points))


def _dot_cells(lines, layer: str = "points") -> set[tuple[int, int]]:
    """Cells drawn in one layer's colour."""
    out = set()
    for r, line in enumerate(lines.lines[:-1]):
        c = 0
        for seg in line:
            if seg.style == LAYER_STYLES[layer]:
                out |= {(r, c + i) for i, ch in enumerate(seg.text) if ch != " "}
            c += len(seg.text)
    return out


def test_top_down_view_puts_plus_y_up_and_plus_x_right():
    orbit = Orbit(az_deg=0.0, el_deg=89.0)
    right = _dot_cells(render_map(40, 21, _scene(points=[[2.0, 0, 0], [-2.0, 0, 0]]), orbit))
    (r_a, c_a), (r_b, c_b) = sorted(right, key=lambda rc: rc[1])
    assert abs(r_a - r_b) <= 1 and c_b - c_a > 10            # both on one row, far apart left-right
    x_axis = _dot_cells(render_map(40, 21, _scene(points=[[2.0, 0, 0], [-2.0, 0, 0]]), orbit), "axis_x")
    assert min(c for _, c in x_axis) >= 19                   # the red x axis points right
    up = _dot_cells(render_map(40, 21, _scene(points=[[0, 2.0, 0], [0, -2.0, 0]]), orbit))
    assert len({c for _, c in up}) <= 2 and max(r for r, _ in up) - min(r for r, _ in up) > 5


def test_turning_and_zooming_move_the_picture_and_reset_restores_it():
    scene = _scene(points=np.random.default_rng(1).uniform(-3, 3, (300, 3)))
    orbit = Orbit()
    base = render_map(50, 20, scene, orbit).plain
    orbit.turn(45.0, 0.0)
    turned = render_map(50, 20, scene, orbit).plain
    orbit.zoom_by(2.0)
    zoomed = render_map(50, 20, scene, orbit).plain
    assert len({base, turned, zoomed}) == 3
    orbit.reset()
    assert render_map(50, 20, scene, orbit).plain == base and orbit.az_deg == DEFAULT_AZ_DEG


def test_keyframes_drone_and_trail_are_drawn_in_their_colours():
    T = np.eye(4)
    T[:3, 3] = [1.0, 1.0, 1.0]
    lines = render_map(60, 24, _scene(points=[[3, 3, 0], [-3, -3, 0]], keyframes=[T],
                                      trail=[[0, 0, 1], [0.5, 0.2, 1], [1, 0.5, 1]], drone=[1.0, 0.5, 1.0]), Orbit())
    styles = {seg.style for line in lines.lines for seg in line if seg.text.strip()}
    for layer in ("points", "keyframes", "trail", "drone"):
        assert LAYER_STYLES[layer] in styles, layer
    assert lines.plain.count(DRONE_GLYPH) == 1
    assert "2 pts 1 kf" in lines.plain.split("\n")[-1]


def test_no_telemetry_blanks_the_map_and_sizes_are_exact():
    for cols, rows in ((4, 2), (37, 18), (95, 42)):
        lines = render_map(cols, rows, None, Orbit(), "NO TELEMETRY / DISCONNECTED").plain.split("\n")
        assert len(lines) == rows and all(len(line) == cols for line in lines)
        assert DRONE_GLYPH not in "".join(lines)


def test_scene_from_the_operator_view_has_the_map_and_the_3d_trail():
    scene = MapScene()
    assert scene.apply(sample_map_view(300))
    s = scene_from(scene, [(0.0, 0.0, 1.0), (0.1, 0.0, 1.1)], sample_telemetry(30))
    assert s.points.shape == (300, 3) and len(s.keyframes) == 6 and s.trail.shape == (2, 3)
    assert s.drone is not None and s.drone[2] == pytest.approx(sample_telemetry(30).state["z"])


def test_map_keys_are_bound_and_local():
    for token, command in (("m", "map_layout"), ("left", "map_turn"), ("+", "map_zoom"), ("-", "map_zoom"),
                           ("0", "map_reset")):
        b = keys.lookup(token)
        assert b is not None and b.command == command and b.local


class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


async def _feed(app, clock, steps=range(40, 46)):
    for step in steps:
        clock.t += 0.1
        app.handle_message(sample_telemetry(step))


async def test_m_cycles_layouts_and_keys_turn_zoom_reset_without_requests():
    clock, client = Clock(), FakeClient()
    app = OperatorApp(config.Settings(), client=client, clock=clock, tick_s=None)
    async with app.run_test(size=(120, 40)) as pilot:
        app.handle_message(sample_map_view(2000))
        await _feed(app, clock)
        side, split = app.query_one("#map_side", MapPane), app.query_one("#map_split", MapPane)
        assert not side.display and not split.display
        await pilot.press("m")
        await pilot.pause()
        assert app.map_layout == "map" and side.display and not app.query_one("#camera").display
        before = side.render().plain
        await pilot.press("left", "up", "+")
        await pilot.pause()
        assert app.orbit.az_deg == DEFAULT_AZ_DEG - 15.0 and app.orbit.zoom == pytest.approx(1.25)
        assert side.render().plain != before
        await pilot.press("0")
        await pilot.pause()
        assert side.render().plain == before
        await pilot.press("m")
        await pilot.pause()
        assert app.map_layout == "split" and split.display and app.query_one("#camera").display
        assert "2000 pts 6 kf" in screen_text(app)
        await pilot.press("m")
        await pilot.pause()
        assert app.map_layout == "camera" and not split.display and not side.display
        assert client.requests == []                         # map keys never reach the daemon


async def test_mouse_drag_turns_and_wheel_zooms():
    clock = Clock()
    app = OperatorApp(config.Settings(), client=FakeClient(), clock=clock, tick_s=None)
    async with app.run_test(size=(160, 48)) as pilot:
        app.handle_message(sample_map_view(500))
        await _feed(app, clock)
        await pilot.press("m", "m")
        await pilot.pause()
        az0, el0 = app.orbit.az_deg, app.orbit.el_deg
        await pilot.mouse_down("#map_split", offset=(10, 10))
        await pilot.hover("#map_split", offset=(15, 12))
        await pilot.mouse_up("#map_split", offset=(15, 12))
        await pilot.pause()
        assert app.orbit.az_deg != az0 and app.orbit.el_deg != el0
        pane = app.query_one("#map_split", MapPane)
        zoom0 = app.orbit.zoom
        await pane._on_message(_scroll(pane, up=True))
        await pilot.pause()
        assert app.orbit.zoom > zoom0


def _scroll(widget, up: bool):
    from textual import events
    cls = events.MouseScrollUp if up else events.MouseScrollDown
    return cls(widget, 5, 5, 0, 0, 0, False, False, False, screen_x=5, screen_y=5)


async def test_stale_telemetry_blanks_the_map():
    clock = Clock()
    app = OperatorApp(config.Settings(), client=FakeClient(), clock=clock, tick_s=None)
    async with app.run_test(size=(120, 40)) as pilot:
        app.handle_message(sample_map_view(300))
        await _feed(app, clock)
        await pilot.press("m")
        await pilot.pause()
        assert DRONE_GLYPH in app.query_one("#map_side", MapPane).render().plain
        clock.t += 5.0
        app.tick()
        await pilot.pause()
        plain = app.query_one("#map_side", MapPane).render().plain
        assert DRONE_GLYPH not in plain and "NO TELEMETRY" in plain


def test_telemetry_without_state_draws_no_drone():
    scene = MapScene()
    scene.apply(sample_map_view(100))
    s = scene_from(scene, [], Telemetry(link_ok=True))
    assert s.drone is None and DRONE_GLYPH not in render_map(40, 12, s, Orbit()).plain

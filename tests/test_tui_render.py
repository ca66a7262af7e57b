"""The panes' pure renderers and the operator view: glyph positions, orientation
(+y up, as the reference thesis (Škoda 2014) draws it), HOLD marks, auto-scaling, blanking when stale,
the half-block camera with points, and event de-duplication."""

from __future__ import annotations

import re

import numpy as np
import pytest

from dronehold.messages import Event, Telemetry
from dronehold.tui.camera_view import fit, render_camera
from dronehold.tui.indicators import bar, body_velocity, compass_tape, render_indicators
from dronehold.tui.trajectory import ARROWS, heading_arrow, nice_step, render_trajectory, scale_bar
from dronehold.tui.view import OperatorView

W, H = 41, 21       # odd: the start square sits exactly in the middle


def _tel(**kw) -> Telemetry:
    state = kw.pop("state", {})
    return Telemetry(state={"x": 0.0, "y": 0.0, "yaw_deg": 0.0, **state}, **kw)


def _find(text: str, chars: str) -> list[tuple[int, int]]:
    """Cells holding one of `chars` in the plot (the last row is the scale bar and legend)."""
    rows = text.split("\n")[:-1]
    return [(r, c) for r, line in enumerate(rows) for c, ch in enumerate(line) if ch in chars]


def test_start_square_is_centred_and_forward_is_up():
    plain = render_trajectory(W, H, _tel(state={"y": 0.8})).plain
    lines = plain.split("\n")
    assert len(lines) == H and all(len(line) == W for line in lines)
    (start,) = _find(plain, "□")
    (drone,) = _find(plain, ARROWS)
    assert start == ((H - 1 - 1) // 2, (W - 1) // 2)
    assert drone[1] == start[1] and drone[0] < start[0]       # straight up the screen


def test_drone_moves_right_and_down():
    r0, c0 = _find(render_trajectory(W, H, _tel(state={"x": 0.0, "y": 0.0})).plain, ARROWS)[0]
    r1, c1 = _find(render_trajectory(W, H, _tel(state={"x": 0.6, "y": -0.6})).plain, ARROWS)[0]
    assert c1 > c0 and r1 > r0


@pytest.mark.parametrize("yaw,arrow", [(0, "↑"), (45, "↗"), (90, "→"), (180, "↓"), (-90, "←"), (270, "←"), (359, "↑")])
def test_heading_arrow_is_clockwise(yaw, arrow):
    assert heading_arrow(yaw) == arrow


def test_hold_points_and_waypoint_are_marked():
    tel = _tel(state={"x": 0.5, "y": 0.5}, hold_history=[-0.5, 0.5, 0.5, -0.5], hold_point=[-0.5, 0.5, 1.0, 0.0],
               waypoint=[0.0, -0.6, 1.0, 0.0], trajectory=[0.0, 0.0, 0.25, 0.25, 0.5, 0.5])
    text = render_trajectory(W, H, tel)
    plain = text.plain
    assert len(_find(plain, "■")) == 1            # the other HOLD point is under the current one (H)
    assert len(_find(plain, "H")) == 1 and len(_find(plain, "◇")) == 1
    assert len(_find(plain, "·")) >= 2            # the trail between start and drone
    (hold_r, hold_c), = _find(plain, "H")
    (start_r, start_c), = _find(plain, "□")
    assert hold_c < start_c and hold_r < start_r  # (-0.5, +0.5): up and left
    # the HOLD mark is green
    (mr, mc), = _find(plain, "■")
    offset = sum(len(line) + 1 for line in plain.split("\n")[:mr]) + mc
    styles = [str(span.style) for span in text.spans if span.start <= offset < span.end]
    assert any("green" in s for s in styles)


def test_auto_scale_keeps_far_points_on_screen():
    near = render_trajectory(W, H, _tel(state={"x": 0.3, "y": 0.3})).plain
    far = render_trajectory(W, H, _tel(state={"x": 12.0, "y": -30.0}, trajectory=[0, 0, 12.0, -30.0])).plain
    assert _find(far, ARROWS)                     # still drawn
    near_m = re.search(r"┤ ([\d.]+) (c?m)", near)
    far_m = re.search(r"┤ ([\d.]+) (c?m)", far)
    to_m = lambda m: float(m.group(1)) / (100 if m.group(2) == "cm" else 1)   # noqa: E731
    assert to_m(far_m) > to_m(near_m)


def test_scale_helpers():
    assert [nice_step(v) for v in (0.03, 0.11, 0.21, 0.3, 0.7, 1.0, 3.0)] == [0.05, 0.2, 0.25, 0.5, 1.0, 1.0, 5.0]
    text, length_m = scale_bar(0.1, 13)
    assert length_m == 1.0 and text == "├" + "─" * 9 + "┤"
    text, length_m = scale_bar(0.25, 10)
    assert length_m == 2.0 and len(text) == 9


def test_no_telemetry_draws_no_drone():
    plain = render_trajectory(W, H, None, "NO TELEMETRY / DISCONNECTED").plain
    assert "NO TELEMETRY / DISCONNECTED" in plain
    assert not _find(plain, ARROWS + "■H")


def test_indicators_blank_when_stale():
    live = render_indicators(42, _tel(mode="HOLD", flight_state="hovering", battery_pct=77,
                                      state={"z": 1.25, "roll_deg": 3.0}), rate_hz=10.0).plain
    assert "HOLD" in live and "77 %" in live and "1.25 m" in live and "+3.0°" in live
    stale = render_indicators(42, None).plain
    assert "--" in stale and not re.search(r"\d", stale)


def test_tilt_bars_follow_the_seed():
    centre = lambda t: (len(t) - 2) // 2 + 1      # noqa: E731  (label char + centre cell)
    right = bar(15, 0.5, 0.0, "L", "R").plain
    assert right.index("█") > centre(right)
    # forward tilt (pitch < 0) is drawn to the left, as in the thesis
    fwd = bar(15, -0.5, 0.0, "F", "B").plain
    assert fwd.index("█") < centre(fwd)
    # velocity fill in red from the centre
    filled = bar(15, 0.0, 1.0, "L", "R")
    assert "━" in filled.plain and any("red" in str(s.style) for s in filled.spans)


def test_body_velocity_rotates_with_yaw():
    right, forward = body_velocity(_tel(state={"vx": 1.0, "vy": 0.0, "yaw_deg": 90.0}))
    assert forward == pytest.approx(1.0) and right == pytest.approx(0.0, abs=1e-9)


def test_compass_tape_centre():
    for yaw, letter in ((0, "N"), (90, "E"), (180, "S"), (270, "W"), (-90, "W")):
        tape = compass_tape(15, yaw).plain
        assert tape[len(tape) // 2] == letter


def test_camera_half_blocks_and_points():
    img = np.arange(80 * 45, dtype=np.uint32).reshape(45, 80) % 256
    tel = _tel(thumbnail=img.astype(np.uint8).tobytes(), thumbnail_size=[80, 45],
               points_2d=[0.0, 0.0, 320.0, 180.0, 639.0, 359.0, 700.0, 10.0])
    cols, rows = 32, 9
    out = render_camera(cols, rows, tel, show_points=True)
    lines = out.plain.split("\n")
    assert len(lines) == rows and all(len(line) == cols for line in lines)
    assert out.plain.count("+") == 3              # the point outside the image is dropped
    assert out.plain.count("▀") + 3 == 32 * 9     # fit(80x45 into 32x18 px) fills the pane
    assert "+" not in render_camera(cols, rows, tel, show_points=False).plain
    # upper pixel = foreground, lower = background
    seg = out.lines[0][1]
    assert seg.text == "▀" and seg.style.color.triplet != seg.style.bgcolor.triplet


def test_camera_fit_keeps_aspect():
    assert fit(640, 360, 32, 9) == (32, 18)
    assert fit(640, 360, 80, 9) == (32, 18)       # height-limited: letterboxed left/right
    assert fit(640, 360, 16, 40) == (16, 10)      # width-limited


def test_camera_bad_or_missing_image():
    assert "no camera image" in render_camera(30, 5, _tel(thumbnail=b"abc", thumbnail_size=[80, 45]), True).plain
    assert "DISCONNECTED" in render_camera(30, 5, None, True, status="DISCONNECTED").plain


def test_view_disconnects_after_silence_and_reconnects():
    v = OperatorView(no_telemetry_s=1.0, now=0.0)
    assert not v.check(0.0) and v.live(0.0) is None
    v.on_message(_tel(), 0.5)
    assert v.check(1.4) and v.live(1.4) is not None
    assert not v.check(1.6) and v.live(1.6) is None
    assert "DISCONNECTED" in v.log[-1].text
    v.on_message(_tel(), 2.0)
    assert v.check(2.0) and "reconnected" in v.log[-1].text


def test_view_deduplicates_events():
    v = OperatorView(no_telemetry_s=1.0, now=0.0)
    ev = {"t": 3.0, "source": "controller", "kind": "failsafe", "name": "stale_state", "active": True,
          "text": "", "severity": "warning"}
    v.on_message(_tel(events=[ev]), 0.1)
    v.on_message(_tel(events=[ev]), 0.2)          # telemetry repeats its newest events
    v.on_message(Event(t=3.0, source="controller", kind="failsafe", name="stale_state"), 0.3)
    texts = [e.text for e in v.log]
    assert texts.count("failsafe stale_state ON") == 1
    v.on_message(Event(t=4.0, source="mapper", kind="keyframe", text="keyframe 7 added"), 0.4)
    assert v.log[-1].text == "keyframe: keyframe 7 added" and v.log[-1].source == "mapper"


def test_no_state_yet_draws_no_drone_and_blanks_the_attitude():
    tel = Telemetry(mode="MANUAL", flight_state="landed", battery_pct=80, link_ok=True)   # EKF not publishing yet
    plain = render_trajectory(W, H, tel).plain
    assert not _find(plain, ARROWS) and "no position estimate" in plain and _find(plain, "□")
    ind = render_indicators(42, tel).plain
    assert "no state estimate" in ind and "80 %" in ind and "0.00 m" not in ind and "+0.0°" not in ind


def test_link_line_shows_round_trip_and_dead_stages():
    tel = _tel(link_ok=True, stages={"tracker": {"alive": False}, "ekf": {"alive": True}, "mapper": {"alive": False}})
    text = render_indicators(60, tel, rate_hz=9.8, rtt_ms=3.4).plain
    assert "tlm 9.8 Hz" in text and "rtt 3 ms" in text
    assert "stage down: mapper tracker" in text and "ekf" not in text
    assert "rtt --" in render_indicators(60, _tel(), rate_hz=10.0).plain


def _garbage_telemetry(rng) -> Telemetry:
    values = [0.0, -1.0, 1e-9, 3.7, -250.0, 1e12, -1e300, float("nan"), float("inf"), -float("inf")]

    def num():
        return values[int(rng.integers(len(values)))]

    def pick(options):
        return options[int(rng.integers(len(options)))]

    def flat(n):
        return [num() for _ in range(n)]

    state = {k: pick([num(), "x", None, [1], True]) for k in
             ("x", "y", "z", "vx", "vy", "vz", "roll_deg", "pitch_deg", "yaw_deg", "scale", "scale_confidence")}
    w, h = int(rng.integers(0, 5)), int(rng.integers(0, 5))
    return Telemetry(state=state if rng.random() < 0.8 else {}, trajectory=flat(int(rng.integers(0, 9))),
                     hold_history=flat(int(rng.integers(0, 5))), hold_point=flat(int(rng.integers(0, 5))),
                     waypoint=flat(int(rng.integers(0, 5))), points_2d=flat(int(rng.integers(0, 9))),
                     thumbnail=bytes(rng.integers(0, 256, int(rng.integers(0, 30))).astype(np.uint8)),
                     thumbnail_size=[w, h][: int(rng.integers(0, 3))], battery_pct=int(rng.integers(-5, 300)),
                     latency_ms={"a": num(), "b": "slow"}, stages={"x": {"alive": False}, "y": "?"},
                     mode=pick(["HOLD", "", "?" * 80]), failsafes=["f"] * int(rng.integers(0, 3)))


def test_garbage_telemetry_never_breaks_the_renderers():
    rng = np.random.default_rng(7)
    for _ in range(300):
        tel = _garbage_telemetry(rng)
        for width, height in ((8, 3), (41, 21), (95, 42)):
            assert len(render_trajectory(width, height, tel).plain.split("\n")) == height
            render_indicators(width, tel, rate_hz=10.0, rtt_ms=1.0)
            render_camera(width, height, tel, show_points=True)


def test_hold_at_the_start_shows_as_hold_and_latency_names_are_short():
    plain = render_trajectory(W, H, _tel(state={"x": 0.6}, hold_history=[0.0, 0.0])).plain
    assert _find(plain, "■") == [((H - 2) // 2, (W - 1) // 2)] and not _find(plain, "□")
    text = render_indicators(60, _tel(latency_ms={"frame_to_command_p50": 74.2, "frame_to_command_p95": 120.0})).plain
    assert "lat   f→c p50 74, f→c p95 120 ms" in text

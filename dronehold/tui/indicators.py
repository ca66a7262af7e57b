"""The status indicators (window 2 of the reference thesis, Škoda 2014, lower part), drawn by
`render_indicators` and shown by `Indicators`.

Roll and pitch are bars with the tilt as a marker and, in red, the body-frame
velocity along the same axis (the thesis's red velocity bars). As in the thesis,
tilting forward moves the pitch indicator to the left (F on the left, B on the
right). Between them in the thesis, here below them, a compass tape centred on the
yaw (N = yaw 0, clockwise). Then altitude, battery, flight state and mode,
tracking quality, map size, scale estimate, link health (drone link, the
telemetry rate here, the API round trip) and latency, the active failsafes
and any stage the daemon reports down. With no live telemetry every value is blanked to "--": a
stale picture must never look alive.
"""

from __future__ import annotations

import math

import numpy as np
from rich.style import Style
from rich.text import Text
from textual.widget import Widget

from dronehold.geometry import R_world_from_body
from dronehold.messages import Telemetry
from dronehold.tui.view import state_value

MAX_TILT_DEG = 12.0         # the firmware's default maximum tilt: a full bar
MAX_SPEED_M_S = 1.0         # a full velocity bar

QUALITY_STYLES = {"good": Style(color="green", bold=True), "bad": Style(color="yellow", bold=True),
                  "lost": Style(color="red", bold=True)}
MODE_STYLES = {"HOLD": Style(color="black", bgcolor="green", bold=True),
               "EMERGENCY": Style(color="white", bgcolor="red", bold=True),
               "LAND": Style(color="black", bgcolor="yellow", bold=True),
               "GOTO": Style(color="black", bgcolor="magenta", bold=True)}
LABEL = Style(dim=True)
BLANK = Style(color="grey50")
WARN = Style(color="red", bold=True)


def body_velocity(tel: Telemetry) -> tuple[float, float]:
    """World-frame velocity -> (right, forward) in the body's heading frame."""
    v_world = np.array([state_value(tel, "vx"), state_value(tel, "vy"), state_value(tel, "vz")])
    R = R_world_from_body(0.0, 0.0, math.radians(state_value(tel, "yaw_deg")))
    right, forward, _ = R.T @ v_world
    return float(right), float(forward)


def bar(width: int, marker: float, fill: float, left: str, right: str) -> Text:
    """A centred bar: `marker` and `fill` in [-1, 1] (clipped); fill drawn in red
    from the centre, the marker as a block on top."""
    inner = max(width - 2, 3) | 1       # odd, so there is a centre cell
    c = inner // 2
    cells = ["─"] * inner
    styles: list[Style | None] = [LABEL] * inner
    cells[c] = "┼"
    f = int(round(max(-1.0, min(1.0, fill)) * c))
    if f:
        for i in range(min(c, c + f), max(c, c + f) + 1):
            cells[i], styles[i] = "━", Style(color="red", bold=True)
    m = c + int(round(max(-1.0, min(1.0, marker)) * c))
    cells[m], styles[m] = "█", Style(color="yellow", bold=True)
    out = Text(left, LABEL)
    for ch, st in zip(cells, styles):
        out.append(ch, st)
    out.append(right, LABEL)
    return out


def compass_tape(width: int, yaw_deg: float, deg_per_cell: float = 15.0) -> Text:
    """A strip of headings centred on yaw: N E S W at 0/90/180/270, + at the diagonals."""
    width = max(width, 5) | 1
    c = width // 2
    out = Text()
    for i in range(width):
        a = (yaw_deg + (i - c) * deg_per_cell) % 360.0
        ch, st = "·", LABEL
        for centre, letter in ((0.0, "N"), (90.0, "E"), (180.0, "S"), (270.0, "W"), (360.0, "N")):
            if abs(a - centre) < deg_per_cell / 2:
                ch, st = letter, Style(bold=True)
        if ch == "·" and min(abs(a - d) for d in (45.0, 135.0, 225.0, 315.0)) < deg_per_cell / 2:
            ch = "+"
        if i == c:
            st = Style(reverse=True, bold=True)
        out.append(ch, st)
    return out


def _short(key: str) -> str:
    """Latency names as the link reports them, shortened for a narrow pane."""
    for long, short in (("frame_to_command", "f→c"), ("frame_to_cmd", "f→c"), ("navdata", "nav"),
                        ("command", "cmd"), ("_p50", " p50"), ("_p95", " p95"), ("_max", " max")):
        key = key.replace(long, short)
    return key


def _field(out: Text, label: str, value: str, style: Style | None = None) -> None:
    out.append(label, LABEL)
    out.append(value, style)


def render_indicators(width: int, tel: Telemetry | None, rate_hz: float = 0.0,
                      rtt_ms: float | None = None) -> Text:
    """Indicator lines for a pane `width` cells wide; tel None = everything blanked.
    rate_hz: telemetry rate seen here; rtt_ms: round trip of the last API request."""
    width = max(width, 24)
    bar_w = min(max(width - 22, 7), 31)
    lines: list[Text] = []
    if tel is None:
        for label in ("mode  ", "roll  ", "pitch ", "yaw   ", "alt   ", "track ", "scale ", "link  ", "fails "):
            t = Text(label, LABEL)
            t.append("--", BLANK)
            lines.append(t)
        return Text("\n").join(lines)

    has_state = isinstance(tel.state, dict) and bool(tel.state)   # the EKF may not have published yet
    roll, pitch = state_value(tel, "roll_deg"), state_value(tel, "pitch_deg")
    yaw, z, vz = state_value(tel, "yaw_deg"), state_value(tel, "z"), state_value(tel, "vz")
    v_right, v_forward = body_velocity(tel)

    t = Text()
    _field(t, "mode  ", f" {tel.mode} ", MODE_STYLES.get(tel.mode, Style(reverse=True, bold=True)))
    _field(t, "  ", tel.flight_state, Style(bold=True))
    lines.append(t)

    if has_state:
        t = Text()
        _field(t, "roll  ", f"{roll:+5.1f}° ")
        t.append_text(bar(bar_w, roll / MAX_TILT_DEG, v_right / MAX_SPEED_M_S, "L", "R"))
        _field(t, " v ", f"{v_right:+.2f}")
        lines.append(t)

        t = Text()
        _field(t, "pitch ", f"{pitch:+5.1f}° ")
        # the thesis: forward tilt (pitch < 0) and forward speed point the indicator left
        t.append_text(bar(bar_w, pitch / MAX_TILT_DEG, -v_forward / MAX_SPEED_M_S, "F", "B"))
        _field(t, " v ", f"{v_forward:+.2f}")
        lines.append(t)

        t = Text()
        _field(t, "yaw   ", f"{yaw % 360.0:5.1f}° ")
        t.append_text(compass_tape(bar_w + 2, yaw))
        lines.append(t)
    else:
        for label in ("roll  ", "pitch ", "yaw   "):
            t = Text(label, LABEL)
            t.append("-- (no state estimate yet)" if label == "roll  " else "--", BLANK)
            lines.append(t)

    t = Text()
    if has_state:
        _field(t, "alt   ", f"{z:5.2f} m")
        _field(t, " vz ", f"{vz:+.2f}")
    else:
        _field(t, "alt   ", "--", BLANK)
    battery = tel.battery_pct
    _field(t, "  bat ", f"{battery:3d} %", WARN if battery <= 20 else Style(color="green"))
    lines.append(t)

    t = Text()
    _field(t, "track ", tel.quality, QUALITY_STYLES.get(tel.quality))
    vision = tel.state.get("vision") if isinstance(tel.state, dict) else None
    if isinstance(vision, str) and vision != tel.quality:
        _field(t, " ekf ", vision, QUALITY_STYLES.get(vision))
    _field(t, "  map ", f"{tel.map_points} pts {tel.keyframes} kf")
    lines.append(t)

    t = Text()
    if has_state:
        scale = state_value(tel, "scale", 1.0)
        conf = state_value(tel, "scale_confidence", 0.0)
        _field(t, "scale ", f"{scale:.3f} m/unit")
        _field(t, "  conf ", f"{conf * 100:.0f} %")
    else:
        _field(t, "scale ", "--", BLANK)
    lines.append(t)

    t = Text()
    _field(t, "link  ", "drone ok" if tel.link_ok else "DRONE LINK LOST",
           Style(color="green") if tel.link_ok else WARN)
    _field(t, "  tlm ", f"{rate_hz:.1f} Hz")
    _field(t, "  rtt ", "--" if rtt_ms is None else f"{rtt_ms:.0f} ms")
    lines.append(t)

    if tel.latency_ms:
        t = Text("lat   ", LABEL)
        parts = []
        for k, v in tel.latency_ms.items():
            if isinstance(v, (int, float)) and not isinstance(v, bool):
                parts.append(f"{_short(k)} {v:.0f}")
        t.append(", ".join(parts) + " ms" if parts else "--")
        lines.append(t)

    t = Text("fails ", LABEL)
    if tel.failsafes:
        t.append(" ".join(tel.failsafes), WARN)
    else:
        t.append("none", Style(color="green"))
    down = sorted(name for name, st in tel.stages.items() if isinstance(st, dict) and st.get("alive") is False)
    if down:
        t.append("  stage down: ", LABEL)
        t.append(" ".join(down), WARN)
    lines.append(t)

    for line in lines:
        line.no_wrap = True
        line.overflow = "ellipsis"
        line.truncate(width, overflow="ellipsis")
    return Text("\n").join(lines)


class Indicators(Widget):
    DEFAULT_CSS = "Indicators { height: auto; }"

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.telemetry: Telemetry | None = None
        self.rate_hz = 0.0
        self.rtt_ms: float | None = None

    def show(self, tel: Telemetry | None, rate_hz: float, rtt_ms: float | None = None) -> None:
        self.telemetry, self.rate_hz, self.rtt_ms = tel, rate_hz, rtt_ms
        self.refresh(layout=True)

    def render(self) -> Text:
        return render_indicators(self.size.width or 40, self.telemetry, self.rate_hz, self.rtt_ms)

"""A recording read once into the series a person looks at afterwards: the
estimate and the truth, the HOLD intervals with their hold points, the
deviation from the hold point, scale and its confidence, tracking quality,
latency, failsafes, events, the map summaries and the camera's PaVE records.
`log plot` (recorder/plot.py) and `log export --foxglove` (recorder/foxglove.py)
both start from `load_flight`.

HOLD intervals come from the controller's `Command`s: mode HOLD with a target
(x, y, z, yaw_deg) — the hold point — from the first such command to the first
command in another mode or with another target. The deviation is measured for
the truth (the figure that counts, in simulator recordings: the true distance
from where the drone truly was when HOLD engaged, as `bench hold` and `demo
--script` measure it — the EKF's hold point is in its own, slightly wrong,
frame) and for the estimate (the estimate's distance from the controller's hold
point: what the controller saw), horizontally and in 3D.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from dronehold import messages as m
from dronehold.recorder.mcapfile import RecordingError, read_messages

QUALITY_LEVELS = {"good": 2, "bad": 1, "lost": 0}


@dataclass(frozen=True)
class HoldInterval:
    t0: float
    t1: float
    target: tuple[float, float, float, float]   # x, y, z, yaw_deg


@dataclass
class Flight:
    path: str
    states: list[m.State] = field(default_factory=list)
    truth: list[m.Truth] = field(default_factory=list)
    commands: list[m.Command] = field(default_factory=list)
    poses: list[m.VisualPose] = field(default_factory=list)
    events: list[m.Event] = field(default_factory=list)
    map_views: list[m.MapView] = field(default_factory=list)
    video: list[m.LinkBytes] = field(default_factory=list)
    holds: list[HoldInterval] = field(default_factory=list)

    # ------------------------------------------------------------- series
    @property
    def t0(self) -> float:
        """The first time in the recording (plots count seconds from here)."""
        ts = [s[0].t for s in (self.states, self.truth, self.commands, self.poses) if s]
        return min(ts) if ts else 0.0

    def state_series(self) -> dict[str, np.ndarray]:
        s = self.states
        return {"t": np.array([v.t for v in s]), "x": np.array([v.x for v in s]), "y": np.array([v.y for v in s]),
                "z": np.array([v.z for v in s]), "scale": np.array([v.scale for v in s]),
                "scale_confidence": np.array([v.scale_confidence for v in s])}

    def truth_series(self) -> dict[str, np.ndarray]:
        g = self.truth
        xyz = np.array([v.position_m[:3] for v in g], float).reshape(-1, 3)
        return {"t": np.array([v.t for v in g]), "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}

    def hold_points(self, source: str) -> list[np.ndarray]:
        """Per HOLD interval: the controller's hold point ("estimate"), or the true
        position when HOLD engaged ("truth", interpolated in the truth series)."""
        if source != "truth":
            return [np.asarray(h.target[:3], float) for h in self.holds]
        g = self.truth_series()
        if not len(g["t"]):
            return [np.full(3, np.nan) for _ in self.holds]
        return [np.array([np.interp(h.t0, g["t"], g[k]) for k in "xyz"]) for h in self.holds]

    def hold_target(self, t: np.ndarray, source: str = "estimate") -> np.ndarray:
        """(N, 3) hold point in force at each time, NaN outside HOLD."""
        out = np.full((len(t), 3), np.nan)
        for h, p in zip(self.holds, self.hold_points(source)):
            out[(t >= h.t0) & (t <= h.t1)] = p
        return out

    def deviation(self, source: str) -> dict[str, np.ndarray]:
        """Distance from the hold point during HOLD ("truth" or "estimate"): t, dx dy dz,
        horizontal, 3D (NaN outside HOLD)."""
        s = self.truth_series() if source == "truth" else self.state_series()
        p = np.stack([s["x"], s["y"], s["z"]], axis=1).reshape(-1, 3)
        d = p - self.hold_target(s["t"], source)
        return {"t": s["t"], "d": d, "xy_m": np.hypot(d[:, 0], d[:, 1]), "xyz_m": np.linalg.norm(d, axis=1)}

    def quality_series(self) -> dict[str, np.ndarray]:
        p = self.poses
        return {"t": np.array([v.t for v in p]), "level": np.array([QUALITY_LEVELS.get(v.quality, 0) for v in p]),
                "n_found": np.array([v.n_found for v in p]), "n_searched": np.array([v.n_searched for v in p]),
                "map_points": np.array([v.map_points for v in p]), "keyframes": np.array([v.keyframes for v in p])}

    def latency_series(self) -> dict[str, np.ndarray]:
        """Per command made from vision: frame arrival -> command, and state -> command (ms)."""
        c = [v for v in self.commands if v.frame_t_arrival > 0]
        return {"t": np.array([v.t for v in c]),
                "frame_to_command_ms": np.array([(v.t - v.frame_t_arrival) * 1e3 for v in c]),
                "state_to_command_ms": np.array([(v.t - v.state_t) * 1e3 for v in c])}

    def failsafe_intervals(self) -> dict[str, list[tuple[float, float]]]:
        """name -> [(on, off)], an interval still open at the end closed at the last time."""
        t_end = max([self.t0] + [s[-1].t for s in (self.states, self.truth, self.commands, self.events) if s])
        open_at: dict[str, float] = {}
        out: dict[str, list[tuple[float, float]]] = {}
        for ev in self.events:
            if ev.kind != "failsafe":
                continue
            if ev.active:
                open_at.setdefault(ev.name, ev.t)
            elif ev.name in open_at:
                out.setdefault(ev.name, []).append((open_at.pop(ev.name), ev.t))
        for name, t in open_at.items():
            out.setdefault(name, []).append((t, t_end))
        return out


def _hold_intervals(commands: list[m.Command]) -> list[HoldInterval]:
    out: list[HoldInterval] = []
    start: float | None = None
    target: tuple | None = None
    last_t = 0.0
    for c in commands:
        tg = tuple(float(v) for v in c.target[:4]) if c.mode == "HOLD" and len(c.target) >= 3 else None
        if tg is not None and len(tg) == 3:
            tg = (*tg, 0.0)
        if tg != target:
            if target is not None and start is not None:
                out.append(HoldInterval(start, c.t, target))
            start, target = (c.t, tg) if tg is not None else (None, None)
        last_t = c.t
    if target is not None and start is not None:
        out.append(HoldInterval(start, last_t, target))
    return [h for h in out if all(math.isfinite(v) for v in h.target)]


def load_flight(path: str | Path, video: bool = True) -> Flight:
    """Everything the report and the export need, in one pass over the file."""
    f = Flight(str(path))
    topics = ["state", "truth", "command", "visual_pose", "event", "map_view"] + (["link_bytes"] if video else [])
    for msg in read_messages(path, topics=topics):
        if type(msg) is m.State:
            f.states.append(msg)
        elif isinstance(msg, m.Truth):
            f.truth.append(msg)
        elif isinstance(msg, m.Command):
            f.commands.append(msg)
        elif isinstance(msg, m.VisualPose):
            f.poses.append(msg)
        elif isinstance(msg, m.Event):
            f.events.append(msg)
        elif isinstance(msg, m.MapView):
            f.map_views.append(msg)
        elif isinstance(msg, m.LinkBytes) and msg.channel == "video":
            f.video.append(msg)
    if not (f.states or f.truth):
        raise RecordingError(f"{path}: no EKF states and no ground truth recorded: nothing to look at")
    for series in (f.states, f.truth, f.commands, f.poses, f.events):
        series.sort(key=lambda v: v.t)       # file order is arrival order
    f.holds = _hold_intervals(f.commands)
    return f

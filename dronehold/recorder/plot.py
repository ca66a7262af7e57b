"""Flight pictures with matplotlib (Agg backend: no display needed):
`dronehold log plot FILE --out report.png` draws a recording's report —
(1) the top-down path, truth beside estimate, with the hold points;
(2) the deviation from the hold point over time, HOLD intervals shaded;
(3) the EKF's scale and its confidence; (4) tracking quality and failsafes
over time — and `dronehold bench hold --plot` draws its variants with the same
panel functions (`top_down_panel`, `deviation_panel`).

Times are seconds from the start of the recording.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dronehold.errors import DroneholdError
from dronehold.recorder.flight import Flight

REPORT_SIZE_IN = (12.0, 9.0)
DPI = 100
HOLD_SHADE = {"color": "tab:green", "alpha": 0.12, "lw": 0}
TRUTH_STYLE = {"color": "black", "lw": 1.2}
ESTIMATE_STYLE = {"color": "tab:blue", "lw": 1.0, "alpha": 0.85}
QUALITY_NAMES = ("lost", "bad", "good")


@dataclass(frozen=True)
class Line:
    """One curve of a panel."""
    label: str
    x: np.ndarray
    y: np.ndarray
    style: dict


def figure(size_in: tuple[float, float], rows: int, cols: int):
    import matplotlib
    matplotlib.use("Agg", force=True)        # files only: never a window, works over SSH and in CI
    from matplotlib.figure import Figure
    fig = Figure(figsize=size_in, dpi=DPI, layout="constrained")
    return fig, fig.subplots(rows, cols, squeeze=False)


def save(fig, path: str | Path) -> None:
    try:
        fig.savefig(str(path), dpi=DPI)
    except OSError as exc:
        raise DroneholdError(f"{path}: cannot write the picture: {exc.strerror}") from None


def top_down_panel(ax, lines: list[Line], marks: list[tuple[float, float, str]] = (), title: str = "") -> None:
    """x right, y up, equal metres on both axes."""
    for ln in lines:
        if len(ln.x):
            ax.plot(ln.x, ln.y, label=ln.label, **ln.style)
    for i, (x, y, label) in enumerate(marks):
        ax.plot([x], [y], marker="s" if label == "start" else "X", ms=8, ls="none",
                color={"start": "grey", "true hold point": "black"}.get(label, "tab:green"),
                label=label if label not in [m[2] for m in marks[:i]] else None)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or "top-down path")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")


def deviation_panel(ax, lines: list[Line], hold_spans: list[tuple[float, float]], title: str = "",
                    vlines: list[tuple[float, str]] = (), band_m: float | None = None) -> None:
    for t0, t1 in hold_spans:
        ax.axvspan(t0, t1, **HOLD_SHADE)
    for ln in lines:
        if len(ln.x):
            ax.plot(ln.x, ln.y, label=ln.label, **ln.style)
    for t, label in vlines:
        ax.axvline(t, color="tab:red", lw=0.8, ls="--")
        ax.annotate(label, (t, 1.0), xycoords=("data", "axes fraction"), fontsize="small", color="tab:red",
                    ha="left", va="top")
    if band_m is not None:
        ax.axhline(band_m, color="grey", lw=0.8, ls=":")
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("distance from the hold point (m)")
    ax.set_title(title or "deviation from the hold point (HOLD shaded)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize="small")


def _scale_panel(ax, f: Flight, t0: float) -> None:
    s = f.state_series()
    ax.plot(s["t"] - t0, s["scale"], color="tab:purple", lw=1.0, label="scale")
    ax.set_xlabel("time (s)")
    ax.set_ylabel("scale (m per map unit)", color="tab:purple")
    ax.grid(True, alpha=0.3)
    conf = ax.twinx()
    conf.plot(s["t"] - t0, s["scale_confidence"], color="tab:orange", lw=1.0, label="confidence")
    conf.set_ylim(0.0, 1.05)
    conf.set_ylabel("confidence", color="tab:orange")
    ax.set_title("EKF scale and its confidence")


def _quality_panel(ax, f: Flight, t0: float) -> None:
    q = f.quality_series()
    ax.step(q["t"] - t0, q["level"], where="post", color="tab:blue", lw=1.0, label="tracking quality")
    ax.set_yticks([0, 1, 2], QUALITY_NAMES)
    ax.set_ylim(-0.5, 2.5 + 0.6 * len(f.failsafe_intervals()))
    for i, (name, spans) in enumerate(sorted(f.failsafe_intervals().items())):
        y = 2.8 + 0.6 * i
        ax.broken_barh([(a - t0, max(b - a, 0.05)) for a, b in spans], (y - 0.2, 0.4), color="tab:red", alpha=0.7)
        ax.annotate(name, (0.0, y), xycoords=("axes fraction", "data"), fontsize="small", va="center",
                    xytext=(3, 0), textcoords="offset points")
    ax.set_xlabel("time (s)")
    ax.set_title("tracking quality and failsafes (red bars)")
    ax.grid(True, alpha=0.3)


def flight_report(f: Flight, out: str | Path) -> list[str]:
    """The four-panel report; returns the panel titles drawn."""
    fig, axes = figure(REPORT_SIZE_IN, 2, 2)
    t0 = f.t0
    truth, est = f.truth_series(), f.state_series()
    marks = [(p[0], p[1], "hold point") for p in f.hold_points("estimate")]
    marks += [(p[0], p[1], "true hold point") for p in f.hold_points("truth") if np.isfinite(p).all()]
    start = truth if len(truth["t"]) else est
    if len(start["t"]):
        marks.insert(0, (float(start["x"][0]), float(start["y"][0]), "start"))
    top_down_panel(axes[0, 0], [Line("truth", truth["x"], truth["y"], TRUTH_STYLE),
                                Line("estimate", est["x"], est["y"], ESTIMATE_STYLE)], marks)
    lines = []
    for source, style in (("truth", TRUTH_STYLE), ("estimate", ESTIMATE_STYLE)):
        d = f.deviation(source)
        if len(d["t"]):
            lines.append(Line(f"{source} (horizontal)", d["t"] - t0, d["xy_m"], style))
    deviation_panel(axes[0, 1], lines, [(h.t0 - t0, h.t1 - t0) for h in f.holds])
    _scale_panel(axes[1, 0], f, t0)
    _quality_panel(axes[1, 1], f, t0)
    fig.suptitle(f"dronehold flight {Path(f.path).name}")
    save(fig, out)
    return [ax.get_title() for ax in axes.ravel()]

"""The link's latency meter: packet arrival -> command, measured where both ends
are seen.

`LinkCore` owns one (`LinkCore.latency`) and feeds it from both runtimes with
the time it is given (host monotonic in the process runtime, simulated time in
lockstep); `dronehold.runtime.process.LinkRunner` publishes `summary()` in the
link's heartbeat as `info["latency_ms"]`, which the API stage forwards to the
TUI, `dronehold status` and the telemetry.

Two end points per command:
- `command(cmd, t)`: the Command reached the link (handed over by the bus);
- `sent(cmd, t)`: the first AT datagram carrying its PCMD left for the drone
  (the link sends every `link.send_period_s`, or at once for a command made
  on a fresh visual pose). A command replaced by a newer one before any send
  never reaches the drone and has no "sent" figure (counted as superseded).

Two start points:
- frame: `Command.frame_t_arrival`, the arrival at the link of the frame whose
  visual pose the controller had seen. Only the FIRST command carrying a given
  frame counts: the commands made on the same pose 20, 40 ms later are not the
  frame's latency, they are just the next commands (counting them, as an
  earlier version did, reported half a frame interval too much);
- navdata: the arrival of the newest navdata captured at or before the
  command's `state_t` (the filter time its state was computed at), for every
  command.

And the link's own hop, `command_to_at`: hand-off -> first AT datagram, per
command sent. `take_new()` gives every sample since its previous call (the
link's heartbeat carries them as `info["latency_samples_ms"]`, so `dronehold
bench latency` computes percentiles over exactly the window it measures).
"""

from __future__ import annotations

import bisect
from collections import deque

from dronehold.messages import Command, Navdata

SAMPLES = 600          # newest samples kept per figure (~20 s of frames at 30 fps)
NAVDATA_KEPT = 400     # navdata arrivals kept for the state_t lookup (2 s at 200 Hz)
SUMMARY_KEYS = ("frame_to_command", "navdata_to_command", "frame_to_at", "navdata_to_at")
KEYS = (*SUMMARY_KEYS, "command_to_at")


class LatencyMeter:
    def __init__(self) -> None:
        self.samples_ms: dict[str, deque[float]] = {k: deque(maxlen=SAMPLES) for k in KEYS}
        self._nav_t: deque[float] = deque(maxlen=NAVDATA_KEPT)         # capture times, ascending
        self._nav_arrival: deque[float] = deque(maxlen=NAVDATA_KEPT)
        self._frame_handed: float = 0.0     # newest frame arrival already counted at hand-off
        self._frame_sent: float = 0.0       # ... and on the wire
        self.superseded = 0                 # commands replaced before any AT datagram carried them
        self._handed: tuple[Command, float] | None = None    # the newest command handed over, and when
        self._new: dict[str, list[float]] = {k: [] for k in KEYS}   # samples since take_new()

    def navdata(self, msg: Navdata) -> None:
        if self._nav_t and msg.t < self._nav_t[-1]:
            return
        self._nav_t.append(msg.t)
        self._nav_arrival.append(msg.t_arrival or msg.t)

    def _navdata_arrival(self, cmd: Command) -> float | None:
        if cmd.state_t <= 0 or not self._nav_t:
            return None
        i = bisect.bisect_right(self._nav_t, min(cmd.state_t, cmd.t or cmd.state_t)) - 1
        return self._nav_arrival[i] if i >= 0 else None

    def _add(self, key: str, ms: float) -> None:
        self.samples_ms[key].append(ms)
        new = self._new[key]
        new.append(ms)
        if len(new) > SAMPLES:                 # nobody takes them: keep the newest only
            del new[:-SAMPLES]

    def _record(self, cmd: Command, t: float, frame_key: str, nav_key: str, frame_seen: float) -> float:
        """Add one command's figures; returns the newest frame arrival counted."""
        nav = self._navdata_arrival(cmd)
        if nav is not None and t >= nav:
            self._add(nav_key, 1000.0 * (t - nav))
        f = cmd.frame_t_arrival
        if f > frame_seen and t >= f:
            self._add(frame_key, 1000.0 * (t - f))
            return f
        return frame_seen

    def command(self, cmd: Command, t_sent: float) -> None:
        """The command was handed to the link at t_sent (the name is the older API's)."""
        self._handed = (cmd, t_sent)
        self._frame_handed = self._record(cmd, t_sent, "frame_to_command", "navdata_to_command", self._frame_handed)

    def sent(self, cmd: Command, t_sent: float) -> None:
        """The first AT datagram with this command's PCMD left at t_sent."""
        if self._handed is not None and self._handed[0] is cmd and t_sent >= self._handed[1]:
            self._add("command_to_at", 1000.0 * (t_sent - self._handed[1]))
        self._frame_sent = self._record(cmd, t_sent, "frame_to_at", "navdata_to_at", self._frame_sent)

    def take_new(self) -> dict[str, list[float]]:
        """Every sample (ms) recorded since the previous call, per figure."""
        out = {k: v for k, v in self._new.items() if v}
        self._new = {k: [] for k in KEYS}
        return out

    def summary(self) -> dict[str, float]:
        """p50 / p99 in ms of each figure that has samples (ms values only: the TUI
        shows every key of it as a latency)."""
        import numpy as np
        out: dict[str, float] = {}
        for key in SUMMARY_KEYS:
            values = self.samples_ms[key]
            if values:
                a = np.asarray(values, dtype=float)
                out[f"{key}_p50"] = float(np.percentile(a, 50))
                out[f"{key}_p99"] = float(np.percentile(a, 99))
        return out

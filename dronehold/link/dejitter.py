"""Host-time estimates for drone timestamps: removes the per-packet transport
jitter from arrival times, using the drone's own clock.

`LinkCore` keeps one `DroneClock` for the video (PaVE timestamps, ms, u32)
and one for full-mode navdata (the time option, 11 bits of seconds + 21 bits
of microseconds). For sample i with drone time `d_i` and host arrival `a_i`,
`o_i = a_i - d_i` is the clock offset plus that sample's transport delay. The
offset only drifts slowly; the delay varies sample to sample (encoder, Wi-Fi,
TCP, scheduling). `DroneClock.arrival(d_i, a_i)` returns `d_i + median(o)`,
the median taken over the samples of the last `window_s` of drone time: the
drone's own sample spacing is kept exactly, one late sample barely moves
the median, and on average the result equals the arrival time. The caller
subtracts its nominal delay (`delays.video_s`, `delays.navdata_s`).

A drone time that goes backwards or jumps more than the window (drone
restart, reconnect) restarts the window; the counter's wrap-around is
unwrapped.
"""

from __future__ import annotations

import bisect
from collections import deque


class DroneClock:
    def __init__(self, window_s: float = 2.0, wrap_s: float = 2.0 ** 32 / 1000.0) -> None:
        self.window_s = window_s        # drone-time span of the offsets kept
        self.wrap_s = wrap_s            # period of the drone's counter
        self.restarts = 0               # windows restarted (jumps, first sample)
        self.reset()

    def reset(self) -> None:
        self._samples: deque[tuple[float, float]] = deque()   # (unwrapped drone time, offset)
        self._sorted: list[float] = []
        self._last_raw: float | None = None
        self._unwrapped = 0.0

    def arrival(self, drone_t_s: float, t_arrival: float) -> float:
        """De-jittered host arrival time of the sample stamped `drone_t_s`."""
        if self._last_raw is None:
            restart = True
        else:
            step = (drone_t_s - self._last_raw) % self.wrap_s
            restart = step > self.window_s      # going backwards shows up as a step of almost wrap_s
            if not restart:
                self._unwrapped += step
        if restart:
            self.restarts += 1
            self._samples.clear()
            self._sorted.clear()
            self._unwrapped = drone_t_s
        self._last_raw = drone_t_s
        offset = t_arrival - self._unwrapped
        self._samples.append((self._unwrapped, offset))
        bisect.insort(self._sorted, offset)
        while self._samples[0][0] < self._unwrapped - self.window_s:
            _, old = self._samples.popleft()
            del self._sorted[bisect.bisect_left(self._sorted, old)]
        s, n = self._sorted, len(self._sorted)
        median = s[n // 2] if n % 2 else 0.5 * (s[n // 2 - 1] + s[n // 2])
        return self._unwrapped + median

"""The EKF's recent States by time, and the one lookup on them.

The tracker asks for the States around each frame's capture time (a prior pose,
30 times a second); the mapper for the State nearest an init keyframe (the map's
world anchor, the EKF's init baseline). Both keep the States in arrival order,
which is time order: the EKF publishes them as its clock advances. A State older
than the newest supersedes the newer ones (the EKF or a replay restarted, or a
bridged prediction was overtaken by fused navdata), so those are dropped and the
history stays sorted, which the lookup's bisection needs.
"""

from __future__ import annotations

import bisect
from collections import deque
from typing import Iterable

from dronehold.messages import State


def _time(s: State) -> float:
    return s.t


class StateHistory:
    def __init__(self, keep_s: float, states: Iterable[State] = ()) -> None:
        self.keep_s = keep_s                  # States older than the newest by more than this are dropped
        self._states: deque[State] = deque()  # time-ordered
        for s in states:
            self.add(s)

    def __len__(self) -> int:
        return len(self._states)

    def __iter__(self):
        return iter(self._states)

    def clear(self) -> None:
        self._states.clear()

    def add(self, state: State) -> None:
        states = self._states
        while states and states[-1].t > state.t:
            states.pop()
        states.append(state)
        while states[0].t < state.t - self.keep_s:
            states.popleft()

    def around(self, t: float) -> tuple[State, State] | None:
        """The States either side of t, (a, b) with a.t < t <= b.t; before the first or
        after the last, that one State twice. None when empty."""
        states = self._states
        if not states:
            return None
        after = bisect.bisect_left(states, t, key=_time)     # first State at or after t
        if after == len(states):
            return states[-1], states[-1]
        if after == 0:
            return states[0], states[0]
        return states[after - 1], states[after]

    def nearest(self, t: float, within_s: float) -> State | None:
        """The State nearest t (the earlier of two as near), or None when none is within within_s."""
        pair = self.around(t)
        if pair is None:
            return None
        near = min(pair, key=lambda s: abs(s.t - t))
        return near if abs(near.t - t) <= within_s else None

    def between(self, t0: float, t1: float) -> list[State]:
        """The States with t0 <= t <= t1."""
        states = self._states
        lo = bisect.bisect_left(states, t0, key=_time)
        hi = bisect.bisect_right(states, t1, key=_time)
        return [states[i] for i in range(lo, hi)]

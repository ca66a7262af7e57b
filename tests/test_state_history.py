import math

from dronehold.messages import State
from dronehold.state_history import StateHistory


def _states(*ts):
    return [State(t=t, x=t) for t in ts]


def test_keeps_keep_s_and_time_order():
    h = StateHistory(1.0, _states(0.0, 0.5, 1.0, 1.5, 2.0))
    assert [s.t for s in h] == [1.0, 1.5, 2.0]
    # an older State supersedes the newer ones (a restart, or a bridged prediction overtaken)
    h.add(State(t=1.2))
    assert [s.t for s in h] == [1.0, 1.2]
    h.add(State(t=-5.0))
    assert [s.t for s in h] == [-5.0]


def test_around_brackets_and_clamps_to_the_ends():
    h = StateHistory(math.inf, _states(1.0, 2.0, 3.0))
    assert StateHistory(1.0).around(1.0) is None
    assert [s.t for s in h.around(2.5)] == [2.0, 3.0]
    assert [s.t for s in h.around(2.0)] == [1.0, 2.0]      # a.t < t <= b.t
    assert [s.t for s in h.around(0.2)] == [1.0, 1.0]
    assert [s.t for s in h.around(9.0)] == [3.0, 3.0]


def test_nearest_within_and_ties_to_the_earlier():
    h = StateHistory(math.inf, _states(1.0, 2.0, 3.0))
    assert h.nearest(2.4, 0.5).t == 2.0
    assert h.nearest(2.6, 0.5).t == 3.0
    assert h.nearest(2.5, 0.5).t == 2.0
    assert h.nearest(3.6, 0.5) is None and h.nearest(0.4, 0.5) is None
    assert StateHistory(1.0).nearest(0.0, 1.0) is None


def test_between_is_inclusive():
    h = StateHistory(math.inf, _states(1.0, 1.5, 2.0, 2.5))
    assert [s.t for s in h.between(1.5, 2.0)] == [1.5, 2.0]
    assert h.between(3.0, 4.0) == []
    h.clear()
    assert len(h) == 0 and not h

"""DroneClock: de-jittered arrival times from drone timestamps."""

import random

import numpy as np

from dronehold.link.dejitter import DroneClock


def test_removes_jitter_keeps_spacing_and_mean():
    rnd = random.Random(1)
    clock = DroneClock(window_s=2.0)
    est, truth = [], []
    for i in range(600):
        d = 1000.0 + i * 0.005                        # drone time, 200 Hz
        a = d + 7.0 + rnd.uniform(0.02, 0.04)         # offset 7 s, delay 20-40 ms
        est.append(clock.arrival(d, a))
        truth.append(d + 7.03)
    err = np.array(est[400:]) - np.array(truth[400:])
    assert abs(err.mean()) < 0.003 and err.std() < 0.002          # raw jitter std is 5.8 ms
    assert np.all(np.diff(est[400:]) > 0)


def test_wraps_and_restarts():
    clock = DroneClock(window_s=2.0, wrap_s=2048.0)
    a = 50.0
    for i in range(100):                              # crosses the 11-bit seconds wrap
        d = (2047.0 + i * 0.02) % 2048.0
        a += 0.02
        got = clock.arrival(d, a)
        assert abs(got - a) < 1e-9                    # no jitter: the estimate is the arrival
    assert clock.restarts == 1
    clock.arrival(10.0, a + 0.02)                     # drone restarted: time went backwards
    assert clock.restarts == 2
    clock.arrival(500.0, a + 0.04)                    # jumped beyond the window
    assert clock.restarts == 3

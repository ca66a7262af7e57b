"""tools/long_hold.py's measuring parts, without a flight: CPU from /proc for a
process tree, and the hold watch's drift and latency bookkeeping."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import pytest

from dronehold.bench.proccpu import descendants

from dronehold.messages import Telemetry

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)

TOOL = Path(__file__).resolve().parents[1] / "tools" / "long_hold.py"


@pytest.fixture(scope="module")
def long_hold():
    spec = importlib.util.spec_from_file_location("long_hold_tool", TOOL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_cpu_of_a_process_tree_counts_a_busy_child(long_hold):
    # a child that burns ~0.3 s of CPU, then sleeps so it is still there to be measured
    child = subprocess.Popen([sys.executable, "-c",
                              "import time\nt=time.process_time()\nwhile time.process_time()-t<0.3: pass\n"
                              "print('done', flush=True)\ntime.sleep(30)"], stdout=subprocess.PIPE, text=True)
    try:
        sampler = long_hold.CpuSampler(os.getpid(), child.pid)    # our own tree: the child is in it
        sampler.start()
        assert child.stdout.readline().strip() == "done"
        sampler.stop()
        used = sampler.per_process()
        assert child.pid in descendants(os.getpid())
        assert 0.25 <= used[child.pid] <= 2.0, used
        assert used[-1] == pytest.approx(used[child.pid])        # the "sim" slot is the same process here
        assert long_hold.proc_cpu_s(10 ** 9) is None              # a pid that is gone
    finally:
        child.kill()
        child.wait(5)


class FakeTruth:
    def __init__(self, points):
        self.points = list(points)

    def poll(self):
        return self.points.pop(0) if self.points else None


class FakeClient:
    def __init__(self):
        self.calls = 0

    def call(self, action, timeout_s=1.0, **args):
        self.calls += 1
        return {"latency_ms": {"frame_to_at_p50": 10.0 + self.calls, "frame_to_at_p99": 30.0},
                "stages": {"link": {"info": {"video_frames": 300 * self.calls}}}}


def test_hold_watch_keeps_drift_per_minute_and_latency_samples(long_hold, monkeypatch):
    clock = {"t": 1000.0}
    monkeypatch.setattr(long_hold.time, "monotonic", lambda: clock["t"])
    pts = [{"x": 0.0, "y": 0.0, "z": 1.0}, {"x": 0.03, "y": 0.04, "z": 1.0}, {"x": 0.3, "y": 0.4, "z": 1.2},
           {"x": 0.06, "y": 0.08, "z": 1.0}]
    watch = long_hold.HoldWatch(FakeClient(), FakeTruth(pts))
    for t, mode in ((0.0, "HOLD"), (30.0, "HOLD"), (70.0, "HOLD"), (130.0, "MANUAL")):
        clock["t"] = 1000.0 + t
        watch(Telemetry(mode=mode, quality="good"))
    assert watch.minute_max == pytest.approx([0.05, 0.5, 0.1])
    assert watch.z_change_max == pytest.approx(0.2)
    assert watch.modes == {"HOLD": 3, "MANUAL": 1}
    # status at the start, then once a minute: 3 latency samples; frame rate from the counter
    assert [s["frame_to_at_p50"] for s in watch.latency_by_minute] == [11.0, 12.0, 13.0]
    assert watch.frames_by_minute == pytest.approx([300 / 70.0, 300 / 60.0])

"""End to end in the process runtime: `DemoStack` (dronehold sim + dronehold
daemon, as `dronehold demo` starts them) records the simulator's ground truth,
and `dronehold log export --truth` writes it as TUM next to the EKF's
trajectory on the same clock: the true lift-off and the estimated one are
within a second of each other (a simulator-clock stamp would be thousands of
seconds off the host monotonic States)."""

from __future__ import annotations

import time

import pytest

from dronehold import config
from dronehold.client import Client
from dronehold.recorder.logtool import main as log_main
from dronehold.recorder.logtool import summarise
from dronehold.recorder.mcapfile import read_messages
from dronehold.app.demo import FLYING, DemoStack, wait_for

pytestmark = [pytest.mark.slow, pytest.mark.realtime]


def _tum(path) -> list[list[float]]:
    return [[float(v) for v in line.split()] for line in path.read_text().splitlines()]


def _first_above(rows: list[list[float]], rise_m: float) -> float | None:
    """The first time z (column 3) is rise_m above its first value."""
    z0 = rows[0][3]
    return next((r[0] for r in rows if r[3] > z0 + rise_m), None)


def test_demo_recording_has_truth_and_exports_tum(tmp_path_factory, capsys):
    base = tmp_path_factory.mktemp("truthdemo")
    rec_dir = base / "rec"
    stack = DemoStack(config.Settings(), seed=2, ephemeral_ports=True, runtime_dir=str(base / "rt"),
                      extra_sets=[f'recorder.directory="{rec_dir}"'],
                      sim_args=["--fps", "15"],           # half the rendering on a busy 2-core box
                      stages=["link", "ekf", "controller", "api", "recorder"])   # no map needed here
    assert f'recorder.truth_endpoint="{stack.truth_endpoint}"' in " ".join(stack.daemon_cmd)
    client = None
    try:
        stack.start()
        client = Client(settings=stack.settings, name="truth-demo-test")
        stack.wait_ready(client, 90.0)
        client.call("takeoff", timeout_s=2.0)
        assert wait_for(client, lambda t: t.flight_state in FLYING, 30.0) is not None, "no take-off"
        time.sleep(4.0)
        client.call("land", timeout_s=2.0)
        assert wait_for(client, lambda t: t.flight_state == "landed", 30.0) is not None, "no landing"
    finally:
        if client is not None:
            client.close()
        stack.stop()                      # the daemon closes the recording
    files = sorted(rec_dir.glob("*.mcap"))
    assert len(files) == 1, files
    info = summarise(files[0])
    assert info["complete"] and info["has_truth"], info
    assert info["messages"]["truth"] > 50 and info["messages"]["state"] > 50
    recorded = list(read_messages(files[0], topics=["truth"]))
    seqs = [tr.seq for tr in recorded]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))          # the recorder lost none after it joined
    offsets = [tr.t - tr.sim_t for tr in recorded]
    assert max(offsets) - min(offsets) < 1e-6                          # host clock = sim clock + the sim's start

    est, gt = base / "est.txt", base / "gt.txt"
    capsys.readouterr()
    assert log_main(["export", str(files[0]), "--tum", str(est), "--truth", str(gt)]) == 0
    assert "truth:" in capsys.readouterr().out
    states, truth = _tum(est), _tum(gt)
    assert all(len(r) == 8 for r in truth) and len(truth) == info["messages"]["truth"]
    assert all(b[0] > a[0] for a, b in zip(truth, truth[1:]))        # time-ordered, one clock
    overlap_s = min(states[-1][0], truth[-1][0]) - max(states[0][0], truth[0][0])
    assert overlap_s > 4.0, (states[0][0], states[-1][0], truth[0][0], truth[-1][0])
    t_up_true, t_up_est = _first_above(truth, 0.3), _first_above(states, 0.3)
    assert t_up_true is not None and t_up_est is not None
    assert abs(t_up_true - t_up_est) < 1.0, (t_up_true, t_up_est)

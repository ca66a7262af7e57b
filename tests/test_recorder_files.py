import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from dronehold import config, messages as m
from dronehold.recorder import logtool
from dronehold.recorder.mcapfile import RecordingError, RecordingWriter, read_messages, read_metadata, rotate
from dronehold.recorder.stage import RecorderStage

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)


def _state(t):
    return m.State(t=t, x=0.1 * t, y=0.0, z=1.0, yaw_deg=10.0)


def test_round_trip_and_metadata(tmp_path):
    s = config.Settings()
    w = RecordingWriter(tmp_path / "a.mcap", s)
    sent = [m.LinkBytes(t=1.0 + i / 200, seq=i, channel="navdata", data=bytes([i % 256]) * 50) for i in range(300)]
    sent += [_state(2.0), m.OperatorRequest(t=2.1, request_id="r1", action="hold", args={"on": True})]
    for msg in sent:
        w.write(msg)
    w.close()
    assert list(read_messages(tmp_path / "a.mcap")) == sent
    meta = read_metadata(tmp_path / "a.mcap")
    assert meta["dronehold"]["schema_version"] == str(m.SCHEMA_VERSION)
    assert "[control]" in meta["config"]["toml"] and "fx = 569.883" in meta["camera"]["toml"]


def test_not_a_recording(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello world")
    with pytest.raises(RecordingError, match="not an MCAP"):
        list(read_messages(p))
    with pytest.raises(RecordingError, match="not found"):
        list(read_messages(tmp_path / "nope.mcap"))


def test_disk_full_is_reported_not_raised():
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full on this machine")
    stage = RecorderStage(config.Settings(), path="/dev/full")
    out = stage.handle(_state(1.0))
    assert any(isinstance(e, m.Event) and e.name == "recorder_failed" for e in out)
    assert stage.writer is None and "cannot write" in stage.error
    assert stage.handle(_state(1.1)) == [] and stage.tick(2.0) == []


def test_write_error_mid_flight(tmp_path, monkeypatch):
    stage = RecorderStage(config.Settings(), path=tmp_path / "r.mcap")
    stage.handle(_state(1.0))

    def broken(_msg):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(stage.writer, "write", broken)
    out = stage.handle(_state(1.1))
    assert [e.name for e in out] == ["recorder_failed"] and "No space left" in out[0].text
    assert stage.handle(_state(1.2)) == []


def test_rotation_keeps_newest(tmp_path):
    for i in range(5):
        p = tmp_path / f"f{i}.mcap"
        p.write_bytes(b"x" * 1000)
        os.utime(p, (1000 + i, 1000 + i))
    removed = rotate(tmp_path, keep=2, max_total_mb=100)
    assert sorted(r.name for r in removed) == ["f0.mcap", "f1.mcap", "f2.mcap"]


CHILD = textwrap.dedent("""
    import sys, time
    from dronehold import config, messages as m
    from dronehold.recorder.stage import RecorderStage
    stage = RecorderStage(config.Settings(), path=sys.argv[1])
    t0 = time.monotonic(); i = 0; last_tick = t0
    print("ready", flush=True)
    while True:
        now = time.monotonic()
        stage.handle(m.LinkBytes(t=now, seq=i, channel="navdata", data=b"n" * 500)); i += 1
        if now - last_tick >= 0.5:
            stage.tick(now); last_tick = now
        time.sleep(0.005)
""")


def test_kill_minus_9_leaves_a_readable_file(tmp_path):
    path = tmp_path / "crash.mcap"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(2.5)
        t_kill = time.monotonic()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=5)
    finally:
        proc.kill()
    msgs = list(read_messages(path))
    assert len(msgs) > 100
    # everything up to ~1 s before the kill survives (flushes every 0.5 s)
    assert t_kill - msgs[-1].t < 1.0
    assert [x.seq for x in msgs] == list(range(len(msgs)))
    assert logtool.summarise(path)["complete"] is False


def test_log_info_and_export(tmp_path, capsys):
    s = config.Settings()
    w = RecordingWriter(tmp_path / "a.mcap", s)
    for i in range(50):
        t = 1.0 + i * 0.1
        w.write(_state(t))
        w.write(m.PredictedState(t=t + 0.1, x=9.0))  # must not leak into the exported trajectory
        w.write(m.Truth(t=t, position_m=[0.1 * t, 0.0, 1.0], velocity_m_s=[0.1, 0, 0], yaw=0.1745))
        w.write(m.LinkBytes(t=t, channel="video", data=b"PaVE"))
    w.close()
    info = logtool.summarise(tmp_path / "a.mcap")
    assert info["complete"] and info["has_truth"] and info["messages"]["state"] == 50
    assert info["link_channels"] == {"video": 50}
    from dronehold.cli import main
    assert main(["log", "export", str(tmp_path / "a.mcap"), "--tum", str(tmp_path / "est.txt"),
                 "--truth", str(tmp_path / "gt.txt"), "--csv", str(tmp_path / "s.csv")]) == 0
    est = (tmp_path / "est.txt").read_text().splitlines()
    gt = (tmp_path / "gt.txt").read_text().splitlines()
    assert len(est) == 50 and len(gt) == 50
    e0, g0 = [float(v) for v in est[0].split()], [float(v) for v in gt[0].split()]
    assert e0[:4] == pytest.approx([1.0, 0.1, 0.0, 1.0])
    assert e0[4:] == pytest.approx(g0[4:], abs=1e-4)  # 10 deg yaw both ways
    assert (tmp_path / "s.csv").read_text().startswith("t,seq,x,y,z")

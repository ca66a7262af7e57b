"""Replay: recordings fed back through the link replacement."""

import subprocess
import sys
from pathlib import Path

import numpy as np

from dronehold import config, messages as m
from dronehold.link.core import LinkCore
from dronehold.recorder.replay import ReplaySource, load_recording
from dronehold.runtime.lockstep import Lockstep

TOOL = Path(__file__).resolve().parent.parent / "tools" / "captures_to_recording.py"


def _real_recording(ardrone_data, tmp_path) -> Path:
    out = tmp_path / "real.mcap"
    subprocess.run([sys.executable, str(TOOL), str(ardrone_data / "navdata-full.bin"),
                    str(ardrone_data / "video-pave64.bin"), str(out)], check=True, capture_output=True)
    return out


def test_real_captures_replay_through_the_link(ardrone_data, tmp_path):
    path = _real_recording(ardrone_data, tmp_path)
    rec = load_recording(path)
    assert sum(p.channel == "video" for p in rec.inbound) == 20
    source = ReplaySource(rec, t0=0.0)
    runtime = Lockstep(config.Settings(), source, stages=[])
    seen: list[m.Message] = []
    runtime.subscribe(seen.append)
    runtime.run_until(source.t_end + 0.1)
    assert source.done
    frames = [x for x in seen if isinstance(x, m.Frame)]
    navdata = [x for x in seen if isinstance(x, m.Navdata)]
    # 3 P frames before the IDR are skipped; 17 decode to 640x360
    assert len(frames) == 17 and {(f.width, f.height) for f in frames} == {(640, 360)}
    assert np.frombuffer(frames[0].image, np.uint8).std() > 5
    # one real packet, repeated byte for byte: decoded once, the repeats dropped as duplicates
    assert len(navdata) == 1 and navdata[0].battery_pct == 50 and navdata[0].drone_seq == 300711
    # the pipeline's AT datagrams went to the source, not to a drone
    assert len(source.at_received) > 10


def test_replay_source_shifts_time_and_hands_out_in_order(ardrone_data, tmp_path):
    rec = load_recording(_real_recording(ardrone_data, tmp_path))
    src = ReplaySource(rec, t0=10.0)
    first = src.take_outgoing(10.0)
    assert first and first[0].t_deliver == 10.0
    rest = src.take_outgoing(1e9)
    times = [p.t_deliver for p in first + rest]
    assert times == sorted(times) and src.done and len(times) == len(rec.inbound)


def test_link_core_alone_decodes_every_record(ardrone_data, tmp_path):
    rec = load_recording(_real_recording(ardrone_data, tmp_path))
    core = LinkCore(config.Settings())
    frames = 0
    for p in rec.inbound:
        out = core.on_video(p.data, p.t_deliver) if p.channel == "video" else core.on_navdata(p.data, p.t_deliver)
        frames += sum(isinstance(x, m.Frame) for x in out)
    assert frames == 17


def _commands(result) -> list[tuple]:
    return [(c.t, c.kind, c.roll, c.pitch, c.gaz, c.yaw, c.mode) for c in result["_computed"].get("command", [])]


def _poses(result) -> list[tuple]:
    return [(p.t, p.quality, tuple(p.T_map_from_cam)) for p in result["_computed"].get("visual_pose", [])]


import pytest  # noqa: E402


@pytest.mark.slow
def test_simulated_flight_recorded_and_replayed_twice_is_deterministic(recorded_flight):
    from dronehold.recorder.logtool import summarise
    from dronehold.recorder.replay import replay_lockstep

    path, rec = recorded_flight
    settings = config.Settings()
    info = summarise(path)
    assert info["complete"] and info["link_channels"]["navdata"] > 100 * rec["sim_s"]
    assert info["messages"]["operator_request"] >= 3          # takeoff, init_map, hold
    first = replay_lockstep(path, settings, show_progress=False)
    second = replay_lockstep(path, settings, show_progress=False)
    assert first["computed"]["command"] > 10 * rec["sim_s"]
    assert _commands(first) == _commands(second)
    assert _poses(first) == _poses(second)
    # the replayed pipeline sees the same flight: it initialises a map and tracks
    assert any(q == "good" for _, q, _ in _poses(first))


@pytest.mark.slow
@pytest.mark.realtime
def test_process_runtime_replay_at_real_time_gives_the_same_poses(recorded_flight, tmp_path):
    """The daemon (one process per stage) replays the recording at real time; its
    recorder captures the poses computed now, which match the lockstep replay's
    frame by frame after a similarity alignment (the map is rebuilt, so its gauge may differ)."""
    from dronehold.mapper.align import umeyama_sim3
    from dronehold.recorder.mcapfile import read_messages
    from dronehold.recorder.replay import replay_lockstep

    path, rec = recorded_flight
    settings = config.Settings()
    lock = {p.frame_number: p for p in replay_lockstep(path, settings, show_progress=False)["_computed"]["visual_pose"]
            if p.quality == "good"}
    out_dir = tmp_path / "rec"
    r = subprocess.run([sys.executable, "-m", "dronehold", "daemon", "--replay", str(path), "--slowdown", "1",
                        "--seconds", str(rec["sim_s"] + 12.0),
                        "--set", f'runtime.runtime_dir="{tmp_path / "run"}"',
                        "--set", f'recorder.directory="{out_dir}"'],
                       capture_output=True, text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    files = list(out_dir.glob("*.mcap"))
    assert len(files) == 1, r.stderr[-2000:]
    proc = {p.frame_number: p for p in read_messages(files[0], topics=["visual_pose"]) if p.quality == "good"}
    common = sorted(set(lock) & set(proc))
    assert len(common) > 0.5 * len(lock), (len(common), len(lock), len(proc), r.stderr[-3000:])
    A = np.array([np.array(proc[k].T_map_from_cam).reshape(4, 4)[:3, 3] for k in common])
    B = np.array([np.array(lock[k].T_map_from_cam).reshape(4, 4)[:3, 3] for k in common])
    s, R, t = umeyama_sim3(A, B)
    err = np.linalg.norm((s * A @ R.T + t) - B, axis=1)
    print(f"process vs lockstep replay: {len(common)} common good frames of {len(lock)}, "
          f"position difference median {np.median(err) * 100:.2f} cm, p95 {np.percentile(err, 95) * 100:.2f} cm")
    assert np.median(err) < 0.02

"""LinkCore against the simulated drone's core (dronehold.sim.core.SimDrone) on
simulated time, no sockets: the bytes each side produces are what the other
parses. Handshake, take-off to hovering, full-mode navdata, decoded video and
de-jittered frame capture times."""

import numpy as np
import pytest

from dronehold import config
from dronehold.link.core import LinkCore
from dronehold.messages import Command, Frame, Navdata
from dronehold.protocol import navdata as nd


@pytest.mark.slow
def test_link_core_flies_the_simulated_drone():
    sim_core = pytest.importorskip("dronehold.sim.core")
    s = config.Settings()
    drone = sim_core.SimDrone.from_scene_file(str(config.SCENES_DIR / "room.toml"), s, seed=3)
    core = LinkCore(s)
    drone.receive_navdata_init(0.0)
    msgs, ready_t, k, t = [], None, 0, 0.0
    while t < 5.5:
        # exact delivery times (the next queued packet or the next 30 ms send slot)
        t_send = (k + 1) * s.link.send_period_s
        t_next = drone.next_event_time()
        t = min(t_send, t_next if t_next is not None else t_send, t + 0.005)
        for out in drone.take_outgoing(t):
            if out.channel == "navdata":
                msgs += core.on_navdata(out.data, t)
            elif out.channel == "video":
                msgs += core.on_video(out.data, t)
        if t >= t_send - 1e-12:
            k += 1
            for datagram in core.datagrams_due(t):
                drone.receive_at(datagram, t)
            msgs += core.drain_outputs()
            if core.ready and ready_t is None:
                ready_t = t
                core.on_message(Command(kind="takeoff"), now=t)
    assert ready_t is not None and ready_t < 3.5, core.stats()
    st = core.stats()
    assert st["config_failed"] == [] and st["navdata_malformed"] == 0 and st["navdata_checksum_errors"] == 0
    assert drone.firmware.config["general:navdata_demo"] == "FALSE"
    nav = [m for m in msgs if isinstance(m, Navdata)]
    full = [n for n in nav if not n.demo]
    assert len(full) > 0.8 * 200 * (5.5 - ready_t)        # ~200 Hz once configured
    assert full[-1].options == list(range(28))
    states = {nd.ctrl_state_name(n.ctrl_state) for n in nav}
    assert {"landed", "taking_off", "hovering"} <= states
    assert max(n.altitude_m for n in nav) > 0.5
    frames = [m for m in msgs if isinstance(m, Frame)]
    assert len(frames) > 100 and st["video_decode_errors"] == 0
    assert {(f.width, f.height) for f in frames} == {(640, 360)}
    # the simulator stamps PaVE records with its capture time (same clock here):
    # the de-jittered estimate must beat "arrival - video delay" clearly
    ts = np.array([f.drone_timestamp_ms / 1000.0 for f in frames])[30:]
    est = np.array([f.t for f in frames])[30:]
    naive = np.array([f.t_arrival - s.delays.video_s for f in frames])[30:]
    err, err_naive = est - ts, naive - ts
    print(f"\n[link+sim] ready at {ready_t:.2f} s sim time; capture-time error mean {1000 * err.mean():.1f} ms "
          f"std {1000 * err.std():.1f} ms (arrival - delay: std {1000 * err_naive.std():.1f} ms)")
    assert abs(err.mean()) < 0.015
    assert err.std() < 0.5 * err_naive.std()
    # full-mode navdata: de-jittered with the time option the same way
    nerr = np.array([n.t - n.drone_time_s for n in full])[400:]
    nerr_naive = np.array([n.t_arrival - s.delays.navdata_s - n.drone_time_s for n in full])[400:]
    print(f"[link+sim] navdata time error mean {1000 * nerr.mean():.1f} ms std {1000 * nerr.std():.1f} ms "
          f"(arrival - delay: std {1000 * nerr_naive.std():.1f} ms)")
    assert abs(nerr.mean()) < 0.01
    assert nerr.std() < 0.75 * nerr_naive.std()      # the sim keeps navdata in order: its delays are correlated

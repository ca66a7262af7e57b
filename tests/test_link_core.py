"""LinkCore without sockets: navdata -> Navdata, video -> Frame, commands ->
AT datagrams, the config handshake, watchdog and emergency, on simulated time."""

import random

import numpy as np
import pytest

from dronehold.config import Settings
from dronehold.link.core import LinkCore, NAVDATA_INIT_BYTES
from dronehold.messages import Command, Event, Frame, LinkBytes, Navdata, OperatorRequest
from dronehold.protocol import at, navdata as nd, pave
from fake_firmware import FakeFirmware

S = nd.StateBits


def demo_packet(seq, state=0, **kw):
    fields = dict(ctrl_state=0x40000, battery_pct=80, theta_mdeg=-2000.0, phi_mdeg=1000.0, psi_mdeg=-90000.0,
                  altitude_mm=1200, vx=300.0, vy=-100.0, vz=50.0, num_frames=0)
    fields.update(kw)
    return nd.build_packet(state | S.NAVDATA_DEMO, seq, 1, [(nd.Tag.DEMO, nd.demo_option(**fields))])


def commands_of(datagrams):
    return [c for d in datagrams for c in at.parse_datagram(d)]


class ToyDrone(FakeFirmware):
    """Socketless firmware for the handshake: takes the link's datagrams, answers
    with a packet when asked (bootstrap until navdata_demo is configured)."""

    def __init__(self):
        super().__init__(S.NAVDATA_BOOTSTRAP)
        self.seq = 0
        self.received = []

    def take(self, datagrams):
        for c in commands_of(datagrams):
            self.received.append(c)
            self.apply(c)

    def packet(self):
        self.seq += 1
        return super().packet(self.seq, nd.demo_option(0x20000, 50, 0, 0, 0, 0, 0, 0, 0))


def run_handshake(core, drone, t0=0.0, steps=400):
    t = t0
    for _ in range(steps):
        drone.take(core.datagrams_due(t))
        t += 0.015
        core.on_navdata(drone.packet(), t)
        t += 0.015
        if core.ready:
            break
    return t


def test_navdata_to_message_units_and_time(ardrone_data):
    s = Settings()
    core = LinkCore(s)
    assert core.navdata_init_bytes() == NAVDATA_INIT_BYTES
    out = core.on_navdata(demo_packet(10), t_arrival=100.0)
    raw = [m for m in out if isinstance(m, LinkBytes)]
    nav = [m for m in out if isinstance(m, Navdata)]
    assert raw[0].channel == "navdata" and raw[0].t == 100.0
    n = nav[0]
    assert n.t == pytest.approx(100.0 - s.delays.navdata_s) and n.t_arrival == 100.0
    assert (n.pitch_deg, n.roll_deg, n.yaw_deg) == (-2.0, 1.0, -90.0)
    assert n.altitude_m == 1.2 and (n.vx_m_s, n.vy_m_s, n.vz_m_s) == (0.3, -0.1, 0.05)
    assert n.battery_pct == 80 and n.demo and n.drone_seq == 10 and n.options == [0]
    # the real full packet: psi 1.933 deg, magneto heading decoded
    real = (ardrone_data / "navdata-full.bin").read_bytes()
    n2 = [m for m in core.on_navdata(real, 101.0) if isinstance(m, Navdata)][0]
    assert not n2.demo and n2.yaw_deg == pytest.approx(1.933) and n2.options == list(range(28))
    assert n2.magneto_heading_deg == pytest.approx(1.933, abs=1e-3) and n2.drone_time_s == pytest.approx(362.979125)
    assert n2.vy_m_s == pytest.approx(-0.0008818, abs=1e-7)


def test_yaw_wraps_to_half_open_range():
    core = LinkCore(Settings())
    n = [m for m in core.on_navdata(demo_packet(1, psi_mdeg=190000.0), 1.0) if isinstance(m, Navdata)][0]
    assert n.yaw_deg == pytest.approx(-170.0)


def test_sequence_old_duplicate_reset_and_bad_packets_counted():
    core = LinkCore(Settings())
    nav = lambda out: [m for m in out if isinstance(m, Navdata)]
    assert nav(core.on_navdata(demo_packet(5000), 1.0))
    assert not nav(core.on_navdata(demo_packet(5000), 1.01))        # duplicate
    assert not nav(core.on_navdata(demo_packet(4990), 1.02))        # late
    assert nav(core.on_navdata(demo_packet(5003), 1.03))            # 2 lost
    assert nav(core.on_navdata(demo_packet(3), 1.04))               # drone restarted
    bad = bytearray(demo_packet(4))
    bad[40] ^= 0xFF
    out = core.on_navdata(bytes(bad), 1.05)
    assert not nav(out) and any(isinstance(m, Event) and m.name == "navdata_checksum" for m in out)
    out = core.on_navdata(b"\x00garbage", 1.06)
    assert any(isinstance(m, LinkBytes) for m in out)                # still recorded
    assert any(isinstance(m, Event) and m.name == "navdata_malformed" for m in out)
    nan = demo_packet(5, theta_mdeg=float("nan"))
    assert not nav(core.on_navdata(nan, 1.07))
    st = core.stats()
    assert st["navdata_dropped_old"] == 2 and st["navdata_lost"] == 3 and st["navdata_seq_resets"] == 1
    assert st["navdata_checksum_errors"] == 1 and st["navdata_malformed"] == 2
    assert st["navdata_messages"] == 3


def test_problem_events_are_rate_limited():
    core = LinkCore(Settings())
    events = []
    for i in range(100):                                            # 100 bad packets within 0.5 s
        events += [m for m in core.on_navdata(b"junk", 10.0 + i * 0.005) if isinstance(m, Event)]
    assert len(events) == 1 and core.stats()["navdata_malformed"] == 100


def test_config_handshake_one_at_a_time():
    s = Settings()
    core = LinkCore(s)
    drone = ToyDrone()
    # before navdata arrives: REF + PCMD only, nothing configured
    first = core.datagrams_due(0.0)
    assert [c.name for c in commands_of(first)] == ["REF", "PCMD"] and not core.ready
    drone.take(first)
    run_handshake(core, drone, 0.03)
    assert core.ready
    assert drone.config["general:navdata_demo"] == "FALSE"
    assert int(drone.config["general:navdata_options"]) == nd.FULL_MODE_OPTIONS_MASK
    assert drone.config["control:euler_angle_max"] == "0.21"
    assert drone.config["control:control_vz_max"] == "700"
    assert drone.config["video:video_codec"] == "129"
    # never a second CONFIG before the previous one was acknowledged and cleared
    pending = False
    for c in drone.received:
        if c.name == "CONFIG":
            assert not pending
            pending = True
        elif c.name == "CTRL" and c.args[0] == 5:
            pending = False
    seqs = [c.seq for c in drone.received]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs) and seqs[0] == 1
    assert core.stats()["config_failed"] == []


def test_config_resends_when_no_ack_and_gives_up():
    s = Settings().replace(link={"ack_timeout_s": 0.1})
    core = LinkCore(s)
    core.on_navdata(demo_packet(1), 0.0)          # navdata flows but the drone never ACKs
    sent = []
    t = 0.0
    for i in range(400):
        sent += [c for c in commands_of(core.datagrams_due(t)) if c.name == "CONFIG"]
        core.on_navdata(demo_packet(2 + i), t + 0.01)
        t += 0.03
    keys = [c.args[0] for c in sent]
    assert keys.count("general:navdata_demo") == 5                   # resent, then given up
    assert core.ready and "general:navdata_demo" in core.stats()["config_failed"]


def test_demo_mode_config_has_no_options_key():
    core = LinkCore(Settings().replace(drone={"navdata_demo": True}))
    drone = ToyDrone()
    run_handshake(core, drone)
    assert core.ready and drone.config["general:navdata_demo"] == "TRUE"
    assert "general:navdata_options" not in drone.config


def test_bootstrap_again_restarts_config():
    core = LinkCore(Settings())
    drone = ToyDrone()
    t = run_handshake(core, drone)
    assert core.ready
    drone.state |= S.NAVDATA_BOOTSTRAP
    drone.config.clear()
    out = core.on_navdata(drone.packet(), t)
    assert not core.ready and any(isinstance(m, Event) and m.name == "navdata_bootstrap_again" for m in out)
    run_handshake(core, drone, t)
    assert core.ready and drone.config["general:navdata_demo"] == "FALSE"


def test_every_datagram_has_ref_and_pcmd_and_comwdg_on_bit_30():
    core = LinkCore(Settings())
    core.on_navdata(demo_packet(1), 0.0)
    names = [c.name for c in commands_of(core.datagrams_due(0.03))]
    assert "REF" in names and "PCMD" in names and "COMWDG" not in names
    core.on_navdata(demo_packet(2, state=S.COM_WATCHDOG), 0.05)
    names = [c.name for c in commands_of(core.datagrams_due(0.06))]
    assert names[0] == "COMWDG" and "REF" in names and "PCMD" in names
    core.on_navdata(demo_packet(3), 0.08)
    assert "COMWDG" not in [c.name for c in commands_of(core.datagrams_due(0.09))]
    # every datagram sent is also a LinkBytes("at")
    sent = [m for m in core.drain_outputs() if isinstance(m, LinkBytes)]
    assert len(sent) == 3 and all(m.channel == "at" for m in sent) and sent[1].t == 0.06


def test_commands_map_to_ref_and_pcmd():
    core = LinkCore(Settings())
    last = lambda t, name: [c for c in commands_of(core.datagrams_due(t)) if c.name == name][-1]
    core.on_message(Command(kind="takeoff"), now=0.0)
    assert last(0.0, "REF").int_arg(0) == at.REF_TAKEOFF
    core.on_message(Command(kind="move", roll=0.1, pitch=-0.3, gaz=2.0, yaw=-0.5), now=0.03)
    p = last(0.03, "PCMD")
    assert p.int_arg(0) == 1 and p.args[2] == -1097229926
    assert [p.float_arg(i) for i in (1, 3, 4)] == pytest.approx([0.1, 1.0, -0.5])
    core.on_message(Command(kind="hover"), now=0.06)
    assert last(0.06, "PCMD").args == [0, 0, 0, 0, 0]
    core.on_message(Command(kind="land"), now=0.09)
    assert last(0.09, "REF").int_arg(0) == at.REF_LAND
    core.on_message(Command(kind="ftrim"), now=0.12)
    names = [c.name for c in commands_of(core.datagrams_due(0.12))]
    assert names.count("FTRIM") == 1
    assert "FTRIM" not in [c.name for c in commands_of(core.datagrams_due(0.15))]
    core.on_message(Command(kind="calib"), now=0.18)
    assert [c.args for c in commands_of(core.datagrams_due(0.18)) if c.name == "CALIB"] == [[0]]
    events = [m.name for m in core.on_message(Command(kind="move", roll=float("nan")), now=0.2)]
    events += [m.name for m in core.on_message(Command(kind="dance"), now=0.2)]
    assert events.count("command_invalid") >= 1 and core.stats()["commands_invalid"] == 2
    assert last(0.21, "PCMD").args[0] == 0


def test_stale_command_becomes_hover():
    s = Settings()
    core = LinkCore(s)
    core.on_message(Command(kind="move", pitch=-0.2))                # stamped at the next send
    pcmd = lambda t: [c for c in commands_of(core.datagrams_due(t)) if c.name == "PCMD"][0]
    assert pcmd(1.0).int_arg(0) == 1
    assert pcmd(1.0 + s.link.command_stale_s - 0.01).int_arg(0) == 1
    p = pcmd(1.0 + s.link.command_stale_s + 0.02)
    assert p.args == [0, 0, 0, 0, 0]
    ev = [m for m in core.drain_outputs() if isinstance(m, Event) and m.name == "command_stale"]
    assert ev and ev[-1].active
    core.on_message(Command(kind="move", pitch=-0.2), now=2.0)
    assert pcmd(2.0).int_arg(0) == 1
    ev = [m for m in core.drain_outputs() if isinstance(m, Event) and m.name == "command_stale"]
    assert ev and not ev[-1].active


def test_emergency_goes_first_in_the_next_datagram_until_acknowledged():
    s = Settings()
    core = LinkCore(s)
    drone = ToyDrone()
    t = run_handshake(core, drone)
    core.on_message(Command(kind="takeoff"), now=t)
    core.datagrams_due(t)
    events = core.on_message(OperatorRequest(action="emergency", request_id="r1"), now=t + 0.001)
    assert core.urgent and events[0].name == "emergency" and "motors cut" in events[0].text
    cmds = commands_of(core.datagrams_due(t + 0.002))
    assert cmds[0].name == "REF" and cmds[0].int_arg(0) == at.REF_EMERGENCY
    assert [c.name for c in cmds].count("REF") == 1 and not core.urgent
    cmds = commands_of(core.datagrams_due(t + 0.03))
    assert cmds[0].int_arg(0) == at.REF_EMERGENCY                    # held until the drone shows it
    core.on_navdata(demo_packet(10_000, state=S.EMERGENCY), t + 0.04)
    refs = [c.int_arg(0) for c in commands_of(core.datagrams_due(t + 0.06)) if c.name == "REF"]
    assert refs == [at.REF_LAND]                                     # and the level stays "land"
    # a second request while the drone is in emergency does not toggle it back
    events = core.on_message(Command(kind="emergency"), now=t + 0.07)
    refs = [c.int_arg(0) for c in commands_of(core.datagrams_due(t + 0.08)) if c.name == "REF"]
    assert refs == [at.REF_LAND]
    assert [(m.name, m.severity) for m in events] == [("emergency", "critical")]
    assert "already" in events[0].text


def test_emergency_sends_are_bounded():
    s = Settings()
    core = LinkCore(s)
    core.on_message(Command(kind="emergency"), now=0.0)
    refs = [c.int_arg(0) for i in range(30) for c in commands_of(core.datagrams_due(i * 0.03)) if c.name == "REF"]
    assert refs.count(at.REF_EMERGENCY) == s.link.emergency_max_sends
    assert refs[-1] == at.REF_LAND


def _video_stream(ardrone_data):
    return (ardrone_data / "video-pave64.bin").read_bytes()


def test_real_video_frames_any_chunking(ardrone_data):
    stream = _video_stream(ardrone_data)
    for chunk in (1460, 65536):
        core = LinkCore(Settings())
        out = []
        for i in range(0, len(stream), chunk):
            out += core.on_video(stream[i:i + chunk], t_arrival=5.0 + i * 1e-6)
        frames = [m for m in out if isinstance(m, Frame)]
        records = [m for m in out if isinstance(m, LinkBytes) and m.channel == "video"]
        assert len(records) == 20 and len(frames) == 17
        assert b"".join(r.data for r in records) == stream
        f = frames[0]
        assert (f.width, f.height, len(f.image)) == (640, 360, 640 * 360)
        img = np.frombuffer(f.image, np.uint8)
        assert img.std() > 10                                        # a real picture, not a flat buffer
        assert frames[0].frame_number == 17565
        st = core.stats()
        assert st["video_skipped_before_idr"] == 3 and st["video_frames"] == 17 and st["video_resyncs"] == 0


def test_frame_capture_time_is_dejittered(ardrone_data):
    """Frames captured every 33 ms arrive with random 0-60 ms extra delay; the
    estimated capture times keep the drone's spacing far better than the arrivals."""
    s = Settings()
    rnd = random.Random(7)
    recs = pave.PaveFramer().feed(_video_stream(ardrone_data))
    idr = [(h, p) for h, p in recs][3:]          # start at the IDR, loop the GOP
    core = LinkCore(s)
    truth, est, arr = [], [], []
    for i in range(150):
        h, p = idr[i % len(idr)] if i < len(idr) else idr[1 + (i % (len(idr) - 1))]
        capture = 50.0 + i / 30.0
        arrival = capture + s.delays.video_s - 0.03 + rnd.uniform(0.0, 0.06)
        raw = pave.build_header(len(p), 1000 + i, int(round(capture * 1000)) + 123456, h.frame_type,
                                sps_size=h.sps_size, pps_size=h.pps_size) + p
        for m in core.on_video(raw, arrival):
            if isinstance(m, Frame):
                truth.append(capture)
                est.append(m.t)
                arr.append(arrival)
                assert m.t <= m.t_arrival
    truth, est, arr = map(np.array, (truth, est, arr))
    assert len(est) > 100
    err_est = est[60:] - truth[60:]
    err_arr = arr[60:] - s.delays.video_s - truth[60:]
    assert abs(err_est.mean()) < 0.01
    assert err_est.std() < 0.3 * err_arr.std()
    assert np.all(np.diff(est) > 0)


def test_video_garbage_and_reconnect(ardrone_data):
    stream = _video_stream(ardrone_data)
    core = LinkCore(Settings())
    out = core.on_video(b"\x00junk" * 50 + stream[:50000], 1.0)
    assert any(isinstance(m, Event) and m.name == "video_resyncs" for m in out)
    core.video_reconnected()                                         # a new connection: partial record dropped
    out = core.on_video(stream, 2.0)
    assert len([m for m in out if isinstance(m, Frame)]) == 17
    assert core.stats()["video_resyncs"] >= 1 and core.stats()["video_connections"] == 1


def test_takeoff_in_emergency_resets_it_first():
    core = LinkCore(Settings())
    core.on_navdata(demo_packet(1, state=S.EMERGENCY), 0.0)
    events = core.on_message(Command(kind="takeoff"), now=0.01)
    assert events[0].name == "emergency_reset"
    refs = lambda t: [c.int_arg(0) for c in commands_of(core.datagrams_due(t)) if c.name == "REF"]
    assert refs(0.02) == [at.REF_EMERGENCY] and refs(0.05) == [at.REF_EMERGENCY]
    core.on_navdata(demo_packet(2), 0.06)                          # the drone left emergency
    assert refs(0.08) == [at.REF_TAKEOFF]
    # not in emergency: take-off goes straight out
    core2 = LinkCore(Settings())
    core2.on_navdata(demo_packet(1), 0.0)
    assert core2.on_message(Command(kind="takeoff"), now=0.01) == []
    assert [c.int_arg(0) for c in commands_of(core2.datagrams_due(0.02)) if c.name == "REF"] == [at.REF_TAKEOFF]


def test_config_tries_are_not_used_up_while_navdata_is_silent():
    s = Settings().replace(link={"ack_timeout_s": 0.1})
    core = LinkCore(s)
    drone = ToyDrone()
    core.on_navdata(drone.packet(), 0.0)
    configs = 0
    for i in range(100):                           # 3 s without navdata: CONFIGs resent, none given up
        configs += sum(c.name == "CONFIG" for c in commands_of(core.datagrams_due(0.03 * i)))
    assert configs > 5 and core.stats()["config_failed"] == [] and not core.ready
    run_handshake(core, drone, 3.0)                # navdata back: the handshake completes normally
    assert core.ready and core.stats()["config_failed"] == []

"""Lockstep core and firmware protocol rules: seq, REF, config/ACK, watchdog,
navdata modes and rates, latencies, determinism, bad input."""

import av
import numpy as np
import pytest

from dronehold.config import Settings
from dronehold.protocol import at, navdata, pave
from dronehold.protocol.navdata import StateBits
from dronehold.sim.core import SimDrone
from dronehold.bench.pilot import Pilot
from dronehold.sim.scene import Scene


def _scene():
    s = Scene(light=0.6, seed=2)
    s.add_room((6.0, 6.0, 3.0), floor={"type": "wood", "scale_m": 0.2}, walls="posters")
    return s


def _drone(seed=0, **kw):
    return SimDrone(_scene(), Settings(), seed=seed, video=kw.pop("video", False), **kw)


def _state(p):
    return p.navdata[-1][1].state


def test_bootstrap_until_configured_then_demo_at_15_hz():
    d = _drone()
    p = Pilot(d)
    p.wait(1.0)
    assert p.navdata and all(pk.bootstrap and pk.size == navdata.BOOTSTRAP_PACKET_BYTES for _, pk in p.navdata)
    p.configure(navdata_demo=True)
    n0, t0 = len(p.navdata), p.t
    p.wait(2.0)
    demo = [pk for _, pk in p.navdata[n0:]]
    assert all(pk.size == navdata.DEMO_PACKET_BYTES and pk.checksum_ok and pk.demo for pk in demo)
    assert 14.0 <= len(demo) / (p.t - t0) <= 16.5
    seqs = [pk.sequence for _, pk in p.navdata]
    assert all(b > a for a, b in zip(seqs, seqs[1:])) and seqs[0] >= 1


def test_full_mode_at_200_hz_with_all_options():
    d = _drone()
    p = Pilot(d)
    p.configure(navdata_demo=False)
    n0, t0 = len(p.navdata), p.t
    p.wait(1.0)
    full = [pk for _, pk in p.navdata[n0:]]
    assert 190 <= len(full) / (p.t - t0) <= 210
    pk = full[-1]
    assert pk.checksum_ok and not pk.state & StateBits.NAVDATA_DEMO
    assert len(pk.tags) == 28 and pk.drone_time_s == pytest.approx(d.time, abs=0.05)


def test_config_ack_handshake_and_config_dump():
    d = _drone()
    p = Pilot(d)
    p.wait(0.2)
    p.send(p.enc.config("control:altitude_max", "2500"))
    p.wait(0.2)
    assert _state(p) & StateBits.COMMAND_ACK
    p.wait(0.5)
    assert _state(p) & StateBits.COMMAND_ACK          # stays until CTRL 5
    p.send(p.enc.ctrl(at.CTRL_ACK))
    p.wait(0.2)
    assert not _state(p) & StateBits.COMMAND_ACK
    p.send(p.enc.ctrl(at.CTRL_GET_CONFIG))
    p.wait(0.2)
    text = p.control[-1].decode()
    assert text.endswith("\0") and "control:altitude_max = 2500\n" in text


def test_sequence_rules():
    d = _drone()
    p = Pilot(d)
    fw = d.firmware
    p.send("AT*CONFIG=10,\"general:navdata_demo\",\"TRUE\"")
    p.wait(0.2)
    p.send("AT*CONFIG=5,\"control:outdoor\",\"TRUE\"")   # seq not above 10: ignored
    p.wait(0.2)
    assert fw.config["control:outdoor"] == "FALSE" and fw.counters.ignored_seq == 1
    p.send("AT*CONFIG=1,\"control:outdoor\",\"TRUE\"")   # seq 1 resets
    p.wait(0.2)
    assert fw.config["control:outdoor"] == "TRUE"
    # node ar-drone starts at 0: the first command is ignored, seq 1 follows
    d2 = _drone()
    p2 = Pilot(d2)
    p2.send("AT*REF=0,512\rAT*REF=1,512\r")
    p2.wait(1.0)
    assert d2.firmware.counters.ignored_seq == 1 and d2.truth().ctrl_state >> 16 == 6


@pytest.mark.parametrize("takeoff, land", [(290718208, 290717696), (512, 0)])
def test_ref_with_or_without_constant_bits(takeoff, land):
    d = _drone()
    p = Pilot(d)
    p.configure()
    p.send(f"AT*REF=5000,{takeoff}")     # sent once: REF is a level
    p.wait(5.0)
    assert d.truth().flying
    p.send(f"AT*REF=5001,{land}")
    p.wait(4.0)
    assert not d.truth().flying and d.truth().ctrl_state >> 16 == 2


def test_ftrim_only_on_the_ground():
    d = _drone()
    p = Pilot(d)
    bias0 = d.sensors.attitude_bias.copy()
    p.send(p.enc.ftrim())
    p.wait(0.3)
    assert np.abs(d.sensors.attitude_bias).max() < np.abs(bias0).max() * 0.2
    p.configure()
    p.takeoff()
    p.fly(5.0)
    bias1 = d.sensors.attitude_bias.copy()
    p.send(p.enc.ftrim())
    p.fly(0.3)
    assert np.array_equal(bias1, d.sensors.attitude_bias)


def test_low_battery_refuses_takeoff():
    d = _drone(battery_pct=15.0)
    p = Pilot(d)
    p.configure()
    p.takeoff()
    p.fly(3.0)
    assert not d.truth().flying and d.firmware.counters.refused_takeoffs == 1
    assert _state(p) & StateBits.LOW_BATTERY


def test_com_watchdog_hover_then_land():
    d = _drone()
    p = Pilot(d)
    p.configure()
    p.takeoff()
    p.fly(5.0)
    p.fly(1.0, pitch=-0.3)
    assert not _state(p) & StateBits.COM_WATCHDOG
    assert d.truth().ctrl_state >> 16 == 3                       # flying forward
    p.wait(0.2)
    assert _state(p) & StateBits.COM_WATCHDOG                     # > 50 ms without commands
    p.wait(2.5)
    assert _state(p) & StateBits.COM_LOST and d.truth().ctrl_state >> 16 == 4   # link lost: hovers
    p.wait(2.0)
    assert np.linalg.norm(d.truth().velocity_m_s[:2]) < 0.2 and d.truth().flying
    p.wait(9.0)
    assert not d.truth().flying                                    # and lands later
    p.send(p.enc.comwdg())
    p.wait(0.15)
    assert not _state(p) & StateBits.COM_WATCHDOG


def test_latencies_within_their_ranges():
    d = _drone(video=True, video_fps=15)
    p = Pilot(d)
    p.configure(navdata_demo=True)
    p.wait(1.5)
    sample_t = [pk.demo.num_frames for _, pk in p.navdata if pk.demo]
    assert sample_t
    lat = [o.t_deliver - pave.parse_header(o.data).timestamp_ms / 1000.0 for o in p.video]
    assert p.video and min(lat) >= 0.099 and max(lat) <= 0.151
    # command -> effect: the takeoff (state 6) appears 60-100 ms after the REF, + navdata latency
    t_ref = p.t
    p.send(p.enc.ref(True))
    p.wait(0.3)
    first = min(t for t, pk in p.navdata if pk.demo and pk.demo.ctrl_state >> 16 == 6)
    assert 0.06 <= first - t_ref <= 0.10 + 0.04 + 1 / 15 + 0.01


def test_video_records_decode_as_h264():
    d = _drone(video=True)
    p = Pilot(d)
    p.wait(1.2)
    assert len(p.video) >= 30
    codec = av.CodecContext.create("h264", "r")
    headers = [pave.parse_header(o.data) for o in p.video]
    assert headers[0].frame_type == pave.FRAME_IDR and headers[0].sps_size > 0
    frames = []
    for h, o in zip(headers, p.video):
        assert h.encoded_width == 640 and h.encoded_height == 368 and h.display_height == 360
        frames += codec.decode(av.Packet(o.data[h.header_size:h.header_size + h.payload_size]))
    assert len(frames) == len(p.video) and frames[0].height == 360
    bits = sum(len(o.data) for o in p.video) * 8 / 1.2
    assert bits < 4.5e6


def _navdata_bytes(seed):
    d = _drone(seed=seed)
    p = Pilot(d)
    p.configure(navdata_demo=False)
    p.takeoff()
    p.fly(3.0)
    p.fly(0.5, roll=0.2)
    return p.raw_navdata


def test_same_seed_same_navdata_bytes():
    a, b, c = _navdata_bytes(7), _navdata_bytes(7), _navdata_bytes(8)
    assert len(a) > 500 and a == b
    assert a != c


@pytest.mark.parametrize("garbage", [
    b"", b"\x00\x01\x02\xff" * 50, b"AT*PCMD=\r", b"AT*REF=abc,1\r", b"AT*CONFIG=5,\"unterminated\r",
    b"AT*PCMD=7,1,2147483647,nan,0,0\r", "AT*REF=3,\u00e9\r".encode("utf-8"), b"X" * 70000,
    b"AT*PCMD=1,1,0,-1097229926,0\r", b"AT*" + b"A" * 1000 + b"=1\r", b"AT*NOSUCH=1,1\r",
])
def test_bad_input_is_counted_never_raised(garbage):
    d = _drone()
    p = Pilot(d)
    p.configure()
    d.receive_at(garbage, p.t)
    p.send(p.enc.ref(True))          # still obeys good commands afterwards
    p.wait(3.0)
    c = d.counters
    fw = d.firmware.counters
    assert c.bad_datagrams + c.bad_commands + fw.bad_arguments + fw.unknown_commands >= 1 or garbage == b""
    assert d.truth().flying


def test_occlusion_and_dropouts():
    d = _drone(video=True, video_fps=15)
    p = Pilot(d)
    p.configure()
    d.occlude(1.0, 1.5)
    d.navdata_dropout(2.0, 2.5)
    d.video_dropout(2.0, 2.5)
    p.wait(3.0)
    assert d.counters.navdata_dropped >= 6
    ts = [pave.parse_header(o.data).timestamp_ms / 1000 for o in p.video]
    assert not any(2.0 <= t < 2.5 for t in ts)
    after = [pave.parse_header(o.data) for o in p.video if pave.parse_header(o.data).timestamp_ms >= 2500]
    assert after[0].frame_type == pave.FRAME_IDR        # the stream restarts with an IDR
    nav_t = [pk.demo for t, pk in p.navdata]
    assert nav_t


def test_codec_fps_config_sets_the_frame_rate():
    d = _drone(video=True, video_fps=30)
    p = Pilot(d)
    p.wait(1.0)
    p.send(p.enc.config("video:codec_fps", "15"))
    p.wait(2.5)
    ts = np.array([pave.parse_header(o.data).timestamp_ms / 1000.0 for o in p.video])
    assert 27 <= np.sum(ts < 1.0) <= 30                   # 30 fps (1 % random drops)
    assert 28 <= np.sum((ts >= 1.2) & (ts < 3.2)) <= 30   # then 15 fps


_NAMES = ["REF", "PCMD", "PCMD_MAG", "FTRIM", "CALIB", "CONFIG", "CONFIG_IDS", "CTRL", "COMWDG", "LED", "ANIM", "X"]


def test_fuzzed_at_datagrams_never_raise():
    from hypothesis import HealthCheck, given, settings as hsettings
    from hypothesis import strategies as st

    arg = st.one_of(st.integers(-(1 << 33), 1 << 33).map(str), st.text(max_size=12).map(lambda s: f'"{s}"'),
                    st.sampled_from(["", "nan", "-", "1.5", '"']))
    command = st.builds(lambda n, seq, args, term: f"AT*{n}={seq}" + "".join("," + a for a in args) + term,
                        st.sampled_from(_NAMES), st.integers(-2, 1 << 32), st.lists(arg, max_size=6),
                        st.sampled_from(["\r", "\n", "", "\r\n"]))
    datagram = st.one_of(st.lists(command, max_size=8).map(lambda cs: "".join(cs).encode("utf-8", "replace")),
                         st.binary(max_size=1500))
    d = _drone()
    t = [0.0]

    @hsettings(max_examples=120, deadline=None, suppress_health_check=list(HealthCheck))
    @given(datagram)
    def feed(data):
        t[0] += 0.01
        d.receive_at(data, t[0])

    feed()
    d.advance(t[0] + 1.0)
    assert d.counters.datagrams >= 120

"""Navdata parser against the real full-mode capture; builders round-trip."""

import struct

import pytest

from dronehold.errors import ProtocolError
from dronehold.protocol import navdata as nd


@pytest.fixture
def full_packet(ardrone_data):
    return (ardrone_data / "navdata-full.bin").read_bytes()


def test_real_full_capture_decodes(full_packet):
    assert len(full_packet) == 2120
    p = nd.parse(full_packet)
    assert p.state == 0x4F8000D0
    assert p.sequence == 300711 and p.vision_defined == 1
    assert p.tags == list(range(28))
    assert p.checksum == 46179 and p.checksum_ok
    d = p.demo
    assert d.ctrl_state == 0x20000 and nd.ctrl_state_name(d.ctrl_state) == "landed"
    assert d.battery_pct == 50
    assert (d.theta_mdeg, d.phi_mdeg, d.psi_mdeg) == (2974.0, 550.0, 1933.0)
    assert d.altitude_mm == 0
    assert d.vx_mm_s == pytest.approx(0.0585, abs=1e-4)
    assert d.vy_mm_s == pytest.approx(-0.8818, abs=1e-4)
    assert d.vz_mm_s == 0.0
    # sizes of every option as the real firmware sends them
    assert {t: len(b) + 4 for t, b in p.options} == nd.OPTION_SIZES
    # the fused magneto heading is the demo psi in degrees
    assert p.magneto.heading_fusion_unwrapped_deg == pytest.approx(1.933, abs=1e-3)
    assert p.altitude.raw_mm == 243
    assert p.wind.speed_m_s == 0.0
    assert p.drone_time_s == pytest.approx(362.979125)
    assert "command_ack" in p.state_bits() and "com_watchdog" in p.state_bits()
    assert not p.bootstrap


def test_bad_checksum_reported_not_raised(full_packet):
    bad = bytearray(full_packet)
    bad[30] ^= 0x01
    p = nd.parse(bytes(bad))
    assert not p.checksum_ok


@pytest.mark.parametrize("mutate, word", [
    (lambda b: b[:20], "shorter"),
    (lambda b: b"\x00\x00\x00\x00" + b[4:], "header"),
    (lambda b: b[:16] + struct.pack("<HH", 0, 0) + b[20:], "size 0"),
    (lambda b: b[:16] + struct.pack("<HH", 0, 60000) + b[20:], "past the end"),
    (lambda b: b[:-8], "no checksum"),
    (lambda b: b + b"\x00\x00", "follow"),
])
def test_malformed_packets_raise(full_packet, mutate, word):
    with pytest.raises(ProtocolError, match=word):
        nd.parse(mutate(full_packet))


def test_demo_round_trip_is_172_bytes():
    payload = nd.demo_option(0x40000, 73, -1500.5, 250.0, -170000.0, 812, 120.0, -33.0, 5.0, 7)
    assert len(payload) == 144
    data = nd.build_packet(nd.StateBits.FLYING | nd.StateBits.NAVDATA_DEMO, 42, 1, [(nd.Tag.DEMO, payload)])
    assert len(data) == nd.DEMO_PACKET_BYTES == 172
    p = nd.parse(data)
    assert p.checksum_ok and p.sequence == 42 and p.tags == [0]
    assert p.demo == nd.DemoOption(0x40000, 73, -1500.5, 250.0, -170000.0, 812, 120.0, -33.0, 5.0, 7)
    assert nd.ctrl_state_name(p.demo.ctrl_state) == "hovering"
    assert not p.bootstrap


def test_full_round_trip_matches_real_layout(full_packet):
    demo = nd.demo_option(0x30000, 60, 100.0, 200.0, 300.0, 1000, 1.0, 2.0, 3.0)
    options = nd.full_mode_options(
        demo, time=nd.time_option(12.345678), euler_angles=nd.euler_angles_option(101.0, 202.0),
        altitude=nd.altitude_option(1000, -12.0, 1100), magneto=nd.magneto_option(-45.5, 1, 2, 3),
        wind=nd.wind_option(2.5, 90.0), watchdog=nd.watchdog_option(7),
        raw_measures=nd.raw_measures_option(vbat_raw=12000), phys_measures=nd.phys_measures_option(),
        vision=nd.vision_option(body_v_mm_s=(1.0, 2.0, 3.0)))
    data = nd.build_packet(0x0F8000D1, 9, 1, options)
    assert len(data) == len(full_packet) == 2120
    p = nd.parse(data)
    assert p.checksum_ok and p.tags == list(range(28))
    assert p.drone_time_s == pytest.approx(12.345678, abs=2e-6)
    assert p.euler_angles_mdeg == (101.0, 202.0)
    assert (p.altitude.vision_mm, p.altitude.vz_mm_s, p.altitude.ref_mm, p.altitude.raw_mm) == (1000, -12.0, 1100, 1000)
    assert p.magneto.heading_fusion_unwrapped_deg == -45.5 and (p.magneto.mx, p.magneto.mz) == (1, 3)
    assert (p.wind.speed_m_s, p.wind.angle_deg) == (2.5, 90.0)
    assert p.watchdog == 7
    with pytest.raises(ProtocolError):
        nd.full_mode_options(demo, nonsense=b"")


def test_bootstrap_packet():
    data = nd.bootstrap_packet(nd.StateBits.COM_WATCHDOG, 3)
    assert len(data) == 24
    p = nd.parse(data)
    assert p.bootstrap and p.checksum_ok and p.options == [] and p.demo is None
    assert p.state & nd.StateBits.COM_WATCHDOG


def test_unknown_tags_are_skipped_by_size():
    data = nd.build_packet(0, 1, 0, [(200, b"\x01\x02\x03"), (nd.Tag.DEMO, nd.demo_option(0, 1, 0, 0, 0, 0, 0, 0, 0))])
    p = nd.parse(data)
    assert p.tags == [200, 0] and p.option(200) == b"\x01\x02\x03" and p.demo.battery_pct == 1


def test_short_known_option_raises():
    data = nd.build_packet(0, 1, 0, [(nd.Tag.DEMO, b"\x00" * 10)])
    with pytest.raises(ProtocolError, match="demo"):
        nd.parse(data)


def test_names():
    assert nd.ctrl_state_name(0x90003) == "looping"
    assert nd.ctrl_state_name(0xFF0000).startswith("unknown")
    assert nd.state_names(nd.StateBits.EMERGENCY | nd.StateBits.FLYING) == ["flying", "emergency"]

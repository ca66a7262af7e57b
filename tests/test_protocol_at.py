"""AT command encoder (byte-exact against the documented values) and the
drone-side parser."""

import pytest

from dronehold.errors import ProtocolError
from dronehold.protocol import at


def test_float_bits_match_documented_values():
    assert at.float_to_int_bits(-0.3) == -1097229926
    assert at.float_to_int_bits(-0.8) == -1085485875
    assert at.float_to_int_bits(0.0) == 0
    assert at.float_to_int_bits(-0.0) == 0          # the SDK sends 0, not the sign bit
    assert at.int_bits_to_float(-1097229926) == pytest.approx(-0.3, abs=1e-7)
    with pytest.raises(ProtocolError):
        at.float_to_int_bits(float("nan"))


def test_ref_constant_bits_and_sequence():
    enc = at.AtEncoder()
    assert enc.ref(takeoff=True) == "AT*REF=1,290718208"
    assert enc.ref(takeoff=False) == "AT*REF=2,290717696"
    assert enc.ref(takeoff=False, emergency=True) == "AT*REF=3,290717952"
    assert enc.next_seq == 4
    enc.reset()
    assert enc.comwdg() == "AT*COMWDG=1"


def test_pcmd_byte_exact_clamped_and_hover_zeroed():
    enc = at.AtEncoder()
    enc.reset()
    assert enc.pcmd(1, 0.0, -0.3, 0.0, 0.0) == "AT*PCMD=1,1,0,-1097229926,0,0"
    # clamped to [-1, 1]: 5.0 -> 1.0 (1065353216), -7 -> -1.0 (-1082130432)
    assert enc.pcmd(1, 5.0, -7.0, 0.0, 0.0) == "AT*PCMD=2,1,1065353216,-1082130432,0,0"
    # flag 0 = firmware hover: the values are not sent
    assert enc.pcmd(0, 0.5, 0.5, 0.5, 0.5) == "AT*PCMD=3,0,0,0,0,0"
    assert enc.pcmd_mag(1, 0.0, -0.3, 0.0, 0.0, 0.5, 0.1).startswith("AT*PCMD_MAG=4,1,0,-1097229926,0,0,")
    with pytest.raises(ProtocolError):
        enc.pcmd(1, float("inf"), 0, 0, 0)
    with pytest.raises(ProtocolError):
        enc.pcmd(9, 0, 0, 0, 0)


def test_other_commands():
    enc = at.AtEncoder()
    assert enc.ftrim() == "AT*FTRIM=1"
    assert enc.calib() == "AT*CALIB=2,0"
    assert enc.config("general:navdata_demo", True) == 'AT*CONFIG=3,"general:navdata_demo","TRUE"'
    assert enc.config("control:euler_angle_max", 0.21) == 'AT*CONFIG=4,"control:euler_angle_max","0.21"'
    assert enc.config_ids("s", "u", "a") == 'AT*CONFIG_IDS=5,"s","u","a"'
    assert enc.ctrl(5) == "AT*CTRL=6,5,0"
    with pytest.raises(ProtocolError):
        enc.config("general:x", 'bad"quote')
    with pytest.raises(ProtocolError):
        enc.config("nocolon", "1")


def test_pack_datagrams_cr_terminated_and_bounded():
    enc = at.AtEncoder()
    cmds = [enc.pcmd(1, 0.1, 0.2, 0.3, 0.4) for _ in range(100)]
    grams = at.pack_datagrams(cmds)
    assert len(grams) > 1
    assert all(len(g) <= at.MAX_DATAGRAM_BYTES for g in grams)
    assert all(g.endswith(b"\r") for g in grams)
    assert b"".join(grams).decode().split("\r")[:-1] == cmds
    with pytest.raises(ProtocolError):
        at.pack_datagrams(["AT*CONFIG=1," + "x" * 1100])


def test_parse_node_capture_cr_and_lf():
    data = (b'AT*CTRL=0,5,0\rAT*REF=1,512\rAT*PCMD=2,0,0,0,0,0\r'
            b'AT*CONFIG=3,"general:navdata_demo","TRUE"\nAT*PCMD=138,1,0,-1097229926,0,0\n')
    cmds = at.parse_datagram(data)
    assert [c.name for c in cmds] == ["CTRL", "REF", "PCMD", "CONFIG", "PCMD"]
    assert [c.seq for c in cmds] == [0, 1, 2, 3, 138]
    assert cmds[1].int_arg(0) == 512
    assert cmds[3].args == ["general:navdata_demo", "TRUE"]
    assert cmds[4].float_arg(2) == pytest.approx(-0.3, abs=1e-7)


def test_round_trip_encoder_to_parser():
    enc = at.AtEncoder()
    cmds = [enc.ref(True), enc.pcmd(1, -0.25, 0.5, 1.0, -1.0), enc.config("video:video_codec", 129),
            enc.config_ids("ab", "cd", "ef"), enc.ctrl(5), enc.comwdg(), enc.ftrim(), enc.calib(0)]
    parsed = [c for g in at.pack_datagrams(cmds) for c in at.parse_datagram(g)]
    assert [c.seq for c in parsed] == list(range(1, 9))
    assert parsed[0].int_arg(0) == at.REF_TAKEOFF
    pc = parsed[1]
    assert pc.int_arg(0) == 1
    assert [pc.float_arg(i) for i in range(1, 5)] == [-0.25, 0.5, 1.0, -1.0]
    assert parsed[2].args == ["video:video_codec", "129"]
    assert parsed[5].name == "COMWDG" and parsed[5].args == []


@pytest.mark.parametrize("bad", [
    b"hello", b"AT*REF", b"AT*REF=", b"AT*REF=x,1", b"AT*ref=1,2", b'AT*CONFIG=1,"open',
    b"AT*REF=1,2x", b"AT*PCMD=1,99999999999", b"\xff\xfe", b"AT*REF=-1,0", b"AT*REF=1,,2",
    b"A" * 1025,
])
def test_garbage_raises_protocol_error(bad):
    with pytest.raises(ProtocolError):
        at.parse_datagram(bad)


def test_split_datagram_keeps_good_commands():
    cmds, errors = at.split_datagram(b"AT*REF=5,0\rjunk\rAT*COMWDG=6\r")
    assert [c.name for c in cmds] == ["REF", "COMWDG"] and len(errors) == 1
    assert at.parse_datagram(b"") == []

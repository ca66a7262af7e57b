"""`dronehold inspect` on the real captures, a simulated capture and junk."""

import json

import cv2

from dronehold.link import inspect
from dronehold.protocol import navdata as nd, pave


def test_inspect_real_navdata_json(ardrone_data, capsys):
    assert inspect.main([str(ardrone_data / "navdata-full.bin"), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["kind"] == "navdata" and r["checksum_ok"] and r["state"] == "0x4f8000d0"
    assert r["flight_state"] == "landed" and r["battery_pct"] == 50
    assert (r["pitch_deg"], r["roll_deg"], r["yaw_deg"]) == (2.974, 0.55, 1.933)
    assert len(r["options"]) == 28 and r["options"][13] == {"tag": 13, "name": "vision", "size": 92}
    assert "command_ack" in r["state_bits"]


def test_inspect_real_video_writes_frames(ardrone_data, tmp_path, capsys):
    out = tmp_path / "frames"
    assert inspect.main([str(ardrone_data / "video-pave64.bin"), "--frames", str(out)]) == 0
    text = capsys.readouterr().out
    assert "20 PaVE records" in text and "17 frames decoded at 640x360" in text
    pngs = sorted(out.glob("*.png"))
    assert len(pngs) == 17
    img = cv2.imread(str(pngs[0]), cv2.IMREAD_UNCHANGED)
    assert img.shape == (360, 640) and img.std() > 10


def test_inspect_68_byte_headers_and_bootstrap(ardrone_data, tmp_path):
    recs = pave.PaveFramer().feed((ardrone_data / "video-pave64.bin").read_bytes())
    data = b"".join(pave.build_header(len(p), h.frame_number, h.timestamp_ms, h.frame_type, header_size=68) + p
                    for h, p in recs)
    f = tmp_path / "v68.bin"
    f.write_bytes(b"\x00" * 10 + data)
    r = inspect.inspect_file(f)
    assert r["header_sizes"] == [68] and r["frames_decoded"] == 17 and r["skipped_leading_bytes"] == 10
    assert r["fps"] is not None and 25 < r["fps"] < 35
    b = tmp_path / "boot.bin"
    b.write_bytes(nd.bootstrap_packet(0, 1))
    r = inspect.inspect_file(b)
    assert r["bootstrap"] and r["options"] == [] and "flight_state" not in r


def test_inspect_rejects_other_files(tmp_path, capsys):
    junk = tmp_path / "junk.bin"
    junk.write_bytes(b"hello world" * 10)
    assert inspect.main([str(junk)]) == 1
    assert "neither a navdata packet" in capsys.readouterr().err
    bad = tmp_path / "bad.bin"
    bad.write_bytes(nd.build_packet(0, 1, 0, [])[:-3])
    assert inspect.main([str(bad)]) == 1
    assert "malformed" in capsys.readouterr().err
    assert inspect.main([str(tmp_path / "missing.bin")]) == 1
    assert "cannot read" in capsys.readouterr().err

"""`dronehold inspect FILE [--json] [--frames DIR]`: what a drone capture holds.

Recognises a navdata packet (one UDP payload starting with 0x55667788) or a
PaVE video capture (bytes of the TCP 5555 stream) and prints, for navdata,
the state bits by name, the flight state, battery, angles, altitude,
velocities, the options present with their sizes and whether the checksum
holds; for video, the record count, header sizes, frame types, how many
frames decode and at which resolution. `--frames DIR` writes the decoded
frames as PNG. Uses the same codecs as the link (`dronehold.protocol`,
`dronehold.link.video`). A file that is neither is a clear error.
"""

from __future__ import annotations

import argparse
import json
import struct
import sys
from collections import Counter
from pathlib import Path

from dronehold.errors import DroneholdError, ProtocolError
from dronehold.protocol import navdata as nd, pave


def inspect_navdata(data: bytes) -> dict:
    p = nd.parse(data)
    out: dict = {
        "kind": "navdata",
        "bytes": len(data),
        "state": f"0x{p.state:08x}",
        "state_bits": p.state_bits(),
        "sequence": p.sequence,
        "vision_defined": p.vision_defined,
        "bootstrap": p.bootstrap,
        "checksum": p.checksum,
        "checksum_ok": p.checksum_ok,
        "options": [{"tag": t, "name": nd.tag_name(t), "size": len(b) + nd.OPTION_HEADER_BYTES} for t, b in p.options],
    }
    if p.demo is not None:
        d = p.demo
        out.update({
            "ctrl_state": f"0x{d.ctrl_state:x}",
            "flight_state": nd.ctrl_state_name(d.ctrl_state),
            "battery_pct": d.battery_pct,
            "pitch_deg": d.theta_mdeg / 1000.0, "roll_deg": d.phi_mdeg / 1000.0, "yaw_deg": d.psi_mdeg / 1000.0,
            "altitude_m": d.altitude_mm / 1000.0,
            "vx_mm_s": d.vx_mm_s, "vy_mm_s": d.vy_mm_s, "vz_mm_s": d.vz_mm_s,
        })
    if p.drone_time_s is not None:
        out["drone_time_s"] = p.drone_time_s
    if p.altitude is not None:
        out["altitude_raw_mm"] = p.altitude.raw_mm
    if p.magneto is not None:
        out["magneto_heading_deg"] = p.magneto.heading_fusion_unwrapped_deg
    if p.wind is not None:
        out["wind_speed_m_s"] = p.wind.speed_m_s
    return out


def _fps(timestamps_ms: list[int]) -> float | None:
    """Frame rate from the median spacing of the drone's timestamps (robust to
    a gap, e.g. a capture joined mid-stream)."""
    steps = sorted(((b - a) & 0xFFFFFFFF) for a, b in zip(timestamps_ms, timestamps_ms[1:]))
    steps = [d for d in steps if d > 0]
    return round(1000.0 / steps[len(steps) // 2], 2) if steps else None


def inspect_video(data: bytes, frames_dir: Path | None = None) -> dict:
    from dronehold.link.video import H264Decoder      # PyAV only when there is video to decode
    framer = pave.PaveFramer()
    records = framer.feed(data)
    if not records:
        raise ProtocolError("no complete PaVE record in the file")
    decoder = H264Decoder()
    sizes = set()
    decoded = 0
    first_idr = None
    if frames_dir is not None:
        import cv2
        frames_dir.mkdir(parents=True, exist_ok=True)
    for i, (h, payload) in enumerate(records):
        if first_idr is None and h.frame_type == pave.FRAME_IDR:
            first_idr = i
        image = decoder.decode(h, payload)
        if image is None:
            continue
        decoded += 1
        sizes.add(f"{image.shape[1]}x{image.shape[0]}")
        if frames_dir is not None:
            path = frames_dir / f"frame_{h.frame_number:08d}.png"
            if not cv2.imwrite(str(path), image):
                raise DroneholdError(f"cannot write {path}")
    hs = [h for h, _ in records]
    ts = [h.timestamp_ms for h in hs]
    span_ms = (ts[-1] - ts[0]) & 0xFFFFFFFF
    return {
        "kind": "video",
        "bytes": len(data),
        "records": len(records),
        "header_sizes": sorted({h.header_size for h in hs}),
        "frame_types": dict(Counter(h.frame_type_name for h in hs)),
        "first_idr_record": first_idr,
        "frames_decoded": decoded,
        "skipped_before_idr": decoder.skipped_before_idr,
        "decode_errors": decoder.decode_errors,
        "decoded_resolution": sorted(sizes),
        "encoded_size": sorted({f"{h.encoded_width}x{h.encoded_height}" for h in hs}),
        "display_size": sorted({f"{h.display_width}x{h.display_height}" for h in hs}),
        "frame_numbers": [hs[0].frame_number, hs[-1].frame_number],
        "timestamp_span_ms": span_ms,
        "fps": _fps(ts),
        "payload_bytes": sum(h.payload_size for h in hs),
        "resyncs": framer.resyncs,
        "trailing_bytes": framer.buffered,
        "frames_written_to": str(frames_dir) if frames_dir is not None else None,
    }


def inspect_file(path: Path, frames_dir: Path | None = None) -> dict:
    try:
        data = path.read_bytes()
    except OSError as exc:
        raise DroneholdError(f"{path}: cannot read: {exc.strerror}") from None
    if len(data) >= 4 and struct.unpack_from("<I", data)[0] == nd.NAVDATA_HEADER:
        try:
            return {"file": str(path), **inspect_navdata(data)}
        except ProtocolError as exc:
            raise ProtocolError(f"{path}: starts like a navdata packet but is malformed: {exc}") from None
    start = data.find(pave.SIGNATURE, 0, 1 << 20)
    if start >= 0:
        try:
            return {"file": str(path), **inspect_video(data[start:], frames_dir), "skipped_leading_bytes": start}
        except ProtocolError as exc:
            raise ProtocolError(f"{path}: contains 'PaVE' but no usable video: {exc}") from None
    raise ProtocolError(f"{path}: neither a navdata packet (header 0x55667788) nor a PaVE video capture "
                        f"({len(data)} bytes)")


def _print_text(r: dict) -> None:
    print(f"{r['file']}: {r['kind']}, {r['bytes']} bytes")
    if r["kind"] == "navdata":
        print(f"  state {r['state']}: {', '.join(r['state_bits']) or '(none)'}")
        print(f"  sequence {r['sequence']}, vision_defined {r['vision_defined']}, bootstrap {r['bootstrap']}")
        if "flight_state" in r:
            print(f"  ctrl_state {r['ctrl_state']} = {r['flight_state']}, battery {r['battery_pct']} %")
            print(f"  pitch {r['pitch_deg']:.3f} deg, roll {r['roll_deg']:.3f} deg, yaw {r['yaw_deg']:.3f} deg, "
                  f"altitude {r['altitude_m']:.3f} m")
            print(f"  velocity vx {r['vx_mm_s']:.4f}, vy {r['vy_mm_s']:.4f}, vz {r['vz_mm_s']:.4f} mm/s")
        for key, label in (("drone_time_s", "drone time {:.6f} s"), ("altitude_raw_mm", "ultrasound {} mm"),
                           ("magneto_heading_deg", "magneto heading {:.3f} deg"),
                           ("wind_speed_m_s", "wind {:.3f} m/s")):
            if key in r:
                print("  " + label.format(r[key]))
        opts = ", ".join(f"{o['name']}({o['tag']}):{o['size']}" for o in r["options"])
        print(f"  {len(r['options'])} options + checksum: {opts or '(none)'}")
        print(f"  checksum {r['checksum']} {'ok' if r['checksum_ok'] else 'MISMATCH'}")
    else:
        print(f"  {r['records']} PaVE records, header sizes {r['header_sizes']}, frame types {r['frame_types']}")
        print(f"  encoded {', '.join(r['encoded_size'])}, display {', '.join(r['display_size'])}")
        print(f"  first IDR at record {r['first_idr_record']}; {r['skipped_before_idr']} skipped before it")
        print(f"  {r['frames_decoded']} frames decoded at {', '.join(r['decoded_resolution']) or '-'}, "
              f"{r['decode_errors']} decode errors")
        print(f"  frame numbers {r['frame_numbers'][0]}..{r['frame_numbers'][1]}, "
              f"{r['timestamp_span_ms']} ms of drone time, {r['fps']} fps (median spacing)")
        if r["resyncs"] or r["trailing_bytes"] or r["skipped_leading_bytes"]:
            print(f"  resyncs {r['resyncs']}, leading bytes skipped {r['skipped_leading_bytes']}, "
                  f"incomplete trailing bytes {r['trailing_bytes']}")
        if r["frames_written_to"]:
            print(f"  frames written to {r['frames_written_to']}")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold inspect",
                                 description="Decode an AR.Drone 2 navdata packet file or a PaVE video capture.")
    ap.add_argument("file", type=Path)
    ap.add_argument("--json", action="store_true", help="print the result as JSON")
    ap.add_argument("--frames", type=Path, metavar="DIR", help="write decoded video frames as PNG into DIR")
    args = ap.parse_args(argv)
    try:
        result = inspect_file(args.file, args.frames)
    except DroneholdError as exc:
        print(f"dronehold inspect: error: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        _print_text(result)
    return 0

#!/usr/bin/env python3
"""Wrap real AR.Drone 2 captures (a navdata datagram file and a PaVE video stream
excerpt) into a dronehold recording, so replay and the log tools can be tried on
real drone bytes:

    python3 tools/captures_to_recording.py ../shared/data/ardrone2/navdata-full.bin \
        ../shared/data/ardrone2/video-pave64.bin real.mcap
    dronehold log info real.mcap && dronehold replay --fast real.mcap

Video records keep their bytes exactly (header + payload, as they arrived on TCP
5555) and are stamped at the frame rate from the first record; the navdata
datagram is repeated every 5 ms (full mode rate) over the video's duration,
byte for byte (so the link drops the repeats as duplicates after the first —
the honest behaviour for a capture of one packet).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dronehold import config, messages as m  # noqa: E402
from dronehold.protocol.pave import PaveFramer  # noqa: E402
from dronehold.recorder.mcapfile import RecordingWriter  # noqa: E402


def pave_records(data: bytes) -> list[bytes]:
    """The PaVE records of a capture, each exactly header + payload bytes."""
    framer = PaveFramer()
    out, offset = [], 0
    for header, payload in framer.feed(data):
        size = header.header_size + header.payload_size
        start = data.index(b"PaVE", offset)
        out.append(data[start:start + size])
        offset = start + size
    return out


def build(navdata: Path, video: Path, out: Path, fps: float = 30.0, t0: float = 1.0) -> dict:
    nav = navdata.read_bytes()
    records = pave_records(video.read_bytes())
    settings = config.Settings()
    w = RecordingWriter(out, settings, extra_metadata={"source": f"captures {navdata.name} + {video.name}"})
    duration = len(records) / fps
    n_nav = int(duration / 0.005) + 1
    events = [(t0 + i * 0.005, "navdata", nav) for i in range(n_nav)]
    events += [(t0 + 0.002 + k / fps, "video", r) for k, r in enumerate(records)]
    events.sort(key=lambda e: e[0])
    for seq, (t, channel, data) in enumerate(events):
        w.write(m.LinkBytes(t=t, seq=seq, channel=channel, data=data))
    w.close()
    return {"navdata": n_nav, "video": len(records), "duration_s": duration}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("navdata", type=Path)
    ap.add_argument("video", type=Path)
    ap.add_argument("out", type=Path)
    ap.add_argument("--fps", type=float, default=30.0)
    args = ap.parse_args()
    info = build(args.navdata, args.video, args.out, args.fps)
    print(f"wrote {args.out}: {info['navdata']} navdata, {info['video']} video records, {info['duration_s']:.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

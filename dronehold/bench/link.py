"""Link benchmark: what the protocol codecs and the link cost per packet/frame
on this machine. Prints figures (no assertions).

    python3 -m dronehold.bench.link [--shared DIR]

Measures navdata parsing (demo and the real full-mode packet), LinkCore's
per-packet cost at 200 Hz full mode, AT encoding of one send slot, PaVE framing
and H.264 decoding of the real capture, as CPU share of one core at the
real rates (200 Hz navdata, 33 AT datagrams/s, 30 fps video).
"""

from __future__ import annotations

import argparse
import logging
import struct
import sys
import time
from pathlib import Path

from dronehold.config import Settings
from dronehold.link.core import LinkCore
from dronehold.messages import Command
from dronehold.protocol import navdata as nd, pave


def _per_call_s(fn, n: int) -> float:
    t0 = time.perf_counter()
    for i in range(n):
        fn(i)
    return (time.perf_counter() - t0) / n


def _with_seq(packet: bytes, seq: int) -> bytes:
    b = bytearray(packet)
    struct.pack_into("<I", b, 8, seq)
    struct.pack_into("<I", b, len(b) - 4, nd.checksum_of(bytes(b[:-8])))
    return bytes(b)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m dronehold.bench.link", description=__doc__.split("\n")[0])
    ap.add_argument("--shared", type=Path, default=Path(__file__).resolve().parents[2].parent / "shared",
                    help="folder holding data/ardrone2 (default ../shared)")
    args = ap.parse_args(sys.argv[1:] if argv is None else argv)
    logging.getLogger("dronehold.link").setLevel(logging.CRITICAL)     # the bench's fake drone never ACKs
    data = args.shared / "data" / "ardrone2"
    if not (data / "navdata-full.bin").is_file():
        print(f"link bench: {data} has no navdata-full.bin (use --shared)", file=sys.stderr)
        return 2
    full = (data / "navdata-full.bin").read_bytes()
    video = (data / "video-pave64.bin").read_bytes()
    demo = nd.build_packet(0x400, 1, 1, [(0, nd.demo_option(0x30000, 50, 1, 2, 3, 4, 5, 6, 7))])

    parse_demo = _per_call_s(lambda i: nd.parse(demo), 5000)
    parse_full = _per_call_s(lambda i: nd.parse(full), 2000)
    packets = [_with_seq(full, i + 1) for i in range(2000)]
    core = LinkCore(Settings())
    core_full = _per_call_s(lambda i: core.on_navdata(packets[i], i * 0.005), 2000)
    core.on_message(Command(kind="move", pitch=-0.2), now=0.0)
    send = _per_call_s(lambda i: core.datagrams_due(10.0 + i * 0.03) and core.drain_outputs(), 2000)
    framing = _per_call_s(lambda i: pave.PaveFramer().feed(video), 50) / 20
    vcore = LinkCore(Settings())
    t0 = time.perf_counter()
    frames = 0
    for rep in range(5):
        vcore.video_reconnected()
        frames += sum(1 for m in vcore.on_video(video, float(rep)) if m.TYPE == "frame")
    decode = (time.perf_counter() - t0) / max(1, frames)

    rows = [
        ("navdata parse, demo packet (172 B)", parse_demo * 1e6, "us", None),
        ("navdata parse, real full packet (2120 B, 28 options)", parse_full * 1e6, "us", parse_full * 200),
        ("LinkCore.on_navdata, full packet -> Navdata", core_full * 1e6, "us", core_full * 200),
        ("LinkCore.datagrams_due (REF + PCMD) + drain", send * 1e6, "us", send / 0.03),
        ("PaVE framing per record", framing * 1e6, "us", framing * 30),
        ("LinkCore.on_video per decoded 640x360 frame", decode * 1e3, "ms", decode * 30),
    ]
    print("link benchmark (one core; share = cost x real rate)")
    for name, value, unit, share in rows:
        extra = f"   {100 * share:5.1f} % of a core" if share is not None else ""
        print(f"  {name:<55} {value:8.1f} {unit}{extra}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

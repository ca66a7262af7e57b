"""H.264 encoder of the simulated front camera, producing PaVE records like the drone's.

`VideoEncoder(fps).encode(gray, frame_number, timestamp_ms) -> bytes` takes one
640x360 uint8 frame and returns one PaVE record: the header from
`dronehold.protocol.pave.build_header` followed by the Annex-B H.264 access
unit (PyAV libx264: Baseline profile, zerolatency — one packet out per frame in,
no B-frames —, an IDR with SPS + PPS every `gop` frames, VBV-capped at 4
Mbit/s, one thread so the stream is deterministic). `force_idr()` makes the
next frame an IDR (after a video dropout). Called by `sim.core`.
"""

from __future__ import annotations

from fractions import Fraction

import av
import numpy as np

from dronehold.errors import DroneholdError
from dronehold.protocol import pave

MAX_BITRATE_KBIT_S = 4000


def nal_units(annexb: bytes) -> list[bytes]:
    """Split an Annex-B byte stream at its start codes (NAL units without start codes)."""
    out, i, n = [], 0, len(annexb)
    starts = []
    while True:
        j = annexb.find(b"\x00\x00\x01", i)
        if j < 0:
            break
        starts.append(j + 3)
        i = j + 3
    for k, s in enumerate(starts):
        end = starts[k + 1] - 3 if k + 1 < len(starts) else n
        while end > s and k + 1 < len(starts) and annexb[end - 1] == 0:
            end -= 1   # the 4-byte start code's leading zero
        out.append(annexb[s:end])
    return out


class VideoEncoder:
    def __init__(self, fps: int = 30, *, width: int = 640, height: int = 360, gop: int | None = None,
                 bitrate_kbit_s: int = 2500) -> None:
        self.width, self.height, self.fps = width, height, fps
        self.gop = gop or fps
        self._force_idr = False
        self._pts = 0
        self.stream_position = 0
        try:
            c = av.CodecContext.create("libx264", "w")
        except Exception as exc:   # PyAV raises its own error types
            raise DroneholdError(f"PyAV has no libx264 encoder: {exc}") from None
        c.width, c.height, c.pix_fmt = width, height, "yuv420p"
        c.time_base = Fraction(1, fps)
        c.framerate = Fraction(fps, 1)
        c.bit_rate = bitrate_kbit_s * 1000
        c.gop_size = self.gop
        c.options = {
            "profile": "baseline", "preset": "ultrafast", "tune": "zerolatency",
            "x264-params": (f"keyint={self.gop}:min-keyint={self.gop}:scenecut=0:repeat-headers=1:threads=1:"
                            f"vbv-maxrate={MAX_BITRATE_KBIT_S}:vbv-bufsize={MAX_BITRATE_KBIT_S // 2}"),
        }
        self._codec = c
        self._chroma = np.full((height // 2, width), 128, np.uint8)

    def force_idr(self) -> None:
        self._force_idr = True

    def encode(self, gray: np.ndarray, frame_number: int, timestamp_ms: int) -> bytes:
        if gray.shape != (self.height, self.width) or gray.dtype != np.uint8:
            raise DroneholdError(f"video frame must be uint8 {self.height}x{self.width}, got {gray.dtype} {gray.shape}")
        frame = av.VideoFrame.from_ndarray(np.vstack([gray, self._chroma]), format="yuv420p")
        frame.pts = self._pts
        self._pts += 1
        if self._force_idr:
            frame.pict_type = av.video.frame.PictureType.I
            self._force_idr = False
        packets = self._codec.encode(frame)
        payload = b"".join(bytes(p) for p in packets)
        keyframe = any(p.is_keyframe for p in packets)
        sps = pps = 0
        if keyframe:
            for nal in nal_units(payload)[:4]:
                kind = nal[0] & 0x1F if nal else 0
                if kind == 7:
                    sps = len(nal)
                elif kind == 8:
                    pps = len(nal)
        header = pave.build_header(len(payload), frame_number, timestamp_ms,
                                   pave.FRAME_IDR if keyframe else pave.FRAME_P,
                                   encoded_width=self.width, encoded_height=(self.height + 15) // 16 * 16,
                                   display_width=self.width, display_height=self.height,
                                   stream_position=self.stream_position, sps_size=min(sps, 255),
                                   pps_size=min(pps, 255))
        self.stream_position += len(payload)
        return header + payload

"""H.264 decoding of the drone's front-camera stream into grayscale images.

`LinkCore` hands every PaVE record (header + Annex-B payload) to
`H264Decoder.decode`, which returns one (360, 640) uint8 image or None. One
PaVE payload is exactly one frame, so it goes to PyAV as one `av.Packet`
without the byte-stream parser (which holds a frame back until the next start
code) and with slice threading only (frame threading adds frames of latency).

A stream joined mid-GOP starts with P frames that reference pictures we never
saw: they are skipped until the first IDR (whose payload carries SPS + PPS).
A payload the decoder rejects is counted and skipped; the next frames are
still tried (the decoder conceals errors), and `reset()` starts over at the
next IDR, e.g. after the TCP connection was replaced.

The image is the Y plane cropped to the PaVE display size (the encoded
picture is 640x368, macroblock-aligned; the visible part is 640x360).
"""

from __future__ import annotations

import logging

import av
import numpy as np

from dronehold.protocol import pave

log = logging.getLogger(__name__)

_Y_FORMATS = ("yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p", "gray", "nv12")


def _has_sps(payload: bytes) -> bool:
    """True if an Annex-B payload contains an SPS NAL unit (type 7)."""
    i = payload.find(b"\x00\x00\x01")
    while 0 <= i < len(payload) - 3:
        if payload[i + 3] & 0x1F == 7:
            return True
        i = payload.find(b"\x00\x00\x01", i + 3)
    return False


class H264Decoder:
    def __init__(self, threads: int = 1) -> None:
        self.threads = threads
        self.frames = 0                 # images produced
        self.skipped_before_idr = 0     # payloads dropped while waiting for an IDR
        self.decode_errors = 0          # payloads the decoder rejected
        self._ctx = None
        self._have_idr = False
        self.reset()

    def reset(self) -> None:
        ctx = av.CodecContext.create("h264", "r")
        ctx.thread_type = "SLICE"
        ctx.thread_count = self.threads
        self._ctx = ctx
        self._have_idr = False

    def _is_idr(self, header: pave.PaveHeader, payload: bytes) -> bool:
        if header.frame_type == pave.FRAME_IDR:
            return True
        # a PaVE header that does not say (type 0 / headers): trust the bitstream
        return header.frame_type not in (pave.FRAME_I, pave.FRAME_P) and _has_sps(payload)

    def decode(self, header: pave.PaveHeader, payload: bytes) -> np.ndarray | None:
        """One PaVE record -> a (display_height, display_width) uint8 image, or
        None when the frame is skipped or undecodable (both are counted)."""
        if not self._have_idr:
            if not self._is_idr(header, payload):
                self.skipped_before_idr += 1
                return None
            self._have_idr = True
        try:
            frames = self._ctx.decode(av.Packet(payload))
        except (av.FFmpegError, ValueError) as exc:
            self.decode_errors += 1
            log.debug("H.264 frame %d undecodable: %s", header.frame_number, exc)
            return None
        if not frames:
            self.decode_errors += 1
            return None
        frame = frames[-1]
        try:
            if frame.format.name in _Y_FORMATS:
                plane = frame.planes[0]
                y = np.frombuffer(plane, np.uint8).reshape(frame.height, plane.line_size)[:, :frame.width]
            else:
                y = frame.to_ndarray(format="gray")
        except (av.FFmpegError, ValueError) as exc:
            self.decode_errors += 1
            log.debug("H.264 frame %d: cannot convert %s: %s", header.frame_number, frame.format.name, exc)
            return None
        h = min(header.display_height or frame.height, frame.height)
        w = min(header.display_width or frame.width, frame.width)
        self.frames += 1
        return np.ascontiguousarray(y[:h, :w])

    def stats(self) -> dict:
        return {"frames": self.frames, "skipped_before_idr": self.skipped_before_idr,
                "decode_errors": self.decode_errors}

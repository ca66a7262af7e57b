"""`dronehold calibrate`: chessboard calibration of the AR.Drone 2 front camera.

Every front camera differs a little and the tracker's accuracy depends on the
calibration, above all on the strong barrel distortion. This tool finds a
chessboard (OpenCV) in images from a folder or live from the drone's video
through the link, keeps the views that add coverage (new image regions, new
board tilts), calibrates the plumb-bob model (`dronehold.camera`) and writes the
calibration file the rest of the system reads (`[camera] calib_file`,
`dronehold vo --calib`).

Checks that say what to do: no board in any image, too few views, images of
another size than the stream (640x360), and degenerate coverage (all views
fronto-parallel: the focal length is then not observable).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from dronehold import config
from dronehold.camera import Camera, calibration_toml
from dronehold.errors import DroneholdError

STREAM_SIZE = (640, 360)
MIN_VIEWS = 8
ENOUGH_VIEWS = 25
MIN_TILT_SPREAD_DEG = 15.0
COVERAGE_GRID = (8, 5)          # image cells that views should cover
_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 1e-3)


class CalibrationError(DroneholdError):
    """A calibration that cannot be made from the views given; the text says what to do."""


@dataclass
class View:
    corners: np.ndarray        # (N, 2) sub-pixel chessboard corners
    source: str                # file name or "live #k"


@dataclass
class Coverage:
    """Which image cells and which board tilts the kept views cover."""
    cells: set[tuple[int, int]] = field(default_factory=set)
    tilt_bins: set[tuple[int, int]] = field(default_factory=set)

    @staticmethod
    def of(view: View, size: tuple[int, int], board: tuple[int, int]) -> tuple[set, tuple[int, int]]:
        w, h = size
        gx, gy = COVERAGE_GRID
        cells = {(min(gx - 1, int(u / w * gx)), min(gy - 1, int(v / h * gy))) for u, v in view.corners}
        # tilt proxy: ratio of the board's opposite edge lengths in x and in y (1 = fronto-parallel)
        c = view.corners.reshape(board[1], board[0], 2)
        top, bottom = np.linalg.norm(c[0, -1] - c[0, 0]), np.linalg.norm(c[-1, -1] - c[-1, 0])
        left, right = np.linalg.norm(c[-1, 0] - c[0, 0]), np.linalg.norm(c[-1, -1] - c[0, -1])
        tx = int(np.clip(round(math.log(max(top, 1e-6) / max(bottom, 1e-6)) / 0.08), -3, 3))
        ty = int(np.clip(round(math.log(max(left, 1e-6) / max(right, 1e-6)) / 0.08), -3, 3))
        return cells, (tx, ty)

    def adds(self, view: View, size, board) -> bool:
        cells, tilt = self.of(view, size, board)
        return bool(cells - self.cells) or tilt not in self.tilt_bins

    def add(self, view: View, size, board) -> None:
        cells, tilt = self.of(view, size, board)
        self.cells |= cells
        self.tilt_bins.add(tilt)

    def fraction(self) -> float:
        return len(self.cells) / (COVERAGE_GRID[0] * COVERAGE_GRID[1])


@dataclass
class Result:
    camera: Camera
    rms_px: float
    views: int
    per_view_rms_px: list[float]
    tilt_spread_deg: float


def find_board(gray: np.ndarray, board: tuple[int, int]) -> np.ndarray | None:
    """Sub-pixel inner corners of a cols x rows chessboard, or None."""
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH + cv2.CALIB_CB_NORMALIZE_IMAGE
    ok, corners = cv2.findChessboardCorners(gray, board, flags=flags)
    if not ok:
        return None
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), _CRITERIA)
    return corners.reshape(-1, 2).astype(np.float64)


def board_points(board: tuple[int, int], square_m: float) -> np.ndarray:
    cols, rows = board
    g = np.zeros((rows * cols, 3), np.float32)
    g[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square_m
    return g


def calibrate(views: list[View], size: tuple[int, int], board: tuple[int, int], square_m: float) -> Result:
    """Plumb-bob calibration from chessboard views; raises CalibrationError with advice."""
    if len(views) < MIN_VIEWS:
        raise CalibrationError(f"only {len(views)} usable views; at least {MIN_VIEWS} are needed — "
                               f"show the board in more positions (corners and edges of the image, tilted)")
    obj = [board_points(board, square_m)] * len(views)
    img = [v.corners.astype(np.float32).reshape(-1, 1, 2) for v in views]
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None, flags=cv2.CALIB_FIX_K3)
    normals = [cv2.Rodrigues(r)[0][:, 2] for r in rvecs]
    tilts = [math.degrees(math.acos(min(1.0, abs(float(n[2]))))) for n in normals]
    spread = max(tilts) - min(tilts) if tilts else 0.0
    if max(tilts) < MIN_TILT_SPREAD_DEG:
        raise CalibrationError(
            f"degenerate coverage: every view is nearly fronto-parallel (largest board tilt {max(tilts):.1f}°); "
            f"tilt the board by 20–40° in several directions so the focal length becomes observable")
    per_view = []
    for o, i, r, t in zip(obj, img, rvecs, tvecs):
        proj, _ = cv2.projectPoints(o, r, t, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj - i) ** 2, axis=2)))))
    d = dist.ravel()
    cam = Camera(size[0], size[1], float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
                 float(d[0]), float(d[1]), float(d[2]), float(d[3]), float(d[4]) if d.size > 4 else 0.0)
    return Result(cam, float(rms), len(views), per_view, spread)


def views_from_folder(folder: Path, board: tuple[int, int], progress=print) -> tuple[list[View], tuple[int, int]]:
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm"))
    if not files:
        raise CalibrationError(f"{folder}: no images (.png/.jpg/.bmp/.pgm) in this folder")
    views, size, found = [], None, 0
    coverage = Coverage()
    for k, f in enumerate(files, 1):
        gray = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise CalibrationError(f"{f}: cannot read this image")
        this = (gray.shape[1], gray.shape[0])
        if size is None:
            size = this
            if size != STREAM_SIZE:
                progress(f"warning: images are {size[0]}x{size[1]}, the drone streams {STREAM_SIZE[0]}x{STREAM_SIZE[1]}; "
                         f"the calibration is valid for {size[0]}x{size[1]} only")
        elif this != size:
            raise CalibrationError(f"{f}: image is {this[0]}x{this[1]} but the first was {size[0]}x{size[1]}; "
                                   f"calibrate one resolution at a time")
        corners = find_board(gray, board)
        if corners is not None:
            found += 1
            v = View(corners, f.name)
            views.append(v)
            coverage.add(v, size, board)
        progress(f"[{k}/{len(files)}] {f.name}: {'board' if corners is not None else 'no board'}"
                 f"  views {len(views)}  coverage {coverage.fraction() * 100:.0f}%")
    if found == 0:
        raise CalibrationError(f"no {board[0]}x{board[1]} chessboard found in any of {len(files)} images — "
                               f"check --board (inner corners, cols x rows) and that the whole board is visible")
    return views, size


def views_live(settings: config.Settings, board: tuple[int, int], max_views: int, timeout_s: float,
               progress=print) -> tuple[list[View], tuple[int, int]]:
    """Views from the drone's live video: keeps a view only when it adds coverage."""
    from dronehold.link.core import LinkCore
    from dronehold.link.io import LinkIO
    from dronehold.messages import Frame

    io = LinkIO(settings, LinkCore(settings))
    io.start()
    views: list[View] = []
    coverage = Coverage()
    size = STREAM_SIZE
    t_end = time.monotonic() + timeout_s
    frames = 0
    last_kept = 0.0
    try:
        while time.monotonic() < t_end and len(views) < max_views:
            for msg in io.poll(0.1):
                if not isinstance(msg, Frame):
                    continue
                frames += 1
                gray = np.frombuffer(msg.image, np.uint8).reshape(msg.height, msg.width)
                size = (msg.width, msg.height)
                corners = find_board(gray, board)
                if corners is None:
                    continue
                v = View(corners, f"live #{msg.frame_number}")
                now = time.monotonic()
                if now - last_kept > 0.5 and coverage.adds(v, size, board):
                    views.append(v)
                    coverage.add(v, size, board)
                    last_kept = now
                progress(f"frames {frames}  views {len(views)}/{max_views}  coverage {coverage.fraction() * 100:.0f}%"
                         f"  tilts {len(coverage.tilt_bins)} — move the board to uncovered regions and tilt it")
    finally:
        io.stop()
    if frames == 0:
        raise CalibrationError(f"no video from the drone at {settings.drone.host}:{settings.drone.video_port} "
                               f"within {timeout_s:.0f} s — is it connected?")
    if not views:
        raise CalibrationError(f"no {board[0]}x{board[1]} chessboard seen in {frames} frames")
    return views, size


def _parse_board(text: str) -> tuple[int, int]:
    try:
        cols, rows = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError("--board is COLSxROWS of inner corners, e.g. 9x6") from None
    if cols < 3 or rows < 3:
        raise argparse.ArgumentTypeError("a board needs at least 3x3 inner corners")
    return cols, rows


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold calibrate", description=__doc__.split("\n\n")[0])
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", type=Path, help="folder of chessboard images")
    src.add_argument("--live", action="store_true", help="views from the drone's video through the link")
    ap.add_argument("--board", type=_parse_board, default=(9, 6), help="inner corners COLSxROWS (default 9x6)")
    ap.add_argument("--square", type=float, default=0.025, help="square size in metres (default 0.025)")
    ap.add_argument("--out", type=Path, default=Path("camera.toml"), help="calibration file to write")
    ap.add_argument("--views", type=int, default=ENOUGH_VIEWS, help="live: stop after this many views")
    ap.add_argument("--timeout", type=float, default=180.0, help="live: give up after this many seconds")
    ap.add_argument("--config", default=None)
    args = ap.parse_args(argv)
    say = lambda s: print(s, file=sys.stderr)  # noqa: E731 - progress goes to stderr, results to stdout
    if args.images:
        if not args.images.is_dir():
            raise CalibrationError(f"{args.images}: not a folder")
        views, size = views_from_folder(args.images, args.board, say)
    else:
        views, size = views_live(config.load(args.config), args.board, args.views, args.timeout, say)
    res = calibrate(views, size, args.board, args.square)
    args.out.write_text(calibration_toml(res.camera, rms_px=round(res.rms_px, 4), views=res.views))
    c = res.camera
    print(f"calibrated from {res.views} views: RMS {res.rms_px:.3f} px, tilt spread {res.tilt_spread_deg:.0f}°")
    print(f"fx {c.fx:.2f} fy {c.fy:.2f} cx {c.cx:.2f} cy {c.cy:.2f}  k1 {c.k1:.5f} k2 {c.k2:.5f} p1 {c.p1:.5f} p2 {c.p2:.5f}")
    print(f"wrote {args.out}; use it with `[camera] calib_file = \"{args.out.resolve()}\"` in your dronehold.toml")
    if res.rms_px > 1.0:
        print("warning: RMS above 1 px — blurred or badly detected views; retake them in better light", file=sys.stderr)
    return 0

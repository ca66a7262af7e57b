"""`dronehold vo`: the tracker and the mapper run offline on a folder of images.

    dronehold vo --images DIR --calib FILE [--times FILE] [--fps 30] --out TRAJ.txt [--gt GT.txt]

The images (png, jpg, pgm, bmp, tif; sorted by file name) are fed as `Frame`
messages to the tracker engineer's `TrackerStage`; its `Keyframe`s go to a
`MapperStage` and the mapper's `MapUpdate`s back to the tracker, in-process and
in order (`run_vo`), exactly as the two stages talk in the daemon but with no
sockets and no clock: the frame times are the `--times` file's (one time per
line in image order, or TUM-style "time filename" lines) or index / fps.

Initialisation is automatic: an "init_map" request goes to both stages before
the first frame (the tracker takes it as keyframe 1, then sends the second init
keyframe when the parallax is enough, `[mapper] auto_init`); when the mapper
reports a failed initialisation (too little parallax, ...) the request is
repeated on the next frame. When tracking stays lost for REINIT_LOST_S of footage
(the relocaliser did not find the map again), the map is dropped and a new one
initialised the same way; the output says so, and since each map has its own
frame and scale, the poses of each map are also written to OUT.map0.txt, ...

Output: the camera trajectory in TUM format, one line per frame with a pose
(tracking not lost): `t tx ty tz qx qy qz qw`, camera-to-world (the map frame;
offline there is no EKF, so the world anchor is the identity), plus tracking
statistics on stdout and progress on stderr. With `--gt` (a TUM file of true
camera poses) it prints the ATE after Sim(3) alignment (`mapper.align`).

Calibration: `dronehold.camera.load_calibration`. `flip_y = true` in the file
means the images are stored upside down with respect to the calibration: each
image is flipped vertically before use. A negative fy means the same storage
convention expressed in the intrinsics: the image is flipped and the camera
becomes fy = |fy|, cy = height - 1 - cy (the camera frame, hence the poses,
stay OpenCV's).
"""

from __future__ import annotations

import argparse
import math
import sys
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterable, Iterator

import cv2
import numpy as np

from dronehold.camera import Camera, load_calibration
from dronehold.config import Settings
from dronehold.errors import ConfigError, DroneholdError
from dronehold.frames import WorldFromMap
from dronehold.geometry import quat_from_R
from dronehold.mapper.align import path_length, umeyama_sim3
from dronehold.mapper.stage import MapperStage
from dronehold.messages import Event, Frame, Keyframe, MapUpdate, Message, OperatorRequest, VisualPose
from dronehold.progress import Progress
from dronehold.tracker.stage import TrackerStage

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".pgm", ".ppm", ".bmp", ".tif", ".tiff")


@dataclass
class VoResult:
    times: list[float] = field(default_factory=list)          # frames with a pose
    T_world_from_cam: list[np.ndarray] = field(default_factory=list)
    frame_index: list[int] = field(default_factory=list)
    frames: int = 0
    before_map: int = 0                                       # frames before the first map (not tracked)
    good: int = 0
    bad: int = 0
    lost: int = 0
    keyframes: int = 0
    points: int = 0
    init_attempts: int = 0
    init_frame: int = -1                                      # first frame with a map
    relocalisations: int = 0                                  # lost -> tracked again against the same map
    reinit_frames: list[int] = field(default_factory=list)    # frames where a long loss started a new map
    map_index: list[int] = field(default_factory=list)        # per pose: 0 for the first map, 1 after the first re-init, ...
    events: list[Event] = field(default_factory=list)

    def segments(self) -> list[np.ndarray]:
        """Pose indices of each map (each its own frame and scale), in map order."""
        idx = np.asarray(self.map_index, np.int64)
        return [np.flatnonzero(idx == k) for k in range(len(self.reinit_frames) + 1)]


# ----------------------------------------------------------------------------- inputs

def load_vo_camera(path: str | Path) -> tuple[Camera, bool]:
    """The calibration as a camera for upright images, and whether to flip images."""
    cam = load_calibration(path)
    try:
        flip = bool(tomllib.loads(Path(path).read_text(encoding="utf-8"))["camera"].get("flip_y", False))
    except (OSError, tomllib.TOMLDecodeError, KeyError) as exc:
        raise ConfigError(f"{path}: cannot read calibration: {exc}") from None
    if cam.fy < 0:
        cam = replace(cam, fy=-cam.fy, cy=cam.height - 1 - cam.cy)
        flip = not flip
    return cam, flip


def list_images(folder: str | Path) -> list[Path]:
    d = Path(folder)
    if not d.is_dir():
        raise DroneholdError(f"{d}: not a folder")
    files = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
    if not files:
        raise DroneholdError(f"{d}: no images ({', '.join(IMAGE_SUFFIXES)}) in the folder")
    return files


def read_times(path: str | Path, files: list[Path]) -> list[float]:
    """Frame times: one number per line (image order) or "time filename" lines (TUM)."""
    p = Path(path)
    try:
        lines = [ln.split() for ln in p.read_text(encoding="utf-8").splitlines()]
    except OSError as exc:
        raise DroneholdError(f"{p}: cannot read times: {exc}") from None
    lines = [ln for ln in lines if ln and not ln[0].startswith("#")]
    try:
        if lines and len(lines[0]) >= 2:
            by_name = {Path(ln[1]).name: float(ln[0]) for ln in lines}
            missing = [f.name for f in files if f.name not in by_name]
            if missing:
                raise DroneholdError(f"{p}: no time for image {missing[0]}")
            times = [by_name[f.name] for f in files]
        else:
            times = [float(ln[0]) for ln in lines]
    except ValueError as exc:
        raise DroneholdError(f"{p}: bad time value: {exc}") from None
    if len(times) != len(files):
        raise DroneholdError(f"{p}: {len(times)} times for {len(files)} images")
    if any(b <= a for a, b in zip(times, times[1:])):
        raise DroneholdError(f"{p}: times must increase")
    return times


def iter_images(files: list[Path], camera: Camera, flip: bool) -> Iterator[np.ndarray]:
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DroneholdError(f"{f}: cannot read the image")
        if img.shape != (camera.height, camera.width):
            raise DroneholdError(f"{f}: image is {img.shape[1]}x{img.shape[0]}, the calibration is "
                                 f"{camera.width}x{camera.height}")
        yield np.ascontiguousarray(img[::-1]) if flip else img


def read_tum(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(times (N,), positions (N,3)) of a TUM trajectory file."""
    p = Path(path)
    try:
        rows = [ln.split() for ln in p.read_text(encoding="utf-8").splitlines() if ln.strip() and not ln.startswith("#")]
        data = np.array([[float(v) for v in r[:8]] for r in rows])
    except (OSError, ValueError) as exc:
        raise DroneholdError(f"{p}: not a TUM trajectory: {exc}") from None
    if data.ndim != 2 or data.shape[1] != 8:
        raise DroneholdError(f"{p}: a TUM trajectory has 8 numbers per line")
    return data[:, 0], data[:, 1:4]


def write_tum(path: str | Path, times: list[float], poses: list[np.ndarray]) -> None:
    lines = ["# t tx ty tz qx qy qz qw (camera-to-world, dronehold vo)"]
    for t, T in zip(times, poses):
        q = quat_from_R(T[:3, :3])
        lines.append(f"{t:.6f} " + " ".join(f"{v:.6f}" for v in (*T[:3, 3], *q)))
    try:
        Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")
    except OSError as exc:
        raise DroneholdError(f"{path}: cannot write the trajectory: {exc}") from None


# ----------------------------------------------------------------------------- pipeline

# events after which the stages wait for a new "init_map" request
INIT_RESTART_EVENTS = ("init_failed", "init_lost", "init_timeout")


def settings_for_camera(settings: Settings, camera: Camera) -> Settings:
    """Settings whose [camera] keys are this camera (both stages build it from them)."""
    keys = {k: float(getattr(camera, k)) for k in ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")}
    return settings.replace(camera={**keys, "width": camera.width, "height": camera.height, "calib_file": ""})


# lost for this long (footage time) with a map that relocalisation cannot find again: start a new map
REINIT_LOST_S = 3.0


def run_vo(images: Iterable[np.ndarray], times: list[float], camera: Camera, settings: Settings | None = None,
           progress: Callable[[int, VoResult], None] | None = None, ba_slices_per_frame: int = 1,
           reinit_lost_s: float = REINIT_LOST_S) -> VoResult:
    """Track and map an image sequence in-process; the trajectory of the frames with a pose.
    When tracking stays lost for `reinit_lost_s` of footage the map is dropped and a new one
    initialised (`VoResult.reinit_frames`; the poses after it are in the new map's frame)."""
    settings = settings_for_camera(settings or Settings(), camera)
    tracker = TrackerStage(settings, camera)
    mapper = MapperStage(settings, camera)
    res = VoResult()
    anchor = None
    queue: list[Message] = []

    def route(msgs: list[Message], t: float) -> None:
        nonlocal anchor
        queue.extend(msgs)
        while queue:
            m = queue.pop(0)
            if isinstance(m, Keyframe):
                queue.extend(mapper.handle(m))
            elif isinstance(m, MapUpdate):
                if m.world_from_map:
                    anchor = WorldFromMap.from_list(list(m.world_from_map))
                queue.extend(tracker.handle(m))
            elif isinstance(m, Event):
                res.events.append(m)
                # each stage follows the other's initialisation events
                if m.source == mapper.name:
                    queue.extend(tracker.handle(m))
                elif m.source == tracker.name:
                    queue.extend(mapper.handle(m))
            elif isinstance(m, VisualPose):
                pending_poses.append(m)

    def request_init(t: float) -> None:
        res.init_attempts += 1
        req = OperatorRequest(t=t, request_id=f"vo-init-{res.init_attempts}", client="vo", action="init_map")
        route(mapper.handle(req), t)
        route(tracker.handle(req), t)

    pending_poses: list[VisualPose] = []
    failures_seen = 0
    lost_since: float | None = None       # footage time of the first lost frame since the map last tracked
    for i, (img, t) in enumerate(zip(images, times)):
        failures = sum(1 for e in res.events if e.name in INIT_RESTART_EVENTS)
        frame = Frame(t=t, t_arrival=t, seq=i + 1, frame_number=i, width=img.shape[1], height=img.shape[0],
                      image=np.ascontiguousarray(img).tobytes())
        # automatic initialisation: ask at the start and again after each failure
        if i == 0 or (failures > failures_seen and not mapper.maker.initialised):
            failures_seen = failures
            request_init(t)
        elif lost_since is not None and t - lost_since >= reinit_lost_s and mapper.maker.initialised:
            # relocalisation has not found the map again: a new map (its own frame and scale)
            res.reinit_frames.append(i)
            lost_since = None
            res.events.append(Event(t=t, seq=0, source="vo", kind="info", name="vo_reinit",
                                    text=f"lost for {reinit_lost_s:g} s at frame {i}: started a new map"))
            request_init(t)
        route(tracker.handle(frame), t)
        route(tracker.tick(t), t)
        for _ in range(ba_slices_per_frame):
            route(mapper.tick(t), t)
        res.frames += 1
        for vp in pending_poses:
            q = vp.quality
            if vp.map_points == 0:
                res.before_map += 1
                continue
            res.good += q == "good"
            res.bad += q == "bad"
            res.lost += q == "lost"
            if q == "lost":
                lost_since = vp.t if lost_since is None else lost_since
            else:
                lost_since = None
            if q != "lost" and len(vp.T_map_from_cam) == 16 and mapper.maker.initialised:
                T = np.asarray(vp.T_map_from_cam, float).reshape(4, 4)
                T_w = anchor.world_from_map_pose(T) if anchor is not None else T
                res.times.append(vp.t)
                res.T_world_from_cam.append(T_w)
                res.frame_index.append(vp.frame_number)
                res.map_index.append(len(res.reinit_frames))
                if res.init_frame < 0:
                    res.init_frame = vp.frame_number
        pending_poses.clear()
        res.keyframes = len(mapper.maker.map.keyframes) if mapper.maker.map else 0
        if progress is not None:
            progress(i, res)
    m = mapper.maker.map
    res.points = len(m.points) if m else 0
    res.relocalisations = tracker.counts["relocalised"]
    return res


def ate(res: VoResult, gt_times: np.ndarray, gt_xyz: np.ndarray, max_dt_s: float = 0.02,
        poses: np.ndarray | None = None) -> tuple[float, float, int]:
    """(ATE RMSE after Sim(3) alignment, ground-truth path length over the matched frames, matched
    frames) of the poses with these indices (default: all; one map's at a time after a re-init)."""
    sel = np.arange(len(res.times)) if poses is None else np.asarray(poses, np.int64)
    if len(sel) == 0:
        raise DroneholdError("no tracked frames to compare")
    est, gt = [], []
    for t, T in ((res.times[k], res.T_world_from_cam[k]) for k in sel):
        k = int(np.argmin(np.abs(gt_times - t)))
        if abs(gt_times[k] - t) <= max_dt_s:
            est.append(T[:3, 3])
            gt.append(gt_xyz[k])
    if len(est) < 3:
        raise DroneholdError(f"only {len(est)} frames match the ground truth in time")
    E, G = np.array(est), np.array(gt)
    s, R, t = umeyama_sim3(E, G)
    err = np.linalg.norm(s * E @ R.T + t - G, axis=1)
    return float(np.sqrt(np.mean(err ** 2))), path_length(G), len(est)


# ----------------------------------------------------------------------------- command

def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="dronehold vo", description=__doc__.splitlines()[0])
    ap.add_argument("--images", required=True, help="folder of images (sorted by name)")
    ap.add_argument("--calib", required=True, help="calibration file ([camera] table, see dronehold.camera)")
    ap.add_argument("--times", help="frame times: one per line, or TUM-style 'time filename' lines")
    ap.add_argument("--fps", type=float, default=30.0, help="frame rate when --times is not given (default 30)")
    ap.add_argument("--out", required=True, help="trajectory to write (TUM format, camera-to-world)")
    ap.add_argument("--gt", help="optional ground-truth TUM trajectory: print the ATE after Sim(3) alignment")
    ap.add_argument("--config", help="dronehold configuration file (tracker and mapper settings)")
    ap.add_argument("--quiet", action="store_true", help="no progress lines")
    args = ap.parse_args(argv)
    if args.fps <= 0:
        raise DroneholdError("--fps must be positive")
    from dronehold import config as config_mod

    settings = config_mod.load(args.config) if args.config else Settings()
    camera, flip = load_vo_camera(args.calib)
    files = list_images(args.images)
    times = read_times(args.times, files) if args.times else [i / args.fps for i in range(len(files))]
    gt = read_tum(args.gt) if args.gt else None

    bar = Progress("vo", enabled=not args.quiet)

    def progress(i: int, r: VoResult) -> None:
        bar.update((i + 1) / max(len(files), 1), f"frame {i + 1}/{len(files)}: before map {r.before_map}, "
                   f"good {r.good}, bad {r.bad}, lost {r.lost}, keyframes {r.keyframes}")

    with bar:
        res = run_vo(iter_images(files, camera, flip), times, camera, settings, progress)
    segments = res.segments()
    write_tum(args.out, res.times, res.T_world_from_cam)
    if len(segments) > 1:
        # each map has its own frame and scale: one file per map for a Sim(3)-aligned score each
        stem = Path(args.out)
        for k, seg in enumerate(segments):
            write_tum(stem.with_suffix(f".map{k}{stem.suffix}"), [res.times[j] for j in seg],
                      [res.T_world_from_cam[j] for j in seg])
    t_first = f", {times[res.init_frame] - times[0]:.2f} s into the footage" if res.init_frame >= 0 else ""
    print(f"frames {res.frames}: {res.before_map} before the map was initialised (first pose at frame "
          f"{res.init_frame}{t_first}, {res.init_attempts} initialisation attempts), then tracked good {res.good}, "
          f"bad {res.bad}, lost {res.lost}; relocalisations {res.relocalisations}, re-initialisations "
          f"{len(res.reinit_frames)}; poses written {len(res.times)} to {args.out}")
    print(f"map: {res.keyframes} keyframes, {res.points} points")
    for e in res.events:
        if e.name in INIT_RESTART_EVENTS or e.name == "vo_reinit":
            print(f"  {e.text}")
    if len(segments) > 1:
        print(f"  {len(segments)} maps, each in its own frame and scale: also written as "
              f"{Path(args.out).with_suffix('.mapN' + Path(args.out).suffix).name} (score each on its own)")
    if gt is not None:
        for k, seg in enumerate(segments if len(segments) > 1 else [None]):
            if seg is not None and len(seg) < 3:
                continue
            rmse, length, n = ate(res, *gt, poses=seg)
            pct = 100.0 * rmse / length if length > 0 else math.nan
            which = f"map {k}: " if seg is not None else ""
            print(f"ATE after Sim(3) alignment: {which}{rmse * 100:.2f} cm RMSE over {n} frames, path {length:.2f} m ({pct:.2f} %)")
    if not res.times:
        print("dronehold vo: no poses: the map was never initialised (the camera must translate, about 10 cm "
              "sideways for a scene 2-3 m away, early in the sequence)", file=sys.stderr)
        return 1
    return 0

"""Saving and loading a map (`[mapper] map_file`): one numpy .npz archive.

`MapperStage` loads the file at start (when it exists) and saves to it at
shutdown, so a daemon restart keeps the map; `dronehold vo` could do the same.
The archive holds plain arrays only (no pickles): keyframe ids, poses, times,
frame numbers and images; point ids, positions, source keyframe, level and
patch position; observations as (point id, keyframe id, u, v, level) rows; the
world anchor and the map id. Pyramids and corners are rebuilt on load.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from dronehold.camera import Camera
from dronehold.errors import DroneholdError
from dronehold.frames import WorldFromMap
from dronehold.mapper.map import Map

FORMAT_VERSION = 1


def map_arrays(m: Map, world_from_map: WorldFromMap, images: bool = True) -> dict[str, np.ndarray]:
    """The map as the archive's plain arrays (`images` False: without the keyframe
    images, which the mapper's checkpoint writes once per keyframe instead)."""
    kfs = [m.keyframes[k] for k in sorted(m.keyframes)]
    if not kfs:
        raise DroneholdError("cannot save an empty map")
    pids = sorted(m.points)
    obs = [(pid, kid, *ob.uv, ob.level) for pid in pids for kid, ob in m.points[pid].obs.items()]
    arrays = dict(
        format_version=np.array(FORMAT_VERSION),
        map_id=np.array(m.map_id),
        camera_size=np.array([m.camera.width, m.camera.height]),
        kf_ids=np.array([k.id for k in kfs], np.int64),
        kf_T_map_from_cam=np.array([k.T_map_from_cam for k in kfs]),
        kf_t=np.array([k.t for k in kfs]),
        kf_frame=np.array([k.frame_number for k in kfs], np.int64),
        kf_images=np.array([k.image for k in kfs], np.uint8),
        point_ids=np.array(pids, np.int64),
        point_xyz=np.array([m.points[i].xyz for i in pids]).reshape(-1, 3),
        point_source=np.array([m.points[i].source_kf for i in pids], np.int64),
        point_level=np.array([m.points[i].level for i in pids], np.int64),
        point_uv=np.array([m.points[i].uv for i in pids]).reshape(-1, 2),
        obs=np.array(obs, float).reshape(-1, 5),
        world_from_map=np.array(world_from_map.to_list()),
    )
    if not images:
        del arrays["kf_images"]
    return arrays


def write_arrays(path: Path, arrays: dict[str, np.ndarray], compressed: bool = True) -> None:
    """One .npz written atomically (a temporary file renamed over the old one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    try:
        (np.savez_compressed if compressed else np.savez)(tmp, **arrays)
        os.replace(tmp, path)
    except OSError as exc:
        raise DroneholdError(f"{path}: cannot save the map: {exc}") from None


def save_map(path: str | Path, m: Map, world_from_map: WorldFromMap) -> None:
    """Write `m` to `path` atomically."""
    write_arrays(Path(path), map_arrays(m, world_from_map))


def read_arrays(path: str | Path) -> dict[str, np.ndarray]:
    p = Path(path)
    try:
        with np.load(p, allow_pickle=False) as z:
            return {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise DroneholdError(f"{p}: map file not found") from None
    except (OSError, ValueError) as exc:
        raise DroneholdError(f"{p}: not a dronehold map file: {exc}") from None


def load_map(path: str | Path, camera: Camera, levels: int, fast_thresholds: tuple[int, ...]) -> tuple[Map, WorldFromMap]:
    """Read a map written by `save_map`; errors name the file and what is wrong."""
    return map_from_arrays(Path(path), read_arrays(path), camera, levels, fast_thresholds)


def map_from_arrays(p: Path, d: dict[str, np.ndarray], camera: Camera, levels: int,
                    fast_thresholds: tuple[int, ...]) -> tuple[Map, WorldFromMap]:
    """The map of `map_arrays` (with "kf_images"); `p` names the source in errors."""
    try:
        if int(d["format_version"]) != FORMAT_VERSION:
            raise DroneholdError(f"{p}: map format {int(d['format_version'])} is not {FORMAT_VERSION}")
        w, h = (int(v) for v in d["camera_size"])
        if (w, h) != (camera.width, camera.height):
            raise DroneholdError(f"{p}: map was made with {w}x{h} images, the camera is {camera.width}x{camera.height}")
        m = Map(camera, int(d["map_id"]), levels, fast_thresholds)
        for i, kid in enumerate(d["kf_ids"]):
            m.add_keyframe(d["kf_images"][i], d["kf_T_map_from_cam"][i], float(d["kf_t"][i]), int(d["kf_frame"][i]), int(kid))
        for i, pid in enumerate(d["point_ids"]):
            m.add_point(d["point_xyz"][i], int(d["point_source"][i]), int(d["point_level"][i]), d["point_uv"][i], int(pid))
        obs = np.asarray(d["obs"], float).reshape(-1, 5)
        xy = camera.unproject(obs[:, 2:4])[:, :2] if len(obs) else np.zeros((0, 2))   # all at once: it iterates
        for (pid, kid, u, v, lv), xy_k in zip(obs, xy):
            m.add_observation(int(pid), int(kid), np.array([u, v]), int(lv), xy_k)
        anchor = WorldFromMap.from_list([float(v) for v in d["world_from_map"]])
    except KeyError as exc:
        raise DroneholdError(f"{p}: map file lacks {exc}") from None
    return m, anchor

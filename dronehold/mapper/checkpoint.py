"""The mapper's checkpoint: the map as it grows, so a restarted mapper resumes it.

Written by `MapperStage` into `[runtime] checkpoint_dir`/mapper (the daemon
sets that folder and empties it at its start: a checkpoint serves restarts
within one daemon run, `[mapper] map_file` serves the next run). Cheap as the
map grows: a keyframe's image never changes, so each is written once
(`kf-<id>.npy`, ~230 kB at 640x360); everything else (poses, points,
observations, anchor, map id and the delta version) is one uncompressed .npz
(`map.npz`, the arrays of `mapfile.map_arrays`), replaced atomically at most
every CHECKPOINT_PERIOD_S and only when the map changed. Bounded: at most
`[mapper] max_keyframes` images plus that archive; a new map (re-initialised)
removes the old one's files.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from dronehold.camera import Camera
from dronehold.errors import DroneholdError
from dronehold.frames import WorldFromMap
from dronehold.mapper.map import Map
from dronehold.mapper.mapfile import map_arrays, map_from_arrays, read_arrays, write_arrays

CHECKPOINT_PERIOD_S = 2.0


class MapCheckpoint:
    def __init__(self, folder: str | Path) -> None:
        self.folder = Path(folder)
        self.archive = self.folder / "map.npz"
        self._images_written: set[tuple[int, int]] = set()      # (map_id, keyframe id)
        self._map_id: int | None = None
        self.last_write_t: float | None = None
        self.writes = 0

    def _image_path(self, kf_id: int) -> Path:
        return self.folder / f"kf-{kf_id}.npy"

    def due(self, now: float) -> bool:
        return self.last_write_t is None or now - self.last_write_t >= CHECKPOINT_PERIOD_S

    def write(self, m: Map, anchor: WorldFromMap, version: int, now: float) -> None:
        """The map now (DroneholdError when the folder cannot be written)."""
        if m.map_id != self._map_id:
            self.clear()                       # a new map: the old one's images go
            self._map_id = m.map_id
        self.folder.mkdir(parents=True, exist_ok=True)
        try:
            for k, kf in m.keyframes.items():
                if (m.map_id, k) not in self._images_written:
                    np.save(self._image_path(k), kf.image, allow_pickle=False)
                    self._images_written.add((m.map_id, k))
        except OSError as exc:
            raise DroneholdError(f"{self.folder}: cannot write the map checkpoint: {exc.strerror}") from None
        arrays = map_arrays(m, anchor, images=False)
        arrays["version"] = np.array(version)
        write_arrays(self.archive, arrays, compressed=False)
        self.last_write_t = now
        self.writes += 1

    def load(self, camera: Camera, levels: int, fast_thresholds: tuple[int, ...]) -> tuple[Map, WorldFromMap, int] | None:
        """(map, anchor, version) of the newest checkpoint, None when there is none."""
        if not self.archive.exists():
            return None
        d = read_arrays(self.archive)
        try:
            d["kf_images"] = [np.load(self._image_path(int(k)), allow_pickle=False) for k in d["kf_ids"]]
        except (OSError, ValueError) as exc:
            raise DroneholdError(f"{self.folder}: a keyframe image of the checkpoint is missing: {exc}") from None
        m, anchor = map_from_arrays(self.archive, d, camera, levels, fast_thresholds)
        self._map_id = m.map_id
        self._images_written = {(m.map_id, int(k)) for k in d["kf_ids"]}
        return m, anchor, int(d.get("version", 0))

    def clear(self) -> None:
        shutil.rmtree(self.folder, ignore_errors=True)
        self._images_written.clear()
        self._map_id = None

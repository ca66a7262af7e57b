"""MapperStage: the mapper process — keyframes in, map deltas and events out.

Inputs: `Keyframe` (from the tracker), `State` (from the EKF, kept for a few
seconds to anchor a new map to the world), `OperatorRequest` ("init_map" drops
the current map), `Event` (only the tracker's "init_lost"/"init_timeout": the held
first init keyframe is then dropped). Outputs: `MapUpdate` (to the tracker's map replica) and
`Event`s. All mapping logic is in `MapMaker`; this class only translates
messages, keeps the initialisation handshake and slices the idle work over
`tick()` calls: global bundle adjustment (one bounded slice per tick, at most
`[mapper] ba_slice_units` work units, ~20 ms of CPU: see `mapper/ba.py`; a
keyframe handed in between ticks drops it unapplied, is added at once, and the
global BA starts again on a later tick), else one data-association refinement
step (at most `mapper.REFINE_MAX_POINTS` points) per tick.

Initialisation: the first "init" keyframe is held; the second one runs the
two-view initialisation. Success: `MapUpdate(reset=True)` with the whole map and
an info Event "map initialised with N points"; failure: an error Event with the
reason (too little parallax, ...) and both init keyframes are dropped, so the
tracker starts over. An "init_map" request drops an existing map (unless that map
is younger than `INIT_REQUEST_GRACE_S`: the request that made the second init
keyframe may arrive after it).

World anchor: map frame = keyframe 1's camera frame; `world_from_map` is the EKF's
camera pose at keyframe 1's capture time (`geometry.T_world_from_cam` of the
nearest State), identity when no State is known at all (offline `dronehold vo`).
The States near keyframe 1 are kept while it is held: the second init keyframe
may come many seconds later (the operator, or the parallax rule, decides when),
longer than the rolling State history. When States are known but none is near
keyframe 1 the map goes out without an anchor (`world_from_map` empty) and the
EKF anchors it at its own pose: an identity anchor would put the map's camera
at the world origin, looking up, and the filter would jump there.

Map file: with `[mapper] map_file` set, an existing file is loaded at start (sent
as a reset on the first tick) and the map is saved on `close()`.
"""

from __future__ import annotations

import math
from collections import deque
from pathlib import Path

import numpy as np

from dronehold.camera import Camera, camera_from_settings_or_file
from dronehold.config import Settings, resolve_path
from dronehold.errors import DroneholdError
from dronehold.frames import WorldFromMap, camera_pose_of
from dronehold.mapper.mapfile import load_map, save_map
from dronehold.mapper.mapper import Delta, MapMaker
from dronehold.vision.twoview import InitError
from dronehold.messages import Event, Keyframe, MapUpdate, Message, OperatorRequest, State
from dronehold.stage import Stage
from dronehold.vision.pyramid import as_gray_image

STATE_HISTORY_S = 5.0           # how much EKF history to keep for anchoring
STATE_MATCH_S = 0.5             # a State further than this from keyframe 1 is not used
INIT_REQUEST_GRACE_S = 1.0
EKF_BASELINE_RANGE = (0.5, 4.0)  # the EKF's init baseline is used within this x the assumed one
# tracker events after which a held first init keyframe is stale
TRACKER_INIT_ABANDONED = ("init_lost", "init_timeout")


def pose16(T: np.ndarray) -> list[float]:
    return [float(v) for v in np.asarray(T, float).reshape(16)]


def pose_from16(v: list[float]) -> np.ndarray:
    if len(v) != 16:
        raise DroneholdError(f"a pose needs 16 numbers, got {len(v)}")
    T = np.asarray(v, float).reshape(4, 4)
    if not np.all(np.isfinite(T)):
        raise DroneholdError("pose contains non-finite numbers")
    return T


class MapperStage(Stage):
    name = "mapper"
    inputs = (Keyframe, State, OperatorRequest, Event)
    tick_hz = 20.0

    def __init__(self, settings: Settings, camera: Camera | None = None) -> None:
        super().__init__(settings)
        self.camera = camera or camera_from_settings_or_file(settings)
        self.maker = MapMaker(self.camera, settings)
        self.states: deque[State] = deque()
        self.pending_init: Keyframe | None = None
        self.init_states: list[State] = []   # States within STATE_MATCH_S of the held init keyframe
        self.world_from_map: WorldFromMap | None = WorldFromMap()
        self.map_created_t = -math.inf
        self.version = 0
        self.seq = 0
        self.counts = {"keyframes_in": 0, "init_failures": 0, "keyframes_rejected": 0, "global_ba_runs": 0,
                       "refined_observations": 0, "unanchored_maps": 0}
        self.last_ba_rms_px = 0.0
        self.last_keyframe_ms: dict = {}     # CPU ms by step of the last keyframe insertion
        self._send_reset = False
        self.map_path: Path | None = None
        if settings.mapper.map_file:
            self.map_path = resolve_path(settings, settings.mapper.map_file)
            if self.map_path.exists():
                m, anchor = load_map(self.map_path, self.camera, settings.tracker.levels, tuple(settings.tracker.fast_thresholds))
                self.maker.map, self.maker.map_id = m, m.map_id
                self.world_from_map = anchor
                self._send_reset = True

    # ------------------------------------------------------------------ messages
    def _next_seq(self) -> int:
        self.seq += 1
        return self.seq

    def _event(self, t: float, kind: str, name: str, text: str, severity: str = "info") -> Event:
        return Event(t=t, seq=self._next_seq(), source=self.name, kind=kind, name=name, text=text, severity=severity)

    def _update(self, t: float, d: Delta) -> MapUpdate:
        m = self.maker.map
        assert m is not None
        self.version += 1
        if d.reset:
            kf_ids = sorted(m.keyframes)
            point_ids = sorted(m.points)
            poses: list[dict] = []
            removed: list[int] = []
        else:
            kf_ids = [k for k in d.new_keyframes if k in m.keyframes]
            point_ids = sorted(p for p in d.changed_points if p in m.points)
            poses = [{"id": k, "T_map_from_cam": pose16(m.keyframes[k].T_map_from_cam)}
                     for k in sorted(d.moved_keyframes) if k in m.keyframes and k not in kf_ids]
            removed = sorted(p for p in d.removed_points if p not in m.points)
        records = []
        for k in kf_ids:
            kf = m.keyframes[k]
            records.append({"id": k, "T_map_from_cam": pose16(kf.T_map_from_cam), "width": int(kf.image.shape[1]),
                            "height": int(kf.image.shape[0]), "image": kf.image.tobytes()})
        ids, xyz, src, lv, uv = m.point_arrays(point_ids)
        return MapUpdate(t=t, seq=self._next_seq(), map_id=m.map_id, version=self.version, reset=d.reset,
                         keyframes=records, keyframe_poses=poses, point_ids=ids.tolist(), point_xyz=xyz.reshape(-1).tolist(),
                         point_keyframe=src.tolist(), point_level=lv.tolist(), point_uv=uv.reshape(-1).tolist(),
                         removed_point_ids=removed,
                         world_from_map=self.world_from_map.to_list() if self.world_from_map is not None else [])

    # ------------------------------------------------------------------ handle
    def handle(self, msg: Message) -> list[Message]:
        if isinstance(msg, State):
            self.states.append(msg)
            while self.states and self.states[0].t < msg.t - STATE_HISTORY_S:
                self.states.popleft()
            if self.pending_init is not None and abs(msg.t - self.pending_init.t) <= STATE_MATCH_S:
                self.init_states.append(msg)     # late or out-of-order States around keyframe 1
            return []
        if isinstance(msg, OperatorRequest):
            if msg.action == "init_map" and self.maker.initialised and msg.t - self.map_created_t > INIT_REQUEST_GRACE_S:
                self.maker.reset()
                self.pending_init = None
                return [self._event(msg.t, "info", "map_reset", "map dropped for re-initialisation")]
            return []
        if isinstance(msg, Keyframe):
            return self._keyframe(msg)
        if isinstance(msg, Event):
            # the tracker abandoned an initialisation: its next init keyframe is a first one
            if msg.source == "tracker" and msg.name in TRACKER_INIT_ABANDONED and self.pending_init is not None:
                self.pending_init = None
                self.init_states = []
            return []
        return []

    def _image(self, kf: Keyframe) -> np.ndarray:
        img = as_gray_image(kf.image, kf.width, kf.height)
        if (kf.width, kf.height) != (self.camera.width, self.camera.height):
            raise DroneholdError(f"keyframe is {kf.width}x{kf.height}, the camera calibration is "
                                 f"{self.camera.width}x{self.camera.height}")
        return img

    def _keyframe(self, kf: Keyframe) -> list[Message]:
        self.counts["keyframes_in"] += 1
        img = self._image(kf)
        if kf.reason == "init":
            if self.pending_init is None or self.maker.initialised:
                out: list[Message] = []
                if self.maker.initialised:
                    # the tracker started a new initialisation: the old map goes
                    self.maker.reset()
                    out.append(self._event(kf.t, "info", "map_reset", "map dropped for re-initialisation"))
                self.pending_init = kf
                self.init_states = [s for s in self.states if abs(s.t - kf.t) <= STATE_MATCH_S]
                out.append(self._event(kf.t, "info", "init_keyframe", "first init keyframe taken: move the camera "
                                       f"~{self.settings.mapper.init_baseline_m * 100:.0f} cm sideways and take the second"))
                return out
            first, self.pending_init = self.pending_init, None
            try:
                poses = self._ekf_camera_poses(first.t, kf.t)
                rep = self.maker.initialise(self._image(first), img, first.t, kf.t, first.frame_number, kf.frame_number,
                                            baseline_m=self._ekf_baseline(poses),
                                            R21_prior=None if poses is None else poses[1][:3, :3].T @ poses[0][:3, :3])
            except InitError as exc:
                self.counts["init_failures"] += 1
                return [self._event(kf.t, "error", "init_failed", f"map initialisation failed: {exc}", "warning")]
            self.world_from_map = self._anchor(first.t)
            self.init_states = []
            self.map_created_t = kf.t
            self.last_ba_rms_px = rep.ba.final_rms_px
            out = [self._update(kf.t, self.maker.take_delta())]
            if self.world_from_map is None:
                self.counts["unanchored_maps"] += 1
                out.append(self._event(kf.t, "info", "map_unanchored",
                                       f"no EKF state within {STATE_MATCH_S} s of the first init keyframe: "
                                       "the map goes out without a world anchor (the EKF anchors it)", "warning"))
            out.append(self._event(kf.t, "info", "map_initialised",
                                   f"map initialised with {rep.n_points} points (median parallax {rep.median_parallax_deg:.1f} deg, "
                                   f"{rep.n_inliers}/{rep.n_matches} matches fit)"))
            return out
        if not self.maker.initialised:
            self.counts["keyframes_rejected"] += 1
            return [self._event(kf.t, "info", "keyframe_ignored", "keyframe ignored: no map yet (initialise first)", "warning")]
        T = pose_from16(kf.T_map_from_cam)
        wanted, why = self.maker.keyframe_wanted(T, kf.t, kf.reason)
        if not wanted:
            self.counts["keyframes_rejected"] += 1
            if kf.reason == "auto":
                return []
            return [self._event(kf.t, "info", "keyframe_rejected", f"keyframe not added: {why}", "warning")]
        rep = self.maker.add_keyframe(img, T, kf.t, kf.frame_number)
        self.last_keyframe_ms = rep.timings_ms
        if rep.ba is not None:
            self.last_ba_rms_px = rep.ba.final_rms_px
        m = self.maker.map
        assert m is not None
        return [self._update(kf.t, self.maker.take_delta()),
                self._event(kf.t, "keyframe", "keyframe_added",
                            f"keyframe {rep.kf_id} added ({kf.reason}): {rep.n_found} points re-found, {rep.n_new} new; "
                            f"map {len(m.keyframes)} keyframes, {len(m.points)} points")]

    def _nearest_state(self, t: float, states) -> State | None:
        best = min(states, key=lambda s: abs(s.t - t), default=None)
        return best if best is not None and abs(best.t - t) <= STATE_MATCH_S else None

    def _ekf_camera_poses(self, t1: float, t2: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The EKF's camera poses (T_world_from_cam) at the two init keyframes, or None."""
        a = self._nearest_state(t1, [*self.init_states, *self.states])
        b = self._nearest_state(t2, self.states)
        if a is None or b is None or a is b:
            return None
        offset = self.settings.camera.offset_m
        return camera_pose_of(a, offset), camera_pose_of(b, offset)

    def _ekf_baseline(self, poses: tuple[np.ndarray, np.ndarray] | None) -> float | None:
        """How far the camera moved between the init keyframes by the EKF (tum_ardrone's metric
        init), or None (then the assumed init_baseline_m): the operator's "~10 cm" need not be
        10 cm, and a far scene needs a longer move. Before the map the EKF has only navdata and
        drifts, so a figure far from the assumed one (outside EKF_BASELINE_RANGE x) is not used.
        (Its attitude does not drift: the relative rotation is the two-view init's prior.)"""
        if poses is None:
            return None
        d = float(np.linalg.norm(poses[1][:3, 3] - poses[0][:3, 3]))
        lo, hi = EKF_BASELINE_RANGE
        assumed = self.settings.mapper.init_baseline_m
        return d if lo * assumed <= d <= hi * assumed else None

    def _anchor(self, t: float) -> WorldFromMap | None:
        """The EKF's camera pose at time t as the map's world anchor: identity when no
        State was ever seen (offline), None when none is within STATE_MATCH_S of t."""
        candidates = [*self.init_states, *self.states]
        if not candidates:
            return WorldFromMap()
        best = self._nearest_state(t, candidates)
        if best is None:
            return None
        T = camera_pose_of(best, self.settings.camera.offset_m)
        return WorldFromMap(1.0, T[:3, :3], T[:3, 3])

    # ------------------------------------------------------------------ tick
    def tick(self, now: float) -> list[Message]:
        if self._send_reset and self.maker.initialised:
            self._send_reset = False
            self.maker.take_delta()
            return [self._update(now, Delta(reset=True))]
        if not self.maker.initialised:
            return []
        if not self.maker.global_ba_running:
            if self.maker.global_dirty:
                self.maker.start_global_ba()
                self.maker.global_dirty = self.maker.global_ba_running
            else:
                self.counts["refined_observations"] += self.maker.refine_step()
            return []
        if self.maker.global_ba_step():
            return []
        self.counts["global_ba_runs"] += 1
        d = self.maker.take_delta()
        return [] if d.empty() else [self._update(now, d)]

    def info(self) -> dict:
        m = self.maker.map
        return {"map_id": self.maker.map_id, "keyframes": len(m.keyframes) if m else 0, "points": len(m.points) if m else 0,
                "waiting_for_init": self.pending_init is not None, "global_ba": self.maker.global_ba_running,
                "ba_rms_px": round(self.last_ba_rms_px, 3), "last_keyframe_ms": self.last_keyframe_ms,
                "global_ba_slice_units": self.maker.last_global_slice_units, **self.counts}

    def close(self) -> None:
        if self.map_path is not None and self.maker.map is not None:
            save_map(self.map_path, self.maker.map, self.world_from_map or WorldFromMap())

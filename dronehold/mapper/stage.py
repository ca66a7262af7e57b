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

Restart as resume (docs/restart.md): with `[runtime] checkpoint_dir` set (the
daemon does) the map is checkpointed as it changes (`mapper.checkpoint`); a
restarted mapper reloads it — same map id, anchor and delta version, so the EKF
does not re-anchor — and sends it whole (a reset of the same map) so the
tracker's replica equals it again. As a source it gives a restarted tracker the
whole map and a restarted EKF the map id and anchor (`snapshot`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from dronehold.camera import Camera, camera_from_settings_or_file
from dronehold.config import Settings, resolve_path
from dronehold.errors import DroneholdError
from dronehold.frames import WorldFromMap, camera_pose_of
from dronehold.geometry import pose16, pose_from16
from dronehold.mapper.checkpoint import MapCheckpoint
from dronehold.mapper.mapfile import load_map, save_map
from dronehold.mapper.mapper import Delta, MapMaker
from dronehold.vision.twoview import InitError
from dronehold.messages import Event, Keyframe, MapUpdate, Message, OperatorRequest, State, event
from dronehold.stage import Resumed, Stage
from dronehold.state_history import StateHistory
from dronehold.vision.pyramid import as_gray_image

STATE_HISTORY_S = 5.0           # how much EKF history to keep for anchoring
STATE_MATCH_S = 0.5             # a State further than this from keyframe 1 is not used
INIT_REQUEST_GRACE_S = 1.0
EKF_BASELINE_RANGE = (0.5, 4.0)  # the EKF's init baseline is used within this x the assumed one
# tracker events after which a held first init keyframe is stale
TRACKER_INIT_ABANDONED = ("init_lost", "init_timeout")


class MapperStage(Stage):
    name = "mapper"
    inputs = (Keyframe, State, OperatorRequest, Event)
    deferred = (State,)     # the history is read before a keyframe or a tick, not at 200 Hz
    tick_hz = 20.0

    def __init__(self, settings: Settings, camera: Camera | None = None) -> None:
        super().__init__(settings)
        self.camera = camera or camera_from_settings_or_file(settings)
        self.maker = MapMaker(self.camera, settings)
        self.states = StateHistory(STATE_HISTORY_S)
        self.pending_init: Keyframe | None = None
        self.init_states = StateHistory(math.inf)   # States within STATE_MATCH_S of the held init keyframe
        self.world_from_map: WorldFromMap | None = WorldFromMap()
        self.map_created_t = -math.inf
        self.version = 0
        self.counts = {"keyframes_in": 0, "init_failures": 0, "keyframes_rejected": 0, "global_ba_runs": 0,
                       "refined_observations": 0, "unanchored_maps": 0}
        self.last_ba_rms_px = 0.0
        self.last_keyframe_ms: dict = {}     # CPU ms by step of the last keyframe insertion
        self._send_reset = False
        cp = settings.runtime.checkpoint_dir
        self.checkpoint = MapCheckpoint(Path(cp) / "mapper") if cp else None
        self._checkpoint_dirty = False
        self.map_path: Path | None = None
        if settings.mapper.map_file:
            self.map_path = resolve_path(settings, settings.mapper.map_file)
            if self.map_path.exists():
                m, anchor = load_map(self.map_path, self.camera, settings.tracker.levels, tuple(settings.tracker.fast_thresholds))
                self.maker.map, self.maker.map_id = m, m.map_id
                self.world_from_map = anchor
                self._send_reset = True

    # ------------------------------------------------------------------ messages
    def _update(self, t: float, d: Delta) -> MapUpdate:
        """The next version of the map as a MapUpdate (whole when d.reset)."""
        self.version += 1
        self._checkpoint_dirty = True
        return self._map_message(t, d, self.version)

    def _map_message(self, t: float, d: Delta, version: int) -> MapUpdate:
        m = self.maker.map
        assert m is not None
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
        return MapUpdate(t=t, map_id=m.map_id, version=version, reset=d.reset,
                         keyframes=records, keyframe_poses=poses, point_ids=ids.tolist(), point_xyz=xyz.reshape(-1).tolist(),
                         point_keyframe=src.tolist(), point_level=lv.tolist(), point_uv=uv.reshape(-1).tolist(),
                         removed_point_ids=removed,
                         world_from_map=self.world_from_map.to_list() if self.world_from_map is not None else [])

    # ------------------------------------------------------------------ handle
    def handle(self, msg: Message) -> list[Message]:
        if isinstance(msg, State):
            self.states.add(msg)
            if self.pending_init is not None and abs(msg.t - self.pending_init.t) <= STATE_MATCH_S:
                self.init_states.add(msg)        # States around keyframe 1 that came after it
            return []
        if isinstance(msg, OperatorRequest):
            if msg.action == "init_map" and self.maker.initialised and msg.t - self.map_created_t > INIT_REQUEST_GRACE_S:
                self._drop_map()
                self.pending_init = None
                return [event(self.name, msg.t, "map_reset", "map dropped for re-initialisation")]
            return []
        if isinstance(msg, Keyframe):
            return self._keyframe(msg)
        if isinstance(msg, Event):
            # the tracker abandoned an initialisation: its next init keyframe is a first one
            if msg.source == "tracker" and msg.name in TRACKER_INIT_ABANDONED and self.pending_init is not None:
                self.pending_init = None
                self.init_states.clear()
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
                    self._drop_map()
                    out.append(event(self.name, kf.t, "map_reset", "map dropped for re-initialisation"))
                self.pending_init = kf
                self.init_states = StateHistory(math.inf, self.states.between(kf.t - STATE_MATCH_S, kf.t + STATE_MATCH_S))
                out.append(event(self.name, kf.t, "init_keyframe", "first init keyframe taken: move the camera "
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
                return [event(self.name, kf.t, "init_failed", f"map initialisation failed: {exc}", kind="error", severity="warning")]
            self.world_from_map = self._anchor(first.t)
            self.init_states.clear()
            self.map_created_t = kf.t
            self.last_ba_rms_px = rep.ba.final_rms_px
            out = [self._update(kf.t, self.maker.take_delta())]
            if self.world_from_map is None:
                self.counts["unanchored_maps"] += 1
                out.append(event(self.name, kf.t, "map_unanchored",
                                 f"no EKF state within {STATE_MATCH_S} s of the first init keyframe: "
                                 "the map goes out without a world anchor (the EKF anchors it)", severity="warning"))
            out.append(event(self.name, kf.t, "map_initialised",
                             f"map initialised with {rep.n_points} points (median parallax {rep.median_parallax_deg:.1f} deg, "
                             f"{rep.n_inliers}/{rep.n_matches} matches fit)"))
            return out
        if not self.maker.initialised:
            self.counts["keyframes_rejected"] += 1
            return [event(self.name, kf.t, "keyframe_ignored", "keyframe ignored: no map yet (initialise first)", severity="warning")]
        T = pose_from16(kf.T_map_from_cam, "keyframe.T_map_from_cam")
        wanted, why = self.maker.keyframe_wanted(T, kf.t, kf.reason)
        if not wanted:
            self.counts["keyframes_rejected"] += 1
            if kf.reason == "auto":
                return []
            return [event(self.name, kf.t, "keyframe_rejected", f"keyframe not added: {why}", severity="warning")]
        rep = self.maker.add_keyframe(img, T, kf.t, kf.frame_number)
        self.last_keyframe_ms = rep.timings_ms
        if rep.ba is not None:
            self.last_ba_rms_px = rep.ba.final_rms_px
        m = self.maker.map
        assert m is not None
        return [self._update(kf.t, self.maker.take_delta()),
                event(self.name, kf.t, "keyframe_added",
                      f"keyframe {rep.kf_id} added ({kf.reason}): {rep.n_found} points re-found, {rep.n_new} new; "
                      f"map {len(m.keyframes)} keyframes, {len(m.points)} points", kind="keyframe")]

    def _ekf_camera_poses(self, t1: float, t2: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The EKF's camera poses (T_world_from_cam) at the two init keyframes, or None."""
        # every State near keyframe 1 is in init_states (kept from the history when it came, added after)
        a = self.init_states.nearest(t1, STATE_MATCH_S)
        b = self.states.nearest(t2, STATE_MATCH_S)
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
        if not self.init_states and not self.states:
            return WorldFromMap()
        best = self.init_states.nearest(t, STATE_MATCH_S)
        if best is None:
            return None
        T = camera_pose_of(best, self.settings.camera.offset_m)
        return WorldFromMap(1.0, T[:3, :3], T[:3, 3])

    def _drop_map(self) -> None:
        self.maker.reset()
        if self.checkpoint is not None:
            self.checkpoint.clear()         # a restart must not bring the dropped map back
        self._checkpoint_dirty = False

    # ------------------------------------------------------------------ resume
    def snapshot(self, joiner: str) -> dict | None:
        """The whole map for a restarted tracker, its id and anchor for a restarted EKF."""
        m = self.maker.map
        if joiner == "tracker":
            if m is None:
                return {}
            update = self._map_message(0.0, Delta(reset=True), self.version)   # a copy, not a new version
            return {"map": {k: v for k, v in update.to_dict().items() if k not in ("type", "v")}}
        if joiner == "ekf":
            if m is None:
                return {}
            return {"map_id": m.map_id,
                    "world_from_map": self.world_from_map.to_list() if self.world_from_map is not None else []}
        return None

    def resume(self, snapshots: dict, now: float) -> Resumed:
        if self.checkpoint is None:
            return Resumed("no checkpoint folder ([runtime] checkpoint_dir): started without a map", fresh=True)
        ts = self.settings.tracker
        loaded = self.checkpoint.load(self.camera, ts.levels, tuple(ts.fast_thresholds))
        if loaded is None:
            return Resumed("no map checkpoint: started without a map", fresh=True)
        m, self.world_from_map, self.version = loaded
        self.maker.map, self.maker.map_id = m, m.map_id
        self.maker.global_dirty = True
        self._send_reset = False
        self.maker.take_delta()
        # the tracker's replica may hold more than the checkpoint (a keyframe after it): send it whole
        update = self._update(now, Delta(reset=True))
        return Resumed(f"map {m.map_id} from its checkpoint ({len(m.keyframes)} keyframes, {len(m.points)} points, "
                       f"version {update.version}); sent whole to the tracker", out=[update])

    # ------------------------------------------------------------------ tick
    def tick(self, now: float) -> list[Message]:
        if self._checkpoint_dirty and self.checkpoint is not None and self.maker.map is not None \
                and self.checkpoint.due(now):
            self._checkpoint_dirty = False
            try:
                self.checkpoint.write(self.maker.map, self.world_from_map or WorldFromMap(), self.version, now)
            except DroneholdError as exc:
                self.checkpoint = None      # the flight goes on without; a restart then starts empty
                return [event(self.name, now, "checkpoint_failed", f"{exc}: map checkpoints stopped", kind="error",
                              severity="warning")]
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
                "global_ba_slice_units": self.maker.last_global_slice_units,
                "checkpoints": self.checkpoint.writes if self.checkpoint is not None else 0, **self.counts}

    def close(self) -> None:
        if self.map_path is not None and self.maker.map is not None:
            save_map(self.map_path, self.maker.map, self.world_from_map or WorldFromMap())

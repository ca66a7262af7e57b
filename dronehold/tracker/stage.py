"""TrackerStage: the tracker process — frames in, visual poses and keyframes out.

Inputs: `Frame` (latest only: a late frame is worth nothing), `MapUpdate` (the
mapper's deltas for the replica), `State` (the EKF's estimates, kept ~2 s to
give each frame a prior pose at its capture time), `OperatorRequest`
("init_map", "keyframe") and `Event` (only the mapper's "init_failed").
Outputs: one `VisualPose` per frame, `Keyframe`s for the mapper, and info
`Event`s when tracking is lost or recovered. The tracking itself is in
`tracker.Tracker`; this class translates messages and runs two small protocols:

Initialisation (no map yet): "init_map" sends the current frame as
`Keyframe(reason="init")` and starts following corners with KLT optical flow.
The second init keyframe goes out on the next "init_map"/"keyframe" request
(the flow of the reference thesis, Škoda 2014: move ~10 cm right, press again) or, with [mapper] auto_init,
when the tracked corners moved AUTO_INIT_PARALLAX_PX on median. Either way the second
keyframe waits (a request up to INIT_ARMED_S, the pixel rule without limit) until the corners' triangulation angle
(`twoview.views_parallax_deg`, every INIT_ANGLE_PERIOD_S) reaches INIT_REQUEST_MIN_DEG,
twice what the mapper's initialisation requires: 10 cm is plenty at 3 m and
marginal at 10 m (a small angle also leaves the two-view structure distorted), and a
drifting drone may not have moved the 10 cm it was told to; sent too early, the
mapper refuses it and the first keyframe is lost with it. The metric scale then
comes from the EKF's displacement between the two keyframes (the mapper). Then the stage
waits for the mapper's `MapUpdate(reset=True)`; the mapper's "init_failed"
event (or INIT_TIMEOUT_S without a map) returns it to waiting.

Keyframe insertion (map exists): "keyframe" sends `Keyframe(reason="user")`;
with [mapper] auto_keyframes, a good-quality frame at least keyframe_min_interval_s
after the last keyframe sends `Keyframe(reason="auto")` when its camera is farther than
keyframe_distance_ratio x scene depth from every keyframe (sent ones included), or
`Keyframe(reason="coverage")` when it sees fewer than KEYFRAME_COVERAGE_FRACTION of the
map points the last keyframe's view saw (a turning camera leaves the map behind).
The stage never waits for the mapper.

Restart as resume (docs/restart.md): a restarted tracker gets the whole map
from the mapper (`resume_from`; the map as one reset MapUpdate in the
snapshot) and relocalises against it with the EKF's prior from the first frame;
map updates are deltas, so without it the replica would stay empty.
"""

from __future__ import annotations

import math
from collections import deque

import cv2
import numpy as np

from dronehold.camera import Camera, camera_from_settings_or_file
from dronehold.config import Settings
from dronehold.errors import DroneholdError, MessageError
from dronehold.frames import camera_pose_of
from dronehold.geometry import T_world_from_cam, invert, pose16, wrap_deg
from dronehold.vision.twoview import TwoViewParams, views_parallax_deg
from dronehold.messages import (SCHEMA_VERSION, Event, Frame, Keyframe, MapUpdate, Message, OperatorRequest, State,
                                VisualPose, event, from_dict)
from dronehold.stage import Resumed, Stage
from dronehold.state_history import StateHistory
from dronehold.tracker.replica import MapReplica
from dronehold.tracker.tracker import TrackResult, Tracker
from dronehold.vision.pyramid import as_gray_image, build_pyramid

STATE_HISTORY_S = 2.0           # EKF states kept for priors
STATE_MATCH_S = 0.3             # a prior needs a State within this of the frame time
AUTO_INIT_PARALLAX_PX = 20.0    # median corner motion that triggers the second init keyframe
# a requested second init keyframe waits for this median triangulation angle (twice the mapper's minimum)
INIT_REQUEST_MIN_DEG = 2.0 * TwoViewParams().min_parallax_deg
INIT_ARMED_S = 8.0              # ... but no longer than this: then it goes, and the mapper says why not
INIT_ANGLE_PERIOD_S = 0.25      # the angle costs a 5-point RANSAC and two-view BAs: not every frame
INIT_MIN_TRACKS = 30            # fewer KLT tracks than this: the init keyframe is no longer followed
INIT_TIMEOUT_S = 10.0           # waiting longer than this for the mapper's first map: start over
PENDING_KEYFRAME_S = 3.0        # a sent keyframe counts as "in the map" for the distance rule this long
# a good frame that sees fewer map points than this fraction of what the last keyframe's view saw
# sends a keyframe (reason "coverage"), however close it is to the keyframes
KEYFRAME_COVERAGE_FRACTION = 0.7
COVERAGE_MIN_INTERVAL_S = 0.1
MAX_POINTS_2D = 400             # matched points sent per VisualPose (for the operator's overlay)


class TrackerStage(Stage):
    name = "tracker"
    inputs = (Frame, MapUpdate, State, OperatorRequest, Event)
    latest_only = (Frame,)
    deferred = (State,)     # the history is read before each frame: 200 States/s need not wake the tracker
    tick_hz = 0.0
    resume_from = ("mapper",)

    def __init__(self, settings: Settings, camera: Camera | None = None) -> None:
        super().__init__(settings)
        self.camera = camera or camera_from_settings_or_file(settings)
        ts = settings.tracker
        self.replica = MapReplica(self.camera, ts.levels, ts.fast_thresholds)
        self.tracker = Tracker(self.camera, self.replica, ts)
        self.states = StateHistory(STATE_HISTORY_S)
        # initialisation: "idle" (no init running), "following" (first init keyframe sent,
        # KLT running), "waiting" (second sent, waiting for the map)
        self.init_phase = "idle"
        self.init_t = 0.0
        self._init_R_wc: np.ndarray | None = None   # EKF camera attitude at the first init keyframe
        self.init_parallax_px = 0.0           # median KLT motion since the first init keyframe
        self.init_parallax_deg = 0.0          # their median triangulation angle (last check)
        self.init_angle_t = -math.inf         # when it was last checked
        self.init_requested_t: float | None = None   # when the pending second-keyframe request came
        self.init_tracks = 0
        self.init_start_requested = False
        self.init_second_requested = False
        self._klt_prev: np.ndarray | None = None
        self._klt_pts: np.ndarray | None = None
        self._klt_ref: np.ndarray | None = None
        self.user_keyframe_requested = False
        self.pending_keyframes: list[tuple[float, np.ndarray]] = []   # (sent t, camera centre)
        self.last_keyframe_t = -math.inf
        self.keyframe_view_points: int | None = None   # map points in view when the last keyframe went (coverage rule)
        self.last_quality = "lost"
        self.counts = {"frames": 0, "good": 0, "bad": 0, "lost": 0, "keyframes_sent": 0, "init_keyframes": 0,
                       "ekf_priors": 0, "relocalised": 0, "map_updates": 0, "init_failures": 0}
        self._ms: deque[float] = deque(maxlen=100)

    # ------------------------------------------------------------------ helpers
    def _keyframe(self, frame: Frame, reason: str, res: TrackResult | None) -> Keyframe:
        T = res.T_map_from_cam if res is not None else None
        self.counts["keyframes_sent" if reason != "init" else "init_keyframes"] += 1
        return Keyframe(t=frame.t, frame_number=frame.frame_number, reason=reason,
                        width=frame.width, height=frame.height, image=frame.image,
                        T_map_from_cam=pose16(T) if T is not None else [],
                        quality=res.quality if res is not None else "lost")

    # ------------------------------------------------------------------ handle
    def handle(self, msg: Message) -> list[Message]:
        if isinstance(msg, Frame):
            return self._frame(msg)
        if isinstance(msg, State):
            self.states.add(msg)
            return []
        if isinstance(msg, MapUpdate):
            same_map = msg.map_id == self.replica.map_id and bool(self.replica.keyframes)
            self.replica.apply(msg)       # MessageError on a malformed update (nothing changed)
            self.counts["map_updates"] += 1
            if msg.reset:
                if not same_map:          # the same map sent whole (a restarted mapper): same frame, tracking goes on
                    self.tracker.reset()
                self.init_phase = "idle"
                self.pending_keyframes.clear()
                self.keyframe_view_points = None
            return []
        if isinstance(msg, OperatorRequest):
            return self._request(msg)
        if isinstance(msg, Event):
            if msg.source == "mapper" and msg.kind == "error" and msg.name == "init_failed" and self.init_phase != "idle":
                self.init_phase = "idle"
                self.counts["init_failures"] += 1
                return [event(self.name, msg.t, "init_restart", "map initialisation failed; waiting for init_map again")]
            return []
        raise MessageError(f"tracker: unexpected message {type(msg).__name__}")

    def _request(self, req: OperatorRequest) -> list[Message]:
        if req.action == "init_map":
            if self.init_phase == "following":
                self.init_second_requested = True
            else:
                # start over: the mapper drops its map on the same request
                self.init_start_requested = True
                self.init_phase = "idle"
        elif req.action == "keyframe":
            if self.init_phase == "following":
                self.init_second_requested = True
            elif self.replica.n_points:
                self.user_keyframe_requested = True
        return []

    # ------------------------------------------------------------------ frames
    def _frame(self, frame: Frame) -> list[Message]:
        if frame.width != self.camera.width or frame.height != self.camera.height:
            raise DroneholdError(f"tracker: frame is {frame.width}x{frame.height}, the camera is calibrated for "
                                 f"{self.camera.width}x{self.camera.height}")
        image = as_gray_image(frame.image, frame.width, frame.height)
        self.counts["frames"] += 1
        out: list[Message] = []
        if self.init_start_requested:
            self.init_start_requested = False
            self.replica.apply(MapUpdate(map_id=self.replica.map_id, reset=True))   # our copy goes with the mapper's
            self.tracker.reset()
            out.append(self._keyframe(frame, "init", None))
            self._start_klt(image)
            self.init_phase = "following"
            self.init_t = frame.t
            self.init_parallax_deg, self.init_requested_t = 0.0, None
            self._init_R_wc = self._ekf_camera_rotation(frame.t)     # the first keyframe's attitude
        elif self.init_phase == "following":
            out += self._follow_init(frame, image)
        elif self.init_phase == "waiting" and frame.t - self.init_t > INIT_TIMEOUT_S:
            self.init_phase = "idle"
            out.append(event(self.name, frame.t, "init_timeout", "no map from the mapper; waiting for init_map again",
                             severity="warning"))

        if self.replica.n_points == 0:
            pyr = build_pyramid(image, self.settings.tracker.levels, self.settings.tracker.fast_thresholds)
            out.append(self._visual_pose(frame, None, pyr.corners_per_level))
            self.counts["lost"] += 1
            return out

        t0 = cv2.getTickCount()
        prior = self._ekf_prior(frame.t)
        res = self.tracker.track(image, prior)
        self._ms.append((cv2.getTickCount() - t0) * 1e3 / cv2.getTickFrequency())
        self.counts[res.quality] += 1
        if res.relocalised and res.quality != "lost":
            self.counts["relocalised"] += 1
        out.append(self._visual_pose(frame, res, res.corners_per_level))
        if res.quality != self.last_quality and (res.quality == "lost" or self.last_quality == "lost"):
            out.append(event(self.name, frame.t, "tracking_lost" if res.quality == "lost" else "tracking_recovered",
                             f"visual tracking {res.quality} ({res.n_found}/{res.n_searched} points)"))
        self.last_quality = res.quality
        out += self._keyframe_rules(frame, res)
        return out

    def _visual_pose(self, frame: Frame, res: TrackResult | None, corners: list[int]) -> VisualPose:
        ok = res is not None and res.quality != "lost" and res.T_map_from_cam is not None
        pts = res.points_2d[:MAX_POINTS_2D] if res is not None else np.zeros((0, 2))
        return VisualPose(
            t=frame.t, frame_number=frame.frame_number, t_arrival=frame.t_arrival,
            quality=res.quality if res is not None else "lost",
            T_map_from_cam=pose16(res.T_map_from_cam) if ok else [],
            covariance=[float(v) for v in res.covariance.reshape(36)] if ok else [],
            n_found=res.n_found if res is not None else 0, n_searched=res.n_searched if res is not None else 0,
            map_id=self.replica.map_id, map_points=self.replica.n_points, keyframes=len(self.replica.keyframes),
            points_2d=[float(v) for v in np.asarray(pts, float).reshape(-1)],
            corners_per_level=[int(c) for c in corners])

    # ------------------------------------------------------------------ prior
    def _ekf_prior(self, t: float) -> np.ndarray | None:
        """The EKF's camera pose at time t in the map frame (T_cam_from_map), or None."""
        anchor = self.replica.world_from_map
        pair = self.states.around(t) if anchor is not None else None
        if pair is None:
            return None
        a, b = pair
        if min(abs(a.t - t), abs(b.t - t)) > STATE_MATCH_S:
            return None
        if a is b:
            dt = t - a.t                  # extrapolate a little with the velocity
            pos = np.array([a.x + a.vx * dt, a.y + a.vy * dt, a.z + a.vz * dt])
            roll, pitch, yaw = a.roll_deg, a.pitch_deg, a.yaw_deg + a.yaw_rate_deg_s * dt
        else:
            f = (t - a.t) / max(b.t - a.t, 1e-9)
            pos = np.array([a.x, a.y, a.z]) * (1 - f) + np.array([b.x, b.y, b.z]) * f
            roll = a.roll_deg + f * (b.roll_deg - a.roll_deg)
            pitch = a.pitch_deg + f * (b.pitch_deg - a.pitch_deg)
            yaw = a.yaw_deg + f * wrap_deg(b.yaw_deg - a.yaw_deg)
        scale = b.scale if b.scale > 0 else 1.0
        T_wc = T_world_from_cam(pos, math.radians(roll), math.radians(pitch), math.radians(yaw),
                                self.settings.camera.offset_m)
        T_mc = anchor.map_from_world_pose(T_wc, scale=scale)
        if not np.all(np.isfinite(T_mc)):
            return None
        self.counts["ekf_priors"] += 1
        return invert(T_mc)

    def _ekf_camera_rotation(self, t: float) -> np.ndarray | None:
        """R_world_from_cam by the EKF's attitude nearest t (no map needed: attitude comes from
        the IMU), or None. The init gate's two-view prior, like the mapper's."""
        near = self.states.nearest(t, STATE_MATCH_S)
        if near is None:
            return None
        return camera_pose_of(near, self.settings.camera.offset_m)[:3, :3]

    # ------------------------------------------------------------------ init flow
    def _start_klt(self, image: np.ndarray) -> None:
        pts = cv2.goodFeaturesToTrack(image, 300, 0.01, 8)
        self._klt_prev = image
        self._klt_pts = pts.reshape(-1, 2).astype(np.float32) if pts is not None else np.zeros((0, 2), np.float32)
        self._klt_ref = self._klt_pts.copy()

    def _follow_init(self, frame: Frame, image: np.ndarray) -> list[Message]:
        out: list[Message] = []
        parallax = 0.0
        if self._klt_pts is not None and len(self._klt_pts):
            nxt, st, _ = cv2.calcOpticalFlowPyrLK(self._klt_prev, image, self._klt_pts.reshape(-1, 1, 2), None,
                                                  winSize=(21, 21), maxLevel=3)
            keep = st.reshape(-1) == 1
            self._klt_pts = nxt.reshape(-1, 2)[keep]
            self._klt_ref = self._klt_ref[keep]
            self._klt_prev = image
            if len(self._klt_pts):
                parallax = float(np.median(np.linalg.norm(self._klt_pts - self._klt_ref, axis=1)))
        n_tracks = 0 if self._klt_pts is None else len(self._klt_pts)
        self.init_parallax_px, self.init_tracks = parallax, n_tracks
        auto = self.settings.mapper.auto_init and n_tracks >= INIT_MIN_TRACKS and parallax >= AUTO_INIT_PARALLAX_PX
        requested = self.init_second_requested
        if (requested or auto) and n_tracks >= INIT_MIN_TRACKS:
            # both ways pass the angle gate: corners also move when the drone only sways (rotation,
            # no baseline), and a second keyframe the mapper refuses costs the first one too
            if self.init_requested_t is None:
                self.init_requested_t = frame.t
                self.init_angle_t = -math.inf
            if frame.t - self.init_angle_t >= INIT_ANGLE_PERIOD_S:
                self.init_angle_t = frame.t
                R2 = self._ekf_camera_rotation(frame.t)
                prior = R2.T @ self._init_R_wc if R2 is not None and self._init_R_wc is not None else None
                self.init_parallax_deg = views_parallax_deg(self.camera, self._klt_ref, self._klt_pts, None, prior)
            if self.init_parallax_deg < INIT_REQUEST_MIN_DEG:
                auto = False                   # the pixel rule waits for real parallax, however long
                if frame.t - self.init_requested_t < INIT_ARMED_S:
                    requested = False          # an operator's request waits up to INIT_ARMED_S
        elif not requested:
            self.init_requested_t = None       # the corners swayed back: a later trigger starts a new wait
        if requested or auto:
            self.init_second_requested = False
            self.init_requested_t = None
            out.append(self._keyframe(frame, "init", None))
            self.init_phase = "waiting"
            self.init_t = frame.t
        elif n_tracks < INIT_MIN_TRACKS and not self.init_second_requested:
            # the first view is gone (covered, turned away): the operator has to press init again
            self.init_phase = "idle"
            out.append(event(self.name, frame.t, "init_lost", f"lost the first init keyframe's corners ({n_tracks} left); "
                             "press init again", severity="warning"))
        return out

    # ------------------------------------------------------------------ keyframes
    def _keyframe_rules(self, frame: Frame, res: TrackResult) -> list[Message]:
        ms = self.settings.mapper
        self.pending_keyframes = [(t, c) for t, c in self.pending_keyframes
                                  if frame.t - t < PENDING_KEYFRAME_S and frame.t >= t]
        if self.user_keyframe_requested:
            self.user_keyframe_requested = False
            if res.quality == "lost" or res.T_map_from_cam is None:
                return [event(self.name, frame.t, "keyframe_refused", "keyframe refused: tracking is lost", severity="warning")]
            return [self._send_keyframe(frame, "user", res)]
        if not ms.auto_keyframes or res.quality == "lost" or res.T_map_from_cam is None:
            return []
        if len(self.replica.keyframes) + len(self.pending_keyframes) >= ms.max_keyframes:
            return []
        if self.keyframe_view_points is None:
            self.keyframe_view_points = res.n_in_view
        since = frame.t - self.last_keyframe_t
        if res.n_in_view < KEYFRAME_COVERAGE_FRACTION * self.keyframe_view_points and since >= COVERAGE_MIN_INTERVAL_S:
            # the view is turning off the map: a keyframe while it still overlaps the last one
            # is what lets the map follow (the distance rule never fires for a camera that
            # mostly rotates, and a fast turn leaves the map within keyframe_min_interval_s);
            # a "bad" frame too: on real footage a turn rarely has "good" ones
            return [self._send_keyframe(frame, "coverage", res)]
        if res.quality != "good" or since < ms.keyframe_min_interval_s:
            return []
        centre = res.T_map_from_cam[:3, 3]
        centres = [kf.centre for kf in self.replica.keyframes.values()] + [c for _, c in self.pending_keyframes]
        nearest = min(float(np.linalg.norm(c - centre)) for c in centres) if centres else math.inf
        if nearest / max(self.replica.scene_depth(), 1e-6) <= ms.keyframe_distance_ratio:
            return []
        return [self._send_keyframe(frame, "auto", res)]

    def _send_keyframe(self, frame: Frame, reason: str, res: TrackResult) -> Keyframe:
        self.last_keyframe_t = frame.t
        self.keyframe_view_points = res.n_in_view
        self.pending_keyframes.append((frame.t, res.T_map_from_cam[:3, 3].copy()))
        return self._keyframe(frame, reason, res)

    # ------------------------------------------------------------------ resume
    def resume(self, snapshots: dict, now: float) -> Resumed:
        whole = snapshots.get("mapper", {}).get("map")
        if not whole:
            return Resumed("the mapper gave no map: the replica starts empty", fresh=True)
        update = from_dict({**whole, "type": MapUpdate.TYPE, "v": SCHEMA_VERSION})     # MessageError: a bad snapshot
        if not isinstance(update, MapUpdate) or not update.reset:
            raise MessageError("the mapper's snapshot is not a whole map")
        self.replica.apply(update)
        r = self.replica
        return Resumed(f"map {r.map_id} from the mapper ({len(r.keyframes)} keyframes, {r.n_points} points, "
                       f"version {r.version}); relocalising against it")

    # ------------------------------------------------------------------ info
    def info(self) -> dict:
        ms = sorted(self._ms)
        return {**self.counts, **self.replica.info(), "init_phase": self.init_phase, "quality": self.last_quality,
                "init_parallax_px": round(self.init_parallax_px, 1), "init_tracks": self.init_tracks,
                "init_parallax_deg": round(self.init_parallax_deg, 2),
                "track_ms_median": round(ms[len(ms) // 2], 2) if ms else 0.0}

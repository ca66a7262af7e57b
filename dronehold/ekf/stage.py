"""The EKF stage: navdata + visual poses + commands in, State and PredictedState out.

Runs under either runtime (`dronehold.stage.Stage`). For every navdata packet
that is the newest so far it publishes the filter at "now" (that packet's
capture time) as `State`, and the filter predicted to now + delays.control_s
with the queued commands as `PredictedState` (what the controller steers on).
Right after it fuses a visual pose it publishes the pair again (same "now", the
pose folded in, `State.pose_t` / `pose_t_arrival` naming it), so the controller
can answer the frame at once instead of at the next navdata.
Late visual poses, out-of-order navdata and commands go through
`dronehold.ekf.delay.DelayedFusion`, which applies each at its own time.

Visual poses arrive in map units; the anchor from the mapper's `MapUpdate`
(`dronehold.frames.WorldFromMap`) and the metric scale from
`dronehold.ekf.scale.ScaleEstimator` put them into the world frame. A new
map_id means a new anchor and a scale reset. A map with no anchor (a mapper
that sends none) is anchored here at its first pose so that pose agrees with
the filter. Visual noise grows as tracking gets worse ("bad", few points
found); while it is "lost" the filter coasts on navdata and the flight model.

Every visual pose is first checked against the ultrasonic altitude
(`dronehold.ekf.altitude.SonarCheck`): a pose whose height the sonar
contradicts never reaches the filter (nor its re-anchoring), a new anchor for
the map in use that would make the world frame jump in z is refused, and a run
of such poses raises `map_inconsistent` (re-initialise the map).

Restart as resume (docs/restart.md): a restarted EKF starts from the last State
it published (the controller keeps it: position, yaw, covariance, scale) and
the mapper's current map id and anchor (`resume_from`), so the estimate goes on
where it was instead of at the origin, and the next visual pose is not a new map.
"""

from __future__ import annotations

import math
import time
from typing import ClassVar

import numpy as np

from dronehold.config import Settings
from dronehold.ekf.altitude import SonarCheck, SonarVerdict
from dronehold.ekf.delay import DelayedFusion, NavEntry, NoiseModel, VisionEntry
from dronehold.ekf.model import (DX, DY, DYAW, DZ, PITCH, ROLL, X, Y, YAW, Z, FlightModel,
                                 control_from_command)
from dronehold.ekf.scale import ScaleEstimator
from dronehold.errors import MessageError
from dronehold.frames import WorldFromMap
from dronehold.geometry import R_world_from_body, T_world_from_cam, body_from_camera_pose
from dronehold.messages import (SCHEMA_VERSION, Command, Event, MapUpdate, Message, Navdata, PredictedState, State,
                                VisualPose, event, from_dict)
from dronehold.stage import Resumed, Stage

FLYING_CTRL_MAJOR = (3, 4, 6, 7, 8)   # flying, hovering, taking off, go-to-fix, landing


def is_flying(nav: Navdata) -> bool:
    """Navdata state bit 0, or a ctrl_state major that means airborne."""
    return bool(nav.state & 1) or (nav.ctrl_state >> 16) in FLYING_CTRL_MAJOR


class EkfStage(Stage):
    name: ClassVar[str] = "ekf"
    inputs: ClassVar[tuple[type[Message], ...]] = (Navdata, VisualPose, Command, MapUpdate)
    # demo-mode navdata comes at 15 Hz: between packets, tick publishes the filter
    # predicted to the current time so the controller still gets >= 30 Hz
    tick_hz: ClassVar[float] = 60.0
    BRIDGE_PERIOD_S: ClassVar[float] = 1.0 / 30.0   # publish from tick when navdata is older than this
    BRIDGE_MAX_S: ClassVar[float] = 0.1             # ... but never bridge more than this (link silence must show)
    resume_from: ClassVar[tuple[str, ...]] = ("controller", "mapper")

    def __init__(self, settings: Settings) -> None:
        super().__init__(settings)
        e = settings.ekf
        self.cfg = e
        self.fusion = DelayedFusion(FlightModel.from_settings(e), NoiseModel.from_settings(e), e.predict_dt_s, e.history_s)
        self.sonar = SonarCheck(e.sonar_gate_m, e.sonar_follow_m_s, e.sonar_reinit_after, e.ultrasonic_min_m,
                                e.ultrasonic_max_m)
        # (t, map_id, T_map_from_cam, R_zz) of the newest fused pose: a new anchor is checked on it
        self._last_fused_pose: tuple[float, int, np.ndarray, float] | None = None
        self.scale_estimator = ScaleEstimator.from_settings(e)
        self.scale = 1.0                     # metres per map unit, in use
        self.scale_confidence = self.scale_estimator.estimate.confidence
        self._scale_target = 1.0             # the estimator's value; `scale` follows it rate-limited
        self._anchors: dict[int, WorldFromMap] = {}
        self._self_anchored: set[int] = set()
        self.map_id: int | None = None
        self.vision = "lost"                 # the tracker's newest quality
        self._t_last_fused: float | None = None
        self._pose_t = 0.0                   # capture time of the newest fused pose ...
        self._pose_t_arrival = 0.0           # ... and its frame's arrival (State.vision_fused_t, pose_t_arrival)
        self._last_nav: Navdata | None = None
        self._last_publish_t: float | None = None
        self._seen: dict[tuple[int, float], None] = {}   # recent (drone_seq, t), drops duplicates
        self._events: list[Event] = []
        self._last_event_t: dict[str, float] = {}
        self._scale_reported = 1.0
        self.duplicates = 0
        self._navdata_us: list[float] = []
        self._vision_us: list[float] = []

    # ------------------------------------------------------------------ resume
    def resume(self, snapshots: dict, now: float) -> Resumed:
        parts = []
        mapper = snapshots.get("mapper", {})
        if "map_id" in mapper:
            map_id = int(mapper["map_id"])
            self.map_id = map_id
            if mapper.get("world_from_map"):
                try:
                    self._anchors[map_id] = WorldFromMap.from_list([float(v) for v in mapper["world_from_map"]])
                except (TypeError, ValueError) as exc:
                    raise MessageError(f"the mapper's anchor: {exc}") from None
            parts.append(f"map {map_id} and its anchor from the mapper")
        whole = snapshots.get("controller", {}).get("state")
        if whole:
            st = from_dict({**whole, "type": State.TYPE, "v": SCHEMA_VERSION})
            if not isinstance(st, State) or len(st.covariance) != 100:
                raise MessageError("the controller's snapshot is not a State with its covariance")
            x = np.array([st.x, st.y, st.z, st.vx, st.vy, st.vz, st.roll_deg, st.pitch_deg, st.yaw_deg,
                          st.yaw_rate_deg_s])
            self.fusion.seed(st.t, x, np.array(st.covariance, float).reshape(10, 10))
            self.sonar.start(st.z)          # the sonar reference goes on from the seeded height
            # State.scale is the effective figure (anchor x estimator); the filter keeps the estimator's part
            anchor = self._anchors.get(self.map_id) if self.map_id is not None else None
            own = st.scale / anchor.s if anchor is not None else st.scale
            self.scale = self._scale_target = self._scale_reported = own
            self.scale_confidence = st.scale_confidence
            self.scale_estimator.initial = own
            self.scale_estimator.reset()
            parts.append(f"the last State (x {st.x:+.2f} y {st.y:+.2f} z {st.z:.2f} m, yaw {st.yaw_deg:+.1f} deg, "
                         f"scale {st.scale:.3f}) from the controller")
        if not parts:
            return Resumed("no State and no map to resume from: the filter starts at the first navdata", fresh=True)
        return Resumed("resumed from " + " and ".join(parts))

    # ------------------------------------------------------------------ inputs
    def handle(self, msg: Message) -> list[Message]:
        if isinstance(msg, Navdata):
            return self._on_navdata(msg)
        if isinstance(msg, VisualPose):
            t0 = time.perf_counter()   # profiling only (info()), never used as time
            fused = self._on_visual_pose(msg)
            self._vision_us.append((time.perf_counter() - t0) * 1e6)
            del self._vision_us[:-200]
            if fused and self._last_nav is not None:
                # the shortest path from a frame to its command: publish now, not on the
                # next navdata (up to ~20 ms later when WiFi bunches the packets)
                return self._publish(self._last_nav) + self._take_events()
        elif isinstance(msg, Command):
            self._on_command(msg)
        elif isinstance(msg, MapUpdate):
            self._on_map_update(msg)
        return self._take_events()

    def _on_command(self, cmd: Command) -> None:
        if not math.isfinite(cmd.t):
            raise MessageError("command with a non-finite time")
        u = control_from_command(cmd.kind, cmd.roll, cmd.pitch, cmd.yaw, cmd.gaz)
        self.fusion.add_command(cmd.t + self.settings.delays.control_s, u)

    def _on_map_update(self, mu: MapUpdate) -> None:
        if mu.world_from_map:
            try:
                anchor = WorldFromMap.from_list(mu.world_from_map)
            except ValueError as exc:
                raise MessageError(f"map_update.world_from_map: {exc}") from None
            if not (math.isfinite(anchor.s) and anchor.s > 0 and np.all(np.isfinite(anchor.t))):
                raise MessageError("map_update.world_from_map: scale must be positive and values finite")
            if not self._anchor_consistent(mu.t, mu.map_id, anchor):
                return
            self._anchors[mu.map_id] = anchor
            self._self_anchored.discard(mu.map_id)
        if mu.map_id != self.map_id and (mu.world_from_map or mu.reset):
            self._new_map(mu.map_id, mu.t)

    def _anchor_consistent(self, t: float, map_id: int, anchor: WorldFromMap) -> bool:
        """A changed anchor for the map in use: the newest fused pose under it must
        still agree with the sonar, or the world frame would jump in z."""
        old = self._anchors.get(map_id)
        last = self._last_fused_pose
        if (old is None or map_id != self.map_id or last is None or last[1] != map_id
                or (abs(old.s - anchor.s) < 1e-9 and np.allclose(old.R, anchor.R) and np.allclose(old.t, anchor.t))):
            return True
        t_pose, _, T_map_from_cam, R_zz = last
        z_new = self._body_position(anchor, T_map_from_cam)[2]
        z_old = self._body_position(old, T_map_from_cam)[2]
        verdict = self._sonar_verdict(t_pose, z_new, R_zz, anchor, T_map_from_cam)
        if verdict.ok:
            return True
        self.sonar.anchors_rejected += 1
        self._event(t, "anchor_rejected",
                    f"map {map_id}: the new anchor moves the drone from z {z_old:.2f} to {z_new:.2f} m, the sonar says "
                    f"{verdict.z_sonar_m:.2f} m (bound {verdict.bound_m:.2f} m): kept the old anchor", force=True)
        return False

    def _new_map(self, map_id: int, t: float) -> None:
        if self.map_id is not None:
            self._event(t, "map_changed", f"map {self.map_id} -> {map_id}: new anchor, scale reset to 1.0",
                        force=True)
        self.map_id = map_id
        self.scale_estimator.reset()
        self.scale = self._scale_target = self._scale_reported = 1.0
        self.scale_confidence = self.scale_estimator.estimate.confidence   # the init move's own

    def _on_navdata(self, nav: Navdata) -> list[Message]:
        t0 = time.perf_counter()   # profiling only
        key = (nav.drone_seq, nav.t)
        if key in self._seen:
            self.duplicates += 1
            return []
        self._seen[key] = None
        if len(self._seen) > 2048:
            for k in list(self._seen)[:1024]:
                del self._seen[k]
        values = (nav.t, nav.vx_m_s, nav.vy_m_s, nav.roll_deg, nav.pitch_deg, nav.yaw_deg, nav.altitude_m)
        if not all(math.isfinite(v) for v in values):
            raise MessageError("navdata with a non-finite value")
        entry = NavEntry(nav.t, nav.vx_m_s, nav.vy_m_s, nav.roll_deg, nav.pitch_deg, nav.yaw_deg,
                         nav.altitude_m, is_flying(nav), self._vision_state(nav.t) == "good")
        prev_now = self.fusion.t_now
        if not self.fusion.add_navdata(entry):
            return self._take_events()
        self.sonar.start(nav.altitude_m)     # the first packet: the filter's world z starts at its altitude
        if prev_now is not None:
            self._follow_scale(nav.t - prev_now)
        self._last_nav = nav
        out: list[Message] = []
        min_period = 1.0 / self.cfg.publish_hz
        if self._last_publish_t is None or nav.t - self._last_publish_t >= 0.5 * min_period:
            self._last_publish_t = nav.t
            out = self._publish(nav)
        self._navdata_us.append((time.perf_counter() - t0) * 1e6)
        del self._navdata_us[:-400]
        return out + self._take_events()

    def tick(self, now: float) -> list[Message]:
        """`now` is host time; the filter's clock is capture time = arrival - navdata delay."""
        nav = self._last_nav
        if nav is None or self._last_publish_t is None:
            return []
        t = now - self.settings.delays.navdata_s
        since = t - self._last_publish_t
        if since < self.BRIDGE_PERIOD_S or t - nav.t > self.BRIDGE_MAX_S:
            return []
        self._last_publish_t = t
        return self._publish(nav, t - nav.t)

    def _vision_state(self, t: float) -> str:
        if self._t_last_fused is None or t - self._t_last_fused > self.cfg.vision_timeout_s:
            return "lost"
        return self.vision

    def _follow_scale(self, dt: float) -> None:
        """Move the scale in use towards the estimate, at most scale_rate (relative) per
        second, so the visual positions shift gradually and the filter follows them."""
        if self.scale == self._scale_target or dt <= 0:
            return
        step = self.cfg.scale_rate * dt * self.scale
        self.scale += max(-step, min(step, self._scale_target - self.scale))

    # ------------------------------------------------------------- vision
    def _on_visual_pose(self, vp: VisualPose) -> bool:
        """Check and fuse one pose; True when the filter took it in (fused or re-anchored)."""
        self.vision = vp.quality if vp.quality in ("good", "bad", "lost") else "lost"
        if self.vision == "lost" or not vp.T_map_from_cam:
            self.vision = "lost"
            self.scale_estimator.break_group()
            return False
        if not math.isfinite(vp.t):
            raise MessageError("visual_pose with a non-finite time")
        if len(vp.T_map_from_cam) != 16 or not all(math.isfinite(v) for v in vp.T_map_from_cam):
            raise MessageError("visual_pose.T_map_from_cam must be 16 finite numbers")
        if self.fusion.t_now is None:
            return False
        T_map_from_cam = np.array(vp.T_map_from_cam, float).reshape(4, 4)
        R = T_map_from_cam[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
            raise MessageError("visual_pose.T_map_from_cam: the rotation part is not a rotation")
        if vp.map_id != self.map_id:
            self._new_map(vp.map_id, vp.t)
        anchor = self._anchors.get(vp.map_id)
        if anchor is None:
            anchor = self._self_anchor(vp, T_map_from_cam)
            if anchor is None:
                return False
        T_wc = anchor.world_from_map_pose(T_map_from_cam, self.scale)
        position, roll, pitch, yaw = body_from_camera_pose(T_wc, self.settings.camera.offset_m)
        R_pos = self._vision_covariance(vp, anchor)
        verdict = self._sonar_verdict(vp.t, float(position[2]), float(R_pos[2, 2]), anchor, T_map_from_cam)
        if not verdict.ok:
            self.sonar.record(vp.t, verdict)
            self._event(vp.t, "vision_altitude_rejected",
                        f"visual pose at z {position[2]:.2f} m, the sonar says {verdict.z_sonar_m:.2f} m "
                        f"(bound {verdict.bound_m:.2f} m): rejected ({self.sonar.rejected} so far)")
            if self.sonar.map_suspect:
                self._event(vp.t, "map_inconsistent",
                            f"{self.sonar.streak} visual poses in a row put the drone {verdict.residual_m:+.2f} m off the "
                            f"sonar altitude: map {vp.map_id} or its anchor is wrong, re-initialise the map (init_map)",
                            force=True)
            return False
        action = self.fusion.add_vision(VisionEntry(vp.t, position, math.degrees(yaw), R_pos))
        if action in ("fuse", "reanchor"):
            self._t_last_fused = vp.t
            self.sonar.record(vp.t, verdict)
            self._last_fused_pose = (vp.t, vp.map_id, T_map_from_cam, float(R_pos[2, 2]))
            if vp.t >= self._pose_t:
                self._pose_t, self._pose_t_arrival = vp.t, vp.t_arrival
        if action == "reject":
            self._event(vp.t, "vision_gated", f"visual pose rejected by the gate ({self.fusion.counters.vision_rejected} so far)")
        elif action == "reanchor":
            self._event(vp.t, "vision_reanchor", "consistent visual poses disagreed with the filter: re-anchored to vision",
                        force=True)
            self.scale_estimator.break_window()
        if self.vision == "good" and action in ("fuse", "reanchor"):
            self._scale_sample(vp.t, anchor, T_map_from_cam, roll, pitch, yaw)
        return action in ("fuse", "reanchor")

    def _body_position(self, anchor: WorldFromMap, T_map_from_cam: np.ndarray) -> np.ndarray:
        T_wc = anchor.world_from_map_pose(T_map_from_cam, self.scale)
        return body_from_camera_pose(T_wc, self.settings.camera.offset_m)[0]

    def _sonar_verdict(self, t: float, z_visual_m: float, R_zz: float, anchor: WorldFromMap,
                       T_map_from_cam: np.ndarray) -> SonarVerdict:
        """The pose's height against the sonar reference at its capture time, with the
        bound of `dronehold.ekf.altitude` (scale uncertainty over the height above
        the anchor point)."""
        nav = self.fusion.navdata_at(t)
        odom = self.fusion.odometry_at(t)
        dz_map = float((anchor.s * (anchor.R @ T_map_from_cam[:3, 3]))[2])
        bound = self.sonar.bound(R_zz, dz_map, self.scale_estimator.estimate.sigma, self.scale - self._scale_target)
        return self.sonar.compare(z_visual_m, None if odom is None else float(odom[2]),
                                  None if nav is None else nav.altitude_m, bool(nav and nav.flying), bound)

    def _vision_covariance(self, vp: VisualPose, anchor: WorldFromMap) -> np.ndarray:
        """R of the visual position: the configured sigmas, times vision_bad_factor for
        "bad" tracking and sqrt(vision_ref_points / n_found) (>= 1, <= 10) for few
        points, plus the tracker's own translation covariance when it sends one."""
        e = self.cfg
        k = e.vision_bad_factor if vp.quality == "bad" else 1.0
        if vp.n_found > 0:
            k *= min(10.0, max(1.0, math.sqrt(e.vision_ref_points / vp.n_found)))
        R = np.diag([(k * e.vision_xy_sigma_m) ** 2] * 2 + [(k * e.vision_z_sigma_m) ** 2])
        if len(vp.covariance) == 36 and all(math.isfinite(v) for v in vp.covariance):
            C = np.array(vp.covariance, float).reshape(6, 6)[:3, :3]
            s = self.scale * anchor.s
            Rw = anchor.R
            extra = s * s * (Rw @ C @ Rw.T)
            if np.all(np.linalg.eigvalsh(0.5 * (extra + extra.T)) >= -1e-12):
                R = R + np.clip(extra, -1.0, 1.0)
        return R

    def _self_anchor(self, vp: VisualPose, T_map_from_cam: np.ndarray) -> WorldFromMap | None:
        """No anchor from the mapper: choose one that puts this pose where the filter
        believes the camera was (position and yaw; roll/pitch from the map)."""
        x = self.fusion.state_at(vp.t)
        if x is None:
            return None
        T_wc = T_world_from_cam(x[:3], math.radians(x[ROLL]), math.radians(x[PITCH]), math.radians(x[YAW]),
                                self.settings.camera.offset_m)
        R = T_wc[:3, :3] @ T_map_from_cam[:3, :3].T
        t = T_wc[:3, 3] - R @ T_map_from_cam[:3, 3]
        anchor = WorldFromMap(1.0, R, t)
        self._anchors[vp.map_id] = anchor
        self._self_anchored.add(vp.map_id)
        self._event(vp.t, "self_anchor", f"map {vp.map_id} has no world_from_map anchor: anchored at the filter's pose",
                    force=True)
        return anchor

    def _scale_sample(self, t: float, anchor: WorldFromMap, T_map_from_cam: np.ndarray,
                      roll: float, pitch: float, yaw: float) -> None:
        odom = self.fusion.odometry_at(t)
        if odom is None:
            return
        visual = anchor.s * (anchor.R @ T_map_from_cam[:3, 3])       # map units, world axes
        metric = odom + R_world_from_body(roll, pitch, yaw) @ np.array([0.0, self.settings.camera.offset_m, 0.0])
        # horizontal odometry from a flow without lock says nothing about scale: altitude only
        if self.scale_estimator.add(t, visual, metric, horizontal=not self.fusion.flow_unlocked):
            est = self.scale_estimator.estimate
            self._scale_target = est.scale
            self.scale_confidence = est.confidence
            if abs(est.scale - self._scale_reported) > 0.05 * self._scale_reported:
                self._scale_reported = est.scale
                self._event(t, "scale", f"metric scale {est.scale:.3f} +- {est.sigma:.3f} m/unit (confidence "
                                        f"{est.confidence:.2f}; {est.vertical_nodes} height nodes, {est.pairs} "
                                        f"horizontal pairs, {est.rejected} outliers)")

    # ------------------------------------------------------------- output
    def _state_fields(self, x: np.ndarray, P: np.ndarray, nav: Navdata, t: float) -> dict:
        return dict(t=t, x=float(x[X]), y=float(x[Y]), z=float(x[Z]), vx=float(x[DX]),
                    vy=float(x[DY]), vz=float(x[DZ]), roll_deg=float(x[ROLL]), pitch_deg=float(x[PITCH]),
                    yaw_deg=float(x[YAW]), yaw_rate_deg_s=float(x[DYAW]), covariance=P.ravel().tolist(),
                    vision=self._vision_state(nav.t), **self.effective_scale(), flying=is_flying(nav),
                    battery_pct=int(nav.battery_pct), source_t=float(nav.t), flow=self.fusion.flow_state,
                    vision_fused_t=float(self._pose_t), pose_t_arrival=float(self._pose_t_arrival))

    def effective_scale(self) -> dict[str, float]:
        """The one scale figure for the operator: metres per map unit that vision is
        multiplied by (the anchor's part x the estimator's), its 1-sigma and confidence."""
        anchor = self._anchors.get(self.map_id) if self.map_id is not None else None
        s_anchor = anchor.s if anchor is not None else 1.0
        est = self.scale_estimator.estimate
        # while the scale in use is still moving to the estimate, the gap is uncertainty too
        sigma = math.hypot(est.sigma, self.scale - self._scale_target)
        return {"scale": float(s_anchor * self.scale), "scale_sigma": float(s_anchor * sigma),
                "scale_confidence": float(self.scale_confidence)}

    def _publish(self, nav: Navdata, ahead_s: float = 0.0) -> list[Message]:
        """State and PredictedState at ahead_s past the newest navdata (> 0: tick's bridge)."""
        now = nav.t + ahead_s
        x, P = self.fusion.predict_ahead(ahead_s, self.cfg.predict_ahead_dt_s) if ahead_s else self.fusion.now_state()
        state = State(**self._state_fields(x, P, nav, now))
        horizon = self.settings.delays.control_s
        xp, Pp = self.fusion.predict_ahead(ahead_s + horizon, self.cfg.predict_ahead_dt_s)
        predicted = PredictedState(**self._state_fields(xp, Pp, nav, now + horizon), horizon_s=horizon)
        return [state, predicted]

    def current_state(self) -> State | None:
        """The filter at now as a State (None before the first navdata)."""
        if self._last_nav is None:
            return None
        x, P = self.fusion.now_state()
        return State(**self._state_fields(x, P, self._last_nav, self.fusion.t_now))

    def _event(self, t: float, name: str, text: str, force: bool = False) -> None:
        """Events sparingly: one per name per 2 s unless forced (re-anchor, new map)."""
        last = self._last_event_t.get(name)
        if not force and last is not None and t - last < 2.0:
            return
        self._last_event_t[name] = t
        severity = "warning" if name in ("vision_reanchor", "self_anchor", "anchor_rejected", "map_inconsistent",
                                         "vision_altitude_rejected") else "info"
        self._events.append(event(self.name, t, name, text, severity=severity))

    def _take_events(self) -> list[Message]:
        out, self._events = self._events, []
        return out

    def info(self) -> dict:
        c = self.fusion.counters
        return {
            "vision": self._vision_state(self.fusion.t_now or 0.0),
            **{k: round(v, 4) for k, v in self.effective_scale().items()}, "map_id": self.map_id,
            "self_anchored": sorted(self._self_anchored),
            "vision_fused": c.vision_fused, "vision_gated": c.vision_rejected,
            "vision_reanchored": c.vision_reanchored, "floor_steps": c.floor_steps, "yaw_steps": c.yaw_steps,
            "vision_altitude_rejected": self.sonar.rejected, "anchors_rejected": self.sonar.anchors_rejected,
            "flow": self.fusion.flow_state,
            "navdata_late": c.navdata_late, "duplicates": self.duplicates, "too_old": c.too_old,
            "navdata_us": round(float(np.median(self._navdata_us)), 1) if self._navdata_us else 0.0,
            "vision_us": round(float(np.median(self._vision_us)), 1) if self._vision_us else 0.0,
        }

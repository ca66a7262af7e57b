"""Delay compensation: every measurement fused at its own capture time.

`DelayedFusion` is the EKF stage's core (`dronehold.ekf.stage` is its only
caller). It keeps, over the last `history_s` seconds, a time-ordered timeline of
navdata and visual measurements, the commands the controller sent (as the
times they take effect on the drone: sent + control delay), and a snapshot of
the filter (x, P and the increment context) after every navdata packet.

- A measurement newer than the filter is fused after predicting up to it.
- A late one (a visual pose 100-150 ms old, an out-of-order navdata packet)
  is inserted into the timeline; the filter is restored from the newest
  snapshot before it and every measurement from there on is applied again in
  time order (re-propagation), so the filter ends at "now" again.
- `predict_ahead(horizon_s, max_dt)` predicts a copy of the filter to now + horizon
  with the queued commands (the controller's PredictedState).

Visual poses are gated (Mahalanobis distance of the innovation) when first
applied; the decision is kept for later replays so re-propagation is
deterministic. After `reanchor_after` consecutive rejections whose residuals
agree with each other (the map relocalised somewhere the filter does not
believe), the position/yaw covariance is reset and the pose accepted: the
filter re-anchors instead of coasting forever.

Coasting (no visual pose fused for more than COAST_GRACE_S, once vision has
been fused at all) over an optical flow that the flow check has not verified
as locked: a dead flow reads ~0 while the drone drifts, and the filter cannot
tell from navdata alone. Its position variance then grows as if the navdata
velocity could be off by `flow_unverified_drift_m_s` (a consider term:
sigma_xy += drift * coast time; the estimate itself is unchanged), so the
covariance the controller's failsafe reads says how little the coast is worth.
"""

from __future__ import annotations

import bisect
from collections import deque
import math
from dataclasses import dataclass

import numpy as np

from dronehold.config import EkfSettings
from dronehold.ekf import sensors
from dronehold.ekf.filter import Ekf
from dronehold.ekf.model import DX, DY, DYAW, DZ, N_STATE, PITCH, ROLL, X, Y, YAW, Z, FlightModel
from dronehold.geometry import wrap_deg


FLOW_CHECK_WINDOW_S = 0.5    # displacement window of the optical-flow check
FLOW_CHECK_MIN_MOTION_M = 0.1   # windows in which vision saw less motion say nothing
FLOW_CHECK_SAMPLES = 45      # median over this many moving windows
FLOW_UNLOCKED_RATIO = 0.7    # the flow misses more than this share of the motion: no lock
FLOW_LOCKED_RATIO = 0.4      # ... less than this: locked again
FLOW_SUSPECT_SAMPLES = 5     # before the check decides: this many windows whose median misses more than
                             # FLOW_UNLOCKED_RATIO make the flow "suspect" for the State (the filter's own
                             # weighting waits for the verdict; the disturbance observer does not learn on it)
RESUME_DRIFT_M_S = 0.2       # a seeded start: how fast the firmware's hover may have drifted while no filter ran
YAW_STEP_MAX_GAP_S = 0.1     # a yaw step is judged between packets at most this far apart
COAST_GRACE_S = 0.25         # no fused pose for longer than this is a coast (poses come 100-150 ms late)


@dataclass
class NoiseModel:
    """Measurement noise and gates: the [ekf] settings (`from_settings`), the one place they default."""
    nav_velocity_good_m_s: float
    nav_velocity_lost_m_s: float
    nav_velocity_gate_m_s: float
    nav_attitude_deg: float
    nav_yaw_deg: float
    nav_altitude_m: float
    floor_step_m: float
    ultrasonic_min_m: float
    vision_yaw_deg: float
    vision_gate_sigma: float
    reanchor_after: int
    reanchor_spread_m: float
    command_timeout_s: float
    nav_velocity_unlocked_m_s: float         # velocity noise while the optical flow has no lock
    flow_unverified_drift_m_s: float         # coasting on an unverified flow: drift it may hide
    yaw_step_deg: float                      # a navdata yaw jump this much beyond the predicted turn is a re-base
    flow_lever_m: float = 0.0                # the flow's measuring point ahead of the yaw axis (sensors.body_velocity)
    nav_velocity_per_yaw_rate: float = 0.0   # velocity noise added per rad/s of yaw rate (the flow's error grows in turns)

    @classmethod
    def from_settings(cls, e: EkfSettings) -> "NoiseModel":
        return cls(nav_velocity_good_m_s=e.nav_velocity_sigma_m_s, nav_velocity_lost_m_s=e.nav_velocity_lost_sigma_m_s,
                   nav_velocity_gate_m_s=e.nav_velocity_gate_m_s, nav_attitude_deg=e.nav_attitude_sigma_deg,
                   nav_yaw_deg=e.nav_yaw_sigma_deg, nav_altitude_m=e.nav_altitude_sigma_m, floor_step_m=e.floor_step_m,
                   ultrasonic_min_m=e.ultrasonic_min_m, vision_yaw_deg=e.vision_yaw_sigma_deg,
                   vision_gate_sigma=e.vision_gate_sigma, reanchor_after=e.vision_reanchor_after,
                   reanchor_spread_m=e.vision_reanchor_spread_m, command_timeout_s=e.command_timeout_s,
                   nav_velocity_unlocked_m_s=e.nav_velocity_unlocked_sigma_m_s,
                   flow_unverified_drift_m_s=e.flow_unverified_drift_m_s, yaw_step_deg=e.yaw_step_deg,
                   flow_lever_m=e.flow_lever_arm_m, nav_velocity_per_yaw_rate=e.nav_velocity_sigma_per_yaw_rate)


@dataclass
class NavEntry:
    t: float
    vx_m_s: float
    vy_m_s: float
    roll_deg: float
    pitch_deg: float
    yaw_deg: float
    altitude_m: float
    flying: bool
    vision_good: bool          # vision state at arrival: chooses the velocity noise
    floor_step: bool = False   # set at first application
    yaw_step: bool = False     # set at first application


@dataclass
class VisionEntry:
    t: float
    position_m: np.ndarray
    yaw_deg: float
    R_position: np.ndarray
    action: str = ""           # "" (not applied yet) | "fuse" | "reject" | "reanchor"
    mahalanobis: float = 0.0


@dataclass
class _Context:
    """What the relative navdata measurements need: the previous packet and the
    offsets that turn ultrasonic altitude and navdata yaw into world z and yaw."""
    t: float | None = None
    altitude_m: float = 0.0    # previous packet's ultrasonic altitude
    z_m: float = 0.0           # filter z after the previous packet
    altitude_offset_m: float = 0.0   # world z = altitude + offset (moves at floor steps and with vision)
    yaw_offset_deg: float = 0.0      # world yaw = navdata yaw + offset (moves with vision)
    flying: bool = False
    t_vision: float | None = None    # capture time of the newest fused visual pose (None: never)
    yaw_nav_deg: float = 0.0         # previous packet's navdata yaw

    def copy(self) -> "_Context":
        return _Context(self.t, self.altitude_m, self.z_m, self.altitude_offset_m, self.yaw_offset_deg, self.flying,
                        self.t_vision, self.yaw_nav_deg)


@dataclass
class FusionCounters:
    navdata: int = 0
    navdata_late: int = 0
    vision_fused: int = 0
    vision_rejected: int = 0
    vision_reanchored: int = 0
    too_old: int = 0
    floor_steps: int = 0
    yaw_steps: int = 0
    velocity_gated: int = 0
    replays: int = 0
    replayed_entries: int = 0


class DelayedFusion:
    def __init__(self, model: FlightModel, noise: NoiseModel, predict_dt_s: float, history_s: float,
                 initial_sigma_m: float = 0.1) -> None:
        self.ekf = Ekf(model)
        self.noise = noise
        self.predict_dt_s = predict_dt_s
        self.history_s = history_s
        self.initial_sigma_m = initial_sigma_m
        self.ctx = _Context()
        self.t_filter: float | None = None     # time the filter is at
        self.t_now: float | None = None        # newest navdata time
        self._entries: list = []               # NavEntry | VisionEntry, sorted by t
        self._entry_t: list[float] = []
        self._snap_t: list[float] = []
        self._snaps: list[tuple[np.ndarray, np.ndarray, _Context, NavEntry]] = []
        self._cmd_t: list[float] = []          # time a command takes effect on the drone
        self._cmd_u: list = []
        self._reject_streak: list[np.ndarray] = []
        self.counters = FusionCounters()
        # metric odometry for the scale estimator: (t, position) from navdata alone
        self._odom_t: list[float] = []
        self._odom_p: list[np.ndarray] = []
        self._odom = np.zeros(3)
        self._odom_alt = 0.0
        self.last_vision_action = ""
        # optical-flow check: how far navdata odometry and vision disagree (m/s), measured
        # over FLOW_CHECK_WINDOW_S; over a textureless floor the flow has no lock and reads ~0
        # while the drone moves, and trusting it then drives the drone into the walls
        self._flow_pairs: deque[tuple[float, np.ndarray, np.ndarray]] = deque()
        self._flow_errors: deque[float] = deque(maxlen=FLOW_CHECK_SAMPLES)
        self.flow_miss_ratio = 0.0
        self._flow_unlocked = False
        self._flow_suspect = False
        self._seed: tuple[float, np.ndarray, np.ndarray] | None = None

    def seed(self, t: float, x: np.ndarray, P: np.ndarray) -> None:
        """Start from (x, P), the estimate at t (a restarted EKF: the last published
        State), instead of from the first navdata alone: that packet then gives only
        what changed while nobody filtered (horizontal velocity, tilt); position, climb
        rate and yaw come from the seed, their variance grown by RESUME_DRIFT_M_S over the gap."""
        self._seed = (float(t), np.asarray(x, float).copy(), np.asarray(P, float).copy())

    # ------------------------------------------------------------- commands
    def add_command(self, t_effect: float, u: tuple[float, float, float, float] | None) -> None:
        """A command acting on the drone from t_effect on (None = no control term)."""
        i = bisect.bisect_right(self._cmd_t, t_effect)
        self._cmd_t.insert(i, t_effect)
        self._cmd_u.insert(i, u)
        if len(self._cmd_t) > 4096:
            del self._cmd_t[:2048], self._cmd_u[:2048]

    def control_at(self, t: float) -> tuple[float, float, float, float] | None:
        i = bisect.bisect_right(self._cmd_t, t) - 1
        if i < 0 or t - self._cmd_t[i] > self.noise.command_timeout_s:
            return None
        return self._cmd_u[i]

    # ----------------------------------------------------------- prediction
    def _predict_to(self, t: float, max_dt: float | None = None) -> None:
        """Predict the filter from t_filter to t in equal steps <= max_dt."""
        if self.t_filter is None:
            self.t_filter = t
            return
        span = t - self.t_filter
        if span <= 0.0:
            return
        step = max_dt or self.predict_dt_s
        n = max(1, math.ceil(span / step - 1e-9))
        h = span / n
        t0 = self.t_filter
        for i in range(n):
            self.ekf.predict(h, self.control_at(t0 + i * h), self.ctx.flying)
        self.t_filter = t

    def now_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(x, P) at now = the newest navdata time (the filter itself, unless a visual
        pose captured later has moved it ahead: then the snapshot at now)."""
        if self.t_filter is not None and self.t_now is not None and self.t_filter > self.t_now and self._snap_t:
            i = bisect.bisect_right(self._snap_t, self.t_now) - 1
            if i >= 0:
                return self._snaps[i][0].ravel().copy(), self._snaps[i][1].copy()
        return self.ekf.x.copy(), self.ekf.P.copy()

    def predict_ahead(self, horizon_s: float, max_dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(x, P) predicted from the filter to now + horizon_s with the queued
        commands; the filter itself is left unchanged."""
        snap, t_keep = self.ekf.snapshot(), self.t_filter
        try:
            if self.t_filter is not None and self.t_now is not None:
                self._predict_to(self.t_now + horizon_s, max_dt)
            return self.ekf.x.copy(), self.ekf.P.copy()
        finally:
            self.ekf.restore(snap)
            self.t_filter = t_keep

    # ---------------------------------------------------------- measurements
    def add_navdata(self, e: NavEntry) -> bool:
        """Fuse one navdata packet at its time; True if it is the newest (a new "now")."""
        if self.t_now is not None and e.t <= self.t_now - self.history_s:
            self.counters.too_old += 1
            return False
        newest = self.t_now is None or e.t > self.t_now
        self._insert(e)
        self.counters.navdata += 1
        if newest:
            self.t_now = e.t
            self._odometry(e)
            self._trim()
        else:
            self.counters.navdata_late += 1
        return newest

    def add_vision(self, e: VisionEntry) -> str:
        """Fuse one visual measurement at its capture time; returns the decision
        ("fuse" | "reject" | "reanchor" | "too_old")."""
        if self.t_now is None or e.t <= self.t_now - self.history_s or not self._snap_t or e.t <= self._snap_t[0]:
            self.counters.too_old += 1
            return "too_old"
        if e.t > self.t_now + self.history_s:
            # captured far after the newest navdata: clocks disagree; never fuse into the future
            self.counters.too_old += 1
            return "too_old"
        self._check_flow(e)
        # a pose captured after the newest navdata (navdata late or missing) moves the
        # filter ahead of "now"; the next navdata then re-propagates from its snapshot
        self._insert(e)
        return e.action

    @property
    def flow_unlocked(self) -> bool:
        """The optical flow misses most of the motion vision sees (no lock)."""
        return self._flow_unlocked

    @property
    def flow_verified(self) -> bool:
        """The flow check has enough moving windows and found the flow locked."""
        return not self._flow_unlocked and len(self._flow_errors) >= FLOW_CHECK_SAMPLES // 2

    @property
    def flow_state(self) -> str:
        """The flow check's verdict as the State carries it: locked | unverified | suspect
        (undecided, but the windows so far say it misses the motion) | unlocked."""
        if self._flow_unlocked:
            return "unlocked"
        if self.flow_verified:
            return "locked"
        return "suspect" if self._flow_suspect else "unverified"

    def _check_flow(self, e: VisionEntry) -> None:
        """Compare the horizontal displacement of the visual poses over ~FLOW_CHECK_WINDOW_S
        with the navdata odometry's. For windows where vision saw the drone move, the
        flow's miss ratio |d_vision - d_odometry| / |d_vision| is ~0.1-0.3 for a biased
        but locked flow and ~1 for a flow without lock (it reads ~0 whatever the motion);
        its median, with hysteresis, decides `flow_unlocked`. Hovering windows say nothing."""
        odom = self.odometry_at(e.t)
        if odom is None:
            return
        pairs = self._flow_pairs
        pairs.append((e.t, np.asarray(e.position_m[:2], float), odom[:2].copy()))
        while len(pairs) > 2 and e.t - pairs[1][0] >= FLOW_CHECK_WINDOW_S:
            pairs.popleft()
        t0, v0, o0 = pairs[0]
        if e.t - t0 > 3.0 * FLOW_CHECK_WINDOW_S:
            pairs.clear()                   # a vision gap: start a new window
            return
        dv, do = pairs[-1][1] - v0, pairs[-1][2] - o0
        moved = float(np.linalg.norm(dv))
        if e.t - t0 < FLOW_CHECK_WINDOW_S or moved < FLOW_CHECK_MIN_MOTION_M:
            return
        self._flow_errors.append(float(np.linalg.norm(dv - do)) / moved)
        if len(self._flow_errors) < FLOW_CHECK_SAMPLES // 2:
            # a median of a few windows is vision noise, not the flow: no verdict, only a suspicion
            self._flow_suspect = (len(self._flow_errors) >= FLOW_SUSPECT_SAMPLES
                                  and float(np.median(self._flow_errors)) > FLOW_UNLOCKED_RATIO)
            return
        self._flow_suspect = False
        self.flow_miss_ratio = float(np.median(self._flow_errors))
        if self.flow_miss_ratio > FLOW_UNLOCKED_RATIO:
            self._flow_unlocked = True
        elif self.flow_miss_ratio < FLOW_LOCKED_RATIO:
            self._flow_unlocked = False

    def _insert(self, e) -> None:
        if self.t_filter is None or e.t >= self.t_filter:
            self._predict_to(e.t)
            self._apply(e)
            self._entry_t.append(e.t)
            self._entries.append(e)
            return
        # late: restore the newest snapshot strictly before e.t and replay from there
        i = bisect.bisect_left(self._snap_t, e.t) - 1
        if i < 0:
            self.counters.too_old += 1
            return
        j = bisect.bisect_right(self._entry_t, e.t)
        self._entry_t.insert(j, e.t)
        self._entries.insert(j, e)
        t_snap = self._snap_t[i]
        x, P, ctx, nav_entry = self._snaps[i]
        self.ekf.set(x, P)
        self.ctx = ctx.copy()
        self.t_filter = t_snap
        del self._snap_t[i + 1:], self._snaps[i + 1:]
        # replay everything after the snapshot's own navdata (entries at the same time
        # that came after it included)
        lo, hi = bisect.bisect_left(self._entry_t, t_snap), bisect.bisect_right(self._entry_t, t_snap)
        k = next((j + 1 for j in range(lo, hi) if self._entries[j] is nav_entry), hi)
        self.counters.replays += 1
        for entry in self._entries[k:]:
            self._predict_to(entry.t)
            self._apply(entry)
            self.counters.replayed_entries += 1

    def _apply(self, e) -> None:
        if isinstance(e, NavEntry):
            self._apply_navdata(e)
            self._snap_t.append(e.t)
            self._snaps.append((self.ekf.x.copy(), self.ekf.P.copy(), self.ctx.copy(), e))
        else:
            self._apply_vision(e)

    def _initialise(self, e: NavEntry) -> None:
        """The first navdata defines the world frame's height and heading until a map
        anchors it: z = ultrasonic altitude, yaw = navdata yaw (or the seed's, see `seed`)."""
        x = np.zeros(N_STATE)
        x[Z] = e.altitude_m
        x[YAW] = wrap_deg(e.yaw_deg)
        sig = self.initial_sigma_m
        P = np.diag([sig ** 2] * 3 + [0.5 ** 2] * 3 + [self.noise.nav_attitude_deg ** 2] * 2
                    + [self.noise.nav_yaw_deg ** 2, 10.0 ** 2])
        if self._seed is not None:
            t_seed, xs, Ps = self._seed
            self._seed = None
            grow = (RESUME_DRIFT_M_S * max(0.0, e.t - t_seed)) ** 2
            x[[X, Y, Z, YAW]] = xs[[X, Y, Z, YAW]]
            P[:3, :3] = Ps[:3, :3] + grow * np.eye(3)
            P[YAW, YAW] = Ps[YAW, YAW]
            # navdata has no climb rate: without the seed's, the sonar's noise alone would set it
            # while the first late poses are still older than the seed (a few cm of false climb)
            x[DZ] = xs[DZ]
            P[DZ, DZ] = min(Ps[DZ, DZ] + grow, P[DZ, DZ])
        psi = math.radians(x[YAW])
        x[DX] = e.vx_m_s * math.sin(psi) + e.vy_m_s * math.cos(psi)
        x[DY] = e.vx_m_s * math.cos(psi) - e.vy_m_s * math.sin(psi)
        x[ROLL], x[PITCH] = e.roll_deg, e.pitch_deg
        self.ekf.set(x, P)

    def _apply_navdata(self, e: NavEntry) -> None:
        n = self.noise
        c = self.ctx
        if c.t is None:
            self._initialise(e)
        else:
            x = self.ekf.x
            self._yaw_step(e, float(x[DYAW]))
            yaw_obs = wrap_deg(e.yaw_deg + c.yaw_offset_deg)
            d_alt = e.altitude_m - c.altitude_m
            d_pred = x[Z] - c.z_m
            # below its minimum range (on the ground, the first 20 cm of a take-off) the
            # ultrasonic says nothing; a jump counts as a floor step only in flight and
            # between two readings in range
            in_range = e.altitude_m >= n.ultrasonic_min_m
            step = (in_range and c.altitude_m >= n.ultrasonic_min_m and e.flying and c.flying
                    and abs(d_alt - d_pred) > n.floor_step_m)
            if step:
                # the floor moved, not the drone: re-base the ultrasonic on the predicted height
                c.altitude_offset_m = float(x[Z]) - e.altitude_m
                if not e.floor_step:
                    e.floor_step = True
                    self.counters.floor_steps += 1
            z_obs = None if step or not in_range else e.altitude_m + c.altitude_offset_m
            sigma_v = n.nav_velocity_good_m_s if e.vision_good else n.nav_velocity_lost_m_s
            if self._flow_unlocked:
                # the flow misses most of the motion (textureless floor, darkness): it would
                # out-vote the camera at 200 Hz; keep it only as a weak hint
                sigma_v = max(sigma_v, n.nav_velocity_unlocked_m_s)
            if n.nav_velocity_per_yaw_rate > 0.0:
                sigma_v = math.hypot(sigma_v, n.nav_velocity_per_yaw_rate * math.radians(abs(float(x[DYAW]))))
            vx_pred, vy_pred = sensors.body_velocity(x, n.flow_lever_m)
            use_v = max(abs(e.vx_m_s - vx_pred), abs(e.vy_m_s - vy_pred)) <= n.nav_velocity_gate_m_s
            if not use_v:
                self.counters.velocity_gated += 1
            m = sensors.navdata_measurement(x, e.vx_m_s, e.vy_m_s, e.roll_deg, e.pitch_deg, yaw_obs, z_obs,
                                            sigma_v, n.nav_attitude_deg, n.nav_yaw_deg, n.nav_altitude_m,
                                            use_velocity=use_v, flow_lever_m=n.flow_lever_m)
            self.ekf.update(m)
            self._coast_variance(e.t)
        x = self.ekf.x
        c = self.ctx
        if c.t is None:
            c.altitude_offset_m = float(x[Z]) - e.altitude_m
            c.yaw_offset_deg = wrap_deg(float(x[YAW]) - e.yaw_deg)
        c.t, c.altitude_m, c.z_m, c.flying, c.yaw_nav_deg = e.t, e.altitude_m, float(x[Z]), e.flying, e.yaw_deg

    def _yaw_step(self, e: NavEntry, yaw_rate_deg_s: float) -> None:
        """The firmware re-bases its yaw (the real AR.Drone at take-off): a navdata yaw
        change between two packets that the filter's yaw rate does not explain by more
        than yaw_step_deg (no drone turns 10 deg in 5 ms) moves the yaw offset instead of
        turning the world frame, as a floor step moves the altitude offset."""
        c = self.ctx
        if e.t - c.t > YAW_STEP_MAX_GAP_S:
            return      # after a navdata gap a real turn can explain any change
        jump = wrap_deg(wrap_deg(e.yaw_deg - c.yaw_nav_deg) - yaw_rate_deg_s * (e.t - c.t))
        if abs(jump) <= self.noise.yaw_step_deg:
            return
        c.yaw_offset_deg = wrap_deg(c.yaw_offset_deg - jump)
        if not e.yaw_step:
            e.yaw_step = True
            self.counters.yaw_steps += 1

    def _coast_variance(self, t: float) -> None:
        """Grow the horizontal position variance while coasting on an unverified flow
        (see the module docstring): sigma grows by drift * (coast time - grace) in
        total, i.e. by drift * dt per packet, added to the standard deviation."""
        c = self.ctx
        drift = self.noise.flow_unverified_drift_m_s
        if c.t_vision is None or c.t is None or drift <= 0.0 or self.flow_verified:
            return
        coast_s = t - c.t_vision - COAST_GRACE_S
        dt = min(t - c.t, coast_s)
        if dt <= 0.0:
            return
        P = self.ekf.P
        for i in (X, Y):
            sigma = math.sqrt(max(P[i, i], 0.0))
            P[i, i] = (sigma + drift * dt) ** 2

    def _apply_vision(self, e: VisionEntry) -> None:
        m = sensors.visual_measurement(self.ekf.x, e.position_m, e.yaw_deg, e.R_position, self.noise.vision_yaw_deg)
        if not e.action:
            e.mahalanobis = math.sqrt(max(0.0, self.ekf.mahalanobis2(m)))
            if e.mahalanobis <= self.noise.vision_gate_sigma:
                e.action = "fuse"
                self._reject_streak.clear()
                self.counters.vision_fused += 1
            else:
                self._reject_streak.append(m.z - m.hx)
                streak = np.array(self._reject_streak)
                spread = float(np.max(np.std(streak[:, :3], axis=0)))
                if len(streak) >= self.noise.reanchor_after and spread <= self.noise.reanchor_spread_m:
                    e.action = "reanchor"
                    self._reject_streak.clear()
                    self.counters.vision_reanchored += 1
                else:
                    e.action = "reject"
                    self.counters.vision_rejected += 1
                    if len(self._reject_streak) >= self.noise.reanchor_after:
                        self._reject_streak.pop(0)
            self.last_vision_action = e.action
        if e.action == "reject":
            return
        if e.action == "reanchor":
            # forget position and yaw, keep velocities and attitude (navdata still good)
            self.ekf.inflate([X, Y, Z, YAW], 1e4)
            m = sensors.visual_measurement(self.ekf.x, e.position_m, e.yaw_deg, e.R_position,
                                           self.noise.vision_yaw_deg)
        z_before, yaw_before = float(self.ekf.x[Z]), float(self.ekf.x[YAW])
        self.ekf.update(m)
        self.ctx.t_vision = e.t if self.ctx.t_vision is None else max(self.ctx.t_vision, e.t)
        # ultrasonic and navdata yaw are relative sensors: move their offsets with the
        # visual correction, or the next navdata would pull the filter back
        x = self.ekf.x
        dz = float(x[Z]) - z_before
        self.ctx.z_m += dz
        self.ctx.altitude_offset_m += dz
        self.ctx.yaw_offset_deg = wrap_deg(self.ctx.yaw_offset_deg + wrap_deg(float(x[YAW]) - yaw_before))

    # ------------------------------------------------------------- odometry
    def _odometry(self, e: NavEntry) -> None:
        """Metric position from navdata alone (body velocities rotated by the filter's
        yaw, altitude increments without floor steps), for the scale estimator."""
        if self._odom_t:
            dt = e.t - self._odom_t[-1]
            psi = math.radians(self.ekf.x[YAW])
            self._odom[0] += dt * (e.vx_m_s * math.sin(psi) + e.vy_m_s * math.cos(psi))
            self._odom[1] += dt * (e.vx_m_s * math.cos(psi) - e.vy_m_s * math.sin(psi))
            if not e.floor_step:
                self._odom[2] += e.altitude_m - self._odom_alt
        self._odom_alt = e.altitude_m
        self._odom_t.append(e.t)
        self._odom_p.append(self._odom.copy())

    def odometry_at(self, t: float) -> np.ndarray | None:
        """Interpolated navdata odometry position at time t (None outside the history)."""
        i = bisect.bisect_left(self._odom_t, t)
        if i <= 0 or i >= len(self._odom_t):
            return self._odom_p[-1].copy() if self._odom_t and i == len(self._odom_t) and t - self._odom_t[-1] < 0.02 else None
        t0, t1 = self._odom_t[i - 1], self._odom_t[i]
        a = (t - t0) / (t1 - t0) if t1 > t0 else 1.0
        return (1 - a) * self._odom_p[i - 1] + a * self._odom_p[i]

    def navdata_at(self, t: float) -> NavEntry | None:
        """The newest navdata packet at or before t still in the history."""
        i = bisect.bisect_right(self._snap_t, t) - 1
        return None if i < 0 else self._snaps[i][3]

    def state_at(self, t: float) -> np.ndarray | None:
        """The filter state saved at the newest navdata at or before t."""
        i = bisect.bisect_right(self._snap_t, t) - 1
        return None if i < 0 else self._snaps[i][0].ravel().copy()

    # --------------------------------------------------------------- housekeeping
    def _trim(self) -> None:
        """Drop what is older than the history (keep one snapshot before it)."""
        limit = self.t_now - self.history_s
        i = bisect.bisect_left(self._snap_t, limit) - 1
        if i > 32:
            del self._snap_t[:i], self._snaps[:i]
        k = bisect.bisect_right(self._entry_t, self._snap_t[0]) if self._snap_t else 0
        if k > 32:
            del self._entry_t[:k], self._entries[:k]
        o = bisect.bisect_left(self._odom_t, limit - 4.0 * self.history_s - 10.0) - 1
        if o > 256:
            del self._odom_t[:o], self._odom_p[:o]

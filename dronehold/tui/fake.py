"""An in-memory stand-in for `dronehold.client.AsyncClient` and fixed telemetry,
for the TUI's tests, its frame-rate benchmark (`python3 -m dronehold.bench.tui`)
and trying the TUI without a daemon (`dronehold tui --fake`).

`FakeClient` has the AsyncClient's methods: `request` records every request
(and answers ok, or times out with DroneholdError while `silent`), and
`next_telemetry` returns what `feed()` queued. `sample_telemetry(step)` is a
deterministic flight: a drone circling out from the start with a HOLD point,
a synthetic camera image and tracked points; `sample_map_view(n)` a map of `n`
points on the walls and floor of a room with six keyframes, as the daemon's
map summary (made by the daemon's own MapSummarizer).
"""

from __future__ import annotations

import asyncio
import math
from functools import lru_cache

import numpy as np

from dronehold.errors import DroneholdError
from dronehold.geometry import T_world_from_cam
from dronehold.mapview import MapSummarizer
from dronehold.messages import Event, MapUpdate, MapView, OperatorReply, Telemetry

THUMB_W, THUMB_H = 80, 45
MAP_EVERY = 5                       # autofeed: one map summary every 5 telemetries (2 Hz at 10 Hz)


class FakeClient:
    def __init__(self, autofeed_hz: float = 0.0, map_points: int = 0) -> None:
        self.autofeed_hz = autofeed_hz   # > 0: next_telemetry makes sample_telemetry at this rate itself
        self.map_points = map_points     # > 0: the autofeed adds sample_map_view(map_points) summaries
        self._step = 0
        self.requests: list[tuple[str, dict]] = []
        self.silent = False             # True: every request times out (a dead daemon)
        self.refuse: dict[str, str] = {}    # action -> error text of a refused request
        self.closed = False
        self.t_fed: list[float] = []    # loop time each message was fed / taken (benchmark lag)
        self.t_taken: list[float] = []
        self._queue: asyncio.Queue | None = None

    def _q(self) -> asyncio.Queue:
        if self._queue is None:
            self._queue = asyncio.Queue()
        return self._queue

    def feed(self, msg: Telemetry | MapView | Event) -> None:
        self.t_fed.append(asyncio.get_running_loop().time())
        self._q().put_nowait(msg)

    def pending(self) -> int:
        return self._q().qsize()

    async def request(self, action: str, timeout_s: float = 1.0, **args) -> OperatorReply:
        self.requests.append((action, dict(args)))
        await asyncio.sleep(0)
        if self.silent:
            raise DroneholdError(f"{action}: no reply from the daemon within {timeout_s:g} s")
        if action in self.refuse:
            return OperatorReply(request_id=str(len(self.requests)), ok=False, error=self.refuse[action])
        return OperatorReply(request_id=str(len(self.requests)), ok=True)

    async def next_telemetry(self, timeout_s: float) -> Telemetry | MapView | Event | None:
        if self.autofeed_hz > 0 and self._q().empty():
            await asyncio.sleep(1.0 / self.autofeed_hz)
            self._step += 1
            if self.map_points and self._step % MAP_EVERY == 1:
                self._q().put_nowait(sample_map_view(self.map_points, self._step / self.autofeed_hz))
            return sample_telemetry(self._step, self.autofeed_hz)
        try:
            msg = await asyncio.wait_for(self._q().get(), timeout_s)
        except asyncio.TimeoutError:
            return None
        self.t_taken.append(asyncio.get_running_loop().time())
        return msg

    def close(self) -> None:
        self.closed = True

    def actions(self) -> list[str]:
        return [a for a, _ in self.requests]


def sample_thumbnail(step: int) -> bytes:
    """A textured gray image that shifts with `step` (so frames differ)."""
    yy, xx = np.mgrid[0:THUMB_H, 0:THUMB_W]
    img = 128 + 60 * np.sin((xx + step) / 6.0) * np.cos(yy / 5.0) + 40 * ((xx // 10 + yy // 9) % 2)
    return np.clip(img, 0, 255).astype(np.uint8).tobytes()


def sample_telemetry(step: int, hz: float = 10.0) -> Telemetry:
    """Telemetry `step` of a deterministic flight at `hz`: a spiral out from the
    start, HOLD engaged at step 20 (and held to the current point after 40)."""
    t = step / hz

    def pos(k: int) -> tuple[float, float]:
        a = k / hz * 0.6
        r = 0.25 * k / hz         # metres: leaves the 1 m minimum scale after ~4 s
        return r * math.sin(a), r * math.cos(a)

    x, y = pos(step)
    xp, yp = pos(max(step - 1, 0))
    yaw = math.degrees(math.atan2(x - xp, y - yp)) if step else 0.0
    traj: list[float] = []
    for k in range(max(0, step - 300), step + 1):
        traj += list(pos(k))
    holds = list(pos(20)) if step >= 20 else []
    hold_point = [*pos(20), 1.0, 0.0] if 20 <= step < 40 else []
    mode = "HOLD" if 20 <= step < 40 else "MANUAL"
    pts = []
    for i in range(40):
        pts += [float((i * 97 + step * 3) % 640), float((i * 53) % 360)]
    return Telemetry(
        t=t, seq=step, mode=mode, flight_state="hovering" if mode == "HOLD" else "flying",
        state={"x": x, "y": y, "z": 1.0 + 0.1 * math.sin(t), "vx": (x - xp) * hz, "vy": (y - yp) * hz, "vz": 0.0,
               "roll_deg": 2.0 * math.sin(t), "pitch_deg": -3.0 * math.cos(t), "yaw_deg": yaw,
               "scale": 1.02, "scale_confidence": 0.75, "vision": "good"},
        hold_point=hold_point, hold_history=holds, trajectory=traj, quality="good",
        map_points=400 + step, keyframes=5 + step // 50, points_2d=pts, battery_pct=max(100 - step // 60, 0),
        link_ok=True, latency_ms={"frame_to_command_p50": 182.0}, failsafes=[],
        thumbnail=sample_thumbnail(step), thumbnail_size=[THUMB_W, THUMB_H])


def sample_map_update(n_points: int, map_id: int = 1) -> MapUpdate:
    """A full map of `n_points` points (fixed seed) on the four walls and the floor
    of an 8 x 8 x 3 m room centred on the start, and six keyframes at 1 m height
    around the start looking outwards, in a map frame equal to the world frame."""
    rng = np.random.default_rng(19)
    wall = rng.integers(0, 5, n_points)                # 0..3 walls, 4 floor
    u, v = rng.uniform(-4.0, 4.0, n_points), rng.uniform(0.0, 3.0, n_points)
    xyz = np.select([wall[:, None] == k for k in range(5)],
                    [np.stack([u, np.full(n_points, 4.0), v], 1), np.stack([u, np.full(n_points, -4.0), v], 1),
                     np.stack([np.full(n_points, 4.0), u, v], 1), np.stack([np.full(n_points, -4.0), u, v], 1),
                     np.stack([u, rng.uniform(-4.0, 4.0, n_points), np.zeros(n_points)], 1)])
    kfs = []
    for i in range(6):
        T = T_world_from_cam(np.array([0.3 * math.sin(i), 0.3 * math.cos(i), 1.0]), 0.0, 0.0, math.radians(60 * i), 0.2)
        kfs.append({"id": i, "T_map_from_cam": [float(v) for v in T.ravel()], "width": 0, "height": 0, "image": b""})
    return MapUpdate(t=0.0, map_id=map_id, version=1, reset=True, keyframes=kfs,
                     point_ids=list(range(n_points)), point_xyz=[float(v) for v in xyz.ravel()],
                     world_from_map=[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])


def sample_map_view(n_points: int, t: float = 0.0) -> MapView:
    """The daemon's full map summary of `sample_map_update(n_points)` at time t."""
    return _full_summary(n_points).replace(t=t)


@lru_cache(maxsize=4)
def _full_summary(n_points: int) -> MapView:
    """Made once per size: `tui --fake` and the benchmark feed it every half second."""
    summarizer = MapSummarizer(max_points=max(n_points, 1))
    summarizer.apply(sample_map_update(n_points))
    view = summarizer.summary(0.0)
    assert view is not None
    return view

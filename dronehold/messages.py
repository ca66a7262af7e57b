"""Every message exchanged between stages, defined once, with its msgpack encoding.

A message is a frozen dataclass. On the wire it is one msgpack map (one ZeroMQ
frame, images included as bytes — CONFLATE subscribers would lose the header of
a multipart message) holding `v` (schema version), `type` (the class's TYPE),
`t` (capture time on the host monotonic clock, seconds; in lockstep the
simulator's clock), `seq` (per-publisher counter, stamped by the process
runtime per message type; stages leave it 0) and the payload fields.

`decode(data)` validates the version, the type and every field's type; anything
malformed raises `MessageError` — never another exception — so a stage can
count and drop bad input. Numbers: a float field accepts an int; sequences are
lists of numbers (no numpy arrays on the wire — convert with `.tolist()`).

Flow (see docs/architecture.md):
  link      -> Navdata, Frame, LinkBytes (recorder), Event
  tracker   -> VisualPose, Keyframe (to the mapper)
  mapper    -> MapUpdate (to the tracker's replica), Event
  ekf       -> State (now), PredictedState (now + control delay)
  controller-> Command (to the link), Event
  api       -> OperatorRequest (to stages), Telemetry and MapView (to operators); OperatorReply back
  every stage -> Heartbeat
  a restarted stage -> StageJoined; the owners of what it needs -> Snapshot (docs/restart.md)
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack

from dronehold.errors import MessageError

SCHEMA_VERSION = 1

_REGISTRY: dict[str, type["Message"]] = {}


@dataclass(frozen=True, kw_only=True)
class Message:
    TYPE: ClassVar[str] = ""
    t: float = 0.0          # capture time, host monotonic seconds (simulated time in lockstep)
    seq: int = 0            # per-publisher sequence number (the runtime's to stamp)

    def __init_subclass__(cls, **kw: Any) -> None:
        super().__init_subclass__(**kw)
        if cls.TYPE:
            if cls.TYPE in _REGISTRY:
                raise TypeError(f"message type {cls.TYPE!r} defined twice")
            _REGISTRY[cls.TYPE] = cls

    def replace(self, **changes: Any) -> "Message":
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        # a frozen dataclass's __dict__ holds exactly its fields, in their order (copied in C)
        d = dict(self.__dict__)
        d["type"] = self.TYPE
        d["v"] = SCHEMA_VERSION
        return d


# ----------------------------------------------------------------------------- link

@dataclass(frozen=True, kw_only=True)
class Navdata(Message):
    """One navdata packet, decoded and converted to SI units / degrees at the link.
    Body velocities: vx forward, vy right, vz up (from the bottom-camera optical flow)."""
    TYPE: ClassVar[str] = "navdata"
    t_arrival: float = 0.0      # host time the packet arrived (t = arrival - navdata delay)
    drone_seq: int = 0          # the drone's packet sequence number
    state: int = 0              # drone_state bits (see dronehold.protocol.navdata.StateBits)
    ctrl_state: int = 0         # (major << 16) | minor
    battery_pct: int = 0
    roll_deg: float = 0.0       # phi, positive = right side down
    pitch_deg: float = 0.0      # theta, negative = nose down
    yaw_deg: float = 0.0        # psi, clockwise positive, [-180, 180)
    altitude_m: float = 0.0     # ultrasonic, above the floor below
    vx_m_s: float = 0.0
    vy_m_s: float = 0.0
    vz_m_s: float = 0.0
    drone_time_s: float = 0.0   # the drone's own clock (time option), 0 in demo mode
    demo: bool = True           # demo mode packet (15 Hz) vs full mode (200 Hz)
    options: list[int] = field(default_factory=list)   # option tags present
    magneto_heading_deg: float = 0.0   # full mode: fused heading from the magneto option
    wind_speed_m_s: float = 0.0        # full mode: the firmware's wind estimate


@dataclass(frozen=True, kw_only=True)
class Frame(Message):
    """One decoded front-camera image, grayscale, row-major bytes.
    t = estimated capture time (arrival - video delay, de-jittered)."""
    TYPE: ClassVar[str] = "frame"
    t_arrival: float = 0.0
    frame_number: int = 0       # the drone's PaVE frame number
    drone_timestamp_ms: int = 0
    width: int = 0
    height: int = 0
    image: bytes = b""          # width*height bytes, uint8 gray


@dataclass(frozen=True, kw_only=True)
class LinkBytes(Message):
    """Raw bytes crossing the link boundary, for the recorder and replay:
    channel "navdata" (one UDP datagram), "video" (one PaVE record: header +
    payload), "at" (one AT datagram sent), "control" (TCP 5559 text).
    t = t_arrival (host monotonic) for inbound, send time for outbound."""
    TYPE: ClassVar[str] = "link_bytes"
    channel: str = ""
    data: bytes = b""


# --------------------------------------------------------------------------- vision

@dataclass(frozen=True, kw_only=True)
class VisualPose(Message):
    """The tracker's camera pose for one frame, in the map frame (map units).
    t = the frame's capture time."""
    TYPE: ClassVar[str] = "visual_pose"
    frame_number: int = 0
    t_arrival: float = 0.0              # when the frame arrived at the link
    quality: str = "lost"               # "good" | "bad" | "lost"
    T_map_from_cam: list[float] = field(default_factory=list)   # 16 floats, row-major 4x4
    covariance: list[float] = field(default_factory=list)       # 36 floats, 6x6 (tx ty tz rx ry rz), map units / rad
    n_found: int = 0
    n_searched: int = 0
    map_id: int = 0                     # which map (changes on re-initialisation)
    map_points: int = 0
    keyframes: int = 0
    points_2d: list[float] = field(default_factory=list)  # x0, y0, x1, y1, ... of matched points (pixels)
    corners_per_level: list[int] = field(default_factory=list)


@dataclass(frozen=True, kw_only=True)
class Keyframe(Message):
    """A frame the tracker hands to the mapper to become a keyframe."""
    TYPE: ClassVar[str] = "keyframe"
    frame_number: int = 0
    reason: str = "auto"                # "user" | "auto" | "coverage" | "init"
    width: int = 0
    height: int = 0
    image: bytes = b""
    T_map_from_cam: list[float] = field(default_factory=list)   # tracker's pose (empty before a map exists)
    quality: str = "lost"


@dataclass(frozen=True, kw_only=True)
class MapUpdate(Message):
    """A delta to the tracker's map replica (or a full map when reset is true).

    Keyframe records: {"id", "T_map_from_cam" (16 floats), "width", "height", "image" (bytes)}.
    Point arrays are parallel: point_ids[i], point_xyz[3i:3i+3] (map frame),
    point_keyframe[i] (source keyframe id), point_level[i] (pyramid level of the
    patch), point_uv[2i:2i+2] (level-0 pixel position in the source keyframe).
    `world_from_map` = [s, qx, qy, qz, qw, tx, ty, tz]: the anchor that puts the
    map into the EKF's world frame (see dronehold.frames)."""
    TYPE: ClassVar[str] = "map_update"
    map_id: int = 0
    version: int = 0
    reset: bool = False
    keyframes: list[dict] = field(default_factory=list)
    keyframe_poses: list[dict] = field(default_factory=list)   # {"id", "T_map_from_cam"} after BA
    point_ids: list[int] = field(default_factory=list)
    point_xyz: list[float] = field(default_factory=list)
    point_keyframe: list[int] = field(default_factory=list)
    point_level: list[int] = field(default_factory=list)
    point_uv: list[float] = field(default_factory=list)
    removed_point_ids: list[int] = field(default_factory=list)
    world_from_map: list[float] = field(default_factory=list)


# ------------------------------------------------------------------------------ ekf

@dataclass(frozen=True, kw_only=True)
class State(Message):
    """The EKF's estimate at time t, in the world frame (x right, y forward, z up at
    yaw 0; origin where the map was initialised), metres and degrees."""
    TYPE: ClassVar[str] = "state"
    x: float = 0.0
    y: float = 0.0
    z: float = 0.0
    vx: float = 0.0             # world-frame velocity, m/s
    vy: float = 0.0
    vz: float = 0.0
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    yaw_deg: float = 0.0
    yaw_rate_deg_s: float = 0.0
    covariance: list[float] = field(default_factory=list)   # 10x10 row-major, or empty
    vision: str = "lost"        # quality of the vision the filter is using: good | bad | lost
    scale: float = 1.0          # effective metres per map unit (anchor x estimator): what vision is scaled by
    scale_sigma: float = 0.0    # its 1-sigma uncertainty, metres per map unit
    scale_confidence: float = 0.0   # 0..1: the estimator's probability that `scale` is within 3 %
    flying: bool = False
    battery_pct: int = 0
    source_t: float = 0.0       # time of the newest measurement folded in
    # what the horizontal velocity rests on (the disturbance observer learns only from a
    # velocity that sees the world); absent in recordings made before these fields:
    # "unverified" and 0.0, which the observer treats as "do not learn"
    flow: str = "unverified"    # the EKF's optical-flow check: locked | unverified | suspect (undecided, misses so far) | unlocked (misses the motion)
    vision_fused_t: float = 0.0  # capture time of the newest visual pose fused (0.0: none yet)
    pose_t_arrival: float = 0.0   # when that pose's frame arrived at the link (latency accounting)


@dataclass(frozen=True, kw_only=True)
class PredictedState(State):
    """The state predicted to t = now + control delay (when the next command acts),
    with the queued commands applied. The controller steers on this."""
    TYPE: ClassVar[str] = "predicted_state"
    horizon_s: float = 0.0      # t - now


# ------------------------------------------------------------------------ controller

COMMAND_KINDS = ("move", "hover", "takeoff", "land", "emergency", "ftrim", "calib")


@dataclass(frozen=True, kw_only=True)
class Command(Message):
    """What the link should send. "move": PCMD flag 1 with the four values in
    [-1, 1]; "hover": PCMD flag 0; the others map to REF/FTRIM/CALIB."""
    TYPE: ClassVar[str] = "command"
    kind: str = "hover"
    roll: float = 0.0           # + = right
    pitch: float = 0.0          # - = nose down = forward
    gaz: float = 0.0            # + = up
    yaw: float = 0.0            # + = clockwise
    mode: str = "MANUAL"        # controller mode that produced it
    cause: str = ""             # why (failsafe name, operator request id, ...)
    state_t: float = 0.0        # t of the state it was computed from (latency accounting)
    frame_t_arrival: float = 0.0  # arrival time of the newest frame behind that state
    target: list[float] = field(default_factory=list)  # x, y, z, yaw_deg the mode steers to (HOLD/GOTO), else empty
    send_now: bool = False      # made on the first state after a new visual pose: the link sends it at once, not at its next slot


# ---------------------------------------------------------------------------- operator

REQUEST_ACTIONS = ("takeoff", "land", "emergency", "ftrim", "hold", "goto", "teleop",
                   "keyframe", "init_map", "set_gains", "status", "ping")


@dataclass(frozen=True, kw_only=True)
class OperatorRequest(Message):
    """A request from the TUI, teleop or a script. `args` by action:
    hold {"on": bool}; goto {"x","y","z","yaw_deg"}; teleop {"roll","pitch","gaz","yaw"};
    set_gains {"axis": "xy|z|yaw", "pid": [P, I, D]}; the others none."""
    TYPE: ClassVar[str] = "operator_request"
    request_id: str = ""
    client: str = ""
    action: str = "ping"
    args: dict = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class OperatorReply(Message):
    TYPE: ClassVar[str] = "operator_reply"
    request_id: str = ""
    ok: bool = True
    error: str = ""
    result: dict = field(default_factory=dict)


@dataclass(frozen=True, kw_only=True)
class Telemetry(Message):
    """What an operator sees, ~10 Hz. `state` is a State's fields as a dict;
    `events` the newest events as dicts; `trajectory` recent x, y pairs."""
    TYPE: ClassVar[str] = "telemetry"
    mode: str = "MANUAL"
    flight_state: str = "unknown"       # ctrl_state name: landed, flying, hovering, ...
    state: dict = field(default_factory=dict)
    hold_point: list[float] = field(default_factory=list)      # x, y, z, yaw_deg or empty
    hold_history: list[float] = field(default_factory=list)    # x0, y0, x1, y1, ... every HOLD point
    waypoint: list[float] = field(default_factory=list)
    trajectory: list[float] = field(default_factory=list)      # x0, y0, x1, y1, ...
    quality: str = "lost"
    map_points: int = 0
    keyframes: int = 0
    points_2d: list[float] = field(default_factory=list)      # tracked points, full-image pixels (640x360)
    battery_pct: int = 0
    link_ok: bool = False
    latency_ms: dict = field(default_factory=dict)             # {"frame_to_command_p50": ..., ...}
    failsafes: list[str] = field(default_factory=list)         # active failsafe names
    events: list[dict] = field(default_factory=list)
    thumbnail: bytes = b""                                     # small gray camera image
    thumbnail_size: list[int] = field(default_factory=list)    # [width, height]
    stages: dict = field(default_factory=dict)                 # name -> {"alive", "cpu", "rate_hz", ...}


@dataclass(frozen=True, kw_only=True)
class MapView(Message):
    """The operator's picture of the map (api -> operators and the recorder),
    made by `dronehold.mapview.MapSummarizer`: at most `[runtime] map_view_points`
    points, sent at most `map_view_hz` and only when the map changed, as deltas on
    the previous summary (`number` - 1) with a full one every few seconds for
    clients that join late. Points are in the map frame, float32 little-endian
    x y z per id; keyframe poses are float32 3x4 rows of T_map_from_cam;
    `world_from_map` (8 numbers, see dronehold.frames) and the EKF's `scale` put
    both into the world frame."""
    TYPE: ClassVar[str] = "map_view"
    map_id: int = 0
    number: int = 0                     # summaries of this map so far; a delta applies to number - 1
    full: bool = False                  # True: replaces what the client holds
    point_ids: list[int] = field(default_factory=list)      # added or moved points
    point_xyz: bytes = b""
    removed_point_ids: list[int] = field(default_factory=list)
    keyframe_ids: list[int] = field(default_factory=list)   # every keyframe shown (always complete)
    keyframe_poses: bytes = b""
    world_from_map: list[float] = field(default_factory=list)
    scale: float = 1.0
    points_total: int = 0               # points in the map (more than shown when over the bound)


# ------------------------------------------------------------------------------ health

@dataclass(frozen=True, kw_only=True)
class Event(Message):
    """Something an operator should know: failsafe on/off, keyframe added, error."""
    TYPE: ClassVar[str] = "event"
    source: str = ""
    kind: str = ""              # e.g. "failsafe", "keyframe", "error", "info"
    name: str = ""              # e.g. "stale_state", "link_lost"
    active: bool = True         # a failsafe turning on (true) or off (false)
    text: str = ""
    severity: str = "info"      # info | warning | error | critical


def event(source: str, t: float, name: str, text: str, *, kind: str = "info", severity: str = "info",
          active: bool = True) -> Event:
    """The one way to build an Event: who, when, which, what; the rest by keyword
    (positional kind/severity came in a different order in every stage). `seq` is
    the runtime's to stamp."""
    return Event(t=t, source=source, kind=kind, name=name, active=active, text=text, severity=severity)


@dataclass(frozen=True, kw_only=True)
class Heartbeat(Message):
    TYPE: ClassVar[str] = "heartbeat"
    stage: str = ""
    pid: int = 0
    cpu_s: float = 0.0          # process CPU time so far
    msgs_in: int = 0
    msgs_out: int = 0
    dropped: int = 0            # malformed or overflowed input
    info: dict = field(default_factory=dict)


# ------------------------------------------------------------------------------ resume

@dataclass(frozen=True, kw_only=True)
class StageJoined(Message):
    """A restarted stage announces itself (repeated until its snapshots came, see
    dronehold.stage): the stages named in `sources` answer with a Snapshot."""
    TYPE: ClassVar[str] = "stage_joined"
    stage: str = ""
    pid: int = 0
    sources: list[str] = field(default_factory=list)


@dataclass(frozen=True, kw_only=True)
class Snapshot(Message):
    """What `source` holds of the state the restarted `stage` (process `pid`) lost:
    a stage-specific map (`Stage.snapshot`), empty when the source has nothing."""
    TYPE: ClassVar[str] = "snapshot"
    stage: str = ""
    pid: int = 0
    source: str = ""
    state: dict = field(default_factory=dict)


# ------------------------------------------------------------------------- ground truth

@dataclass(frozen=True, kw_only=True)
class Truth(Message):
    """The simulator's true state, for benchmarks and recordings ONLY: no pipeline
    stage may consume it (the recorder stores it so `dronehold log export` can
    write ground truth next to the estimate). World frame as in State; radians.
    t is on the clock of the States it is compared with: the host monotonic clock
    from `dronehold sim` (sim_t = the simulator's own time, t - sim_t = its start),
    the simulated clock in lockstep (sim_t unused, 0)."""
    TYPE: ClassVar[str] = "truth"
    position_m: list[float] = field(default_factory=list)     # x, y, z
    velocity_m_s: list[float] = field(default_factory=list)
    roll: float = 0.0
    pitch: float = 0.0
    yaw: float = 0.0
    sim_t: float = 0.0          # the simulator's clock (seconds since it started), real-time server only
    flying: bool = False        # the simulated firmware says airborne


# ----------------------------------------------------------------------------- codec

_WIRE_NUMBERS = {float: frozenset((int, float)), int: frozenset((int,))}   # what msgpack gives for a float / int field


def _valid(tp: Any, value: Any) -> bool:
    return _checker(tp)(value)


def _checker(tp: Any) -> typing.Callable[[Any], bool]:
    """A field type -> the function that says whether a decoded value fits it
    (built once per field: decoding is the bus's per-message cost)."""
    origin = typing.get_origin(tp)
    if origin is list:
        (item,) = typing.get_args(tp) or (Any,)
        exact = _WIRE_NUMBERS.get(item)
        check_item = _checker(item)

        def check_list(value: Any) -> bool:
            if not isinstance(value, list):
                return False
            # fast path for number lists (covariances, point arrays): exact wire types, no per-item recursion
            if exact is not None and exact.issuperset(map(type, value)):
                return True
            return all(check_item(v) for v in value)
        return check_list
    if origin is dict or tp is dict:
        return lambda value: isinstance(value, dict) and all(isinstance(k, str) for k in value)
    if tp is Any:
        return lambda value: True
    if tp is float:
        return lambda value: type(value) is float or (isinstance(value, (int, float)) and not isinstance(value, bool))
    if tp is int:
        return lambda value: isinstance(value, int) and not isinstance(value, bool)
    return lambda value: isinstance(value, tp)


_HINTS: dict[type, dict[str, Any]] = {}
# class -> {field: (types accepted without a call, check, is_float)}: from_dict's per-field work,
# resolved once per class
_FIELD_CHECKS: dict[type, dict[str, tuple[frozenset, typing.Callable[[Any], bool], bool]]] = {}
_EXACT = {float: frozenset((float, int)), int: frozenset((int,)), str: frozenset((str,)), bool: frozenset((bool,))}


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _field_checks(cls: type) -> dict[str, tuple[frozenset, typing.Callable[[Any], bool], bool]]:
    checks = _FIELD_CHECKS.get(cls)
    if checks is None:
        hints = _hints(cls)
        checks = {f.name: (_EXACT.get(hints[f.name], frozenset()), _checker(hints[f.name]), hints[f.name] is float)
                  for f in dataclasses.fields(cls)}
        _FIELD_CHECKS[cls] = checks
    return checks


def encode(msg: Message, seq: int | None = None) -> bytes:
    """One message -> msgpack bytes (a single ZeroMQ frame); `seq` replaces the
    message's own (the process runtime stamps it without copying the message)."""
    d = msg.to_dict()
    if seq is not None:
        d["seq"] = seq
    try:
        return msgpack.packb(d, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:
        raise MessageError(f"cannot encode {msg.TYPE}: {exc} (convert numpy values with .tolist()/float())") from None


def from_dict(d: Any) -> Message:
    if not isinstance(d, dict):
        raise MessageError(f"a message is a map, got {type(d).__name__}")
    if d.get("v") != SCHEMA_VERSION:
        raise MessageError(f"schema version {d.get('v')!r} is not {SCHEMA_VERSION}")
    name = d.get("type")
    cls = _REGISTRY.get(name) if isinstance(name, str) else None
    if cls is None:
        raise MessageError(f"unknown message type {name!r}")
    checks = _field_checks(cls)
    kwargs = {}
    for key, value in d.items():
        if key in ("v", "type"):
            continue
        entry = checks.get(key)
        if entry is None:
            raise MessageError(f"{name}: unknown field {key!r}")
        exact, check, is_float = entry
        if type(value) not in exact and not check(value):
            tp = _hints(cls)[key]
            raise MessageError(f"{name}.{key}: expected {getattr(tp, '__name__', tp)}, got {type(value).__name__}")
        if is_float:
            value = float(value)
        kwargs[key] = value
    return cls(**kwargs)


def decode(data: bytes) -> Message:
    """msgpack bytes -> a validated message; anything else raises MessageError."""
    try:
        d = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises many types (ExtraData, FormatError, ValueError, ...)
        raise MessageError(f"not a msgpack message: {type(exc).__name__}: {exc}") from None
    return from_dict(d)


def header(data: bytes) -> tuple[str, float, int]:
    """An encoded message's (type, t, seq) without building it (a pass-through stage
    stores the bytes as they came): a msgpack map of this schema version and a known
    type with a number t and an int seq; MessageError otherwise. Its other fields
    are not checked."""
    try:
        d = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # as in decode
        raise MessageError(f"not a msgpack message: {type(exc).__name__}: {exc}") from None
    if not isinstance(d, dict) or d.get("v") != SCHEMA_VERSION or d.get("type") not in _REGISTRY:
        raise MessageError("not a message of this schema version and a known type")
    t, seq = d.get("t", 0.0), d.get("seq", 0)
    if not (_valid(float, t) and _valid(int, seq)):
        raise MessageError(f"{d['type']}: t must be a number and seq an int")
    return d["type"], float(t), seq


def message_types() -> dict[str, type[Message]]:
    return dict(_REGISTRY)

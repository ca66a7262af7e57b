"""`dronehold log export FILE --foxglove OUT.mcap`: a recording rewritten as
JSON channels with Foxglove's well-known schemas, so Foxglove opens it with
nothing to configure (its 3D panel finds the poses, the point cloud and the
keyframes in the "world" frame, its Image panel the camera, its Log panel the
events, its Plot panel the numeric series).

Channels (all message_encoding "json", schema_encoding "jsonschema"; times are
the recording's clock, host monotonic or simulated in lockstep):

| topic               | schema                   | from |
| /estimate/pose      | foxglove.PoseInFrame     | every EKF State: the body in the world frame |
| /truth/pose         | foxglove.PoseInFrame     | the simulator's Truth (simulator recordings only) |
| /camera/front       | foxglove.CompressedImage | the PaVE records decoded (H.264), JPEG at ≤ image_hz |
| /map/points         | foxglove.PointCloud      | every map summary (MapView): x y z float32, world frame |
| /map/keyframes      | foxglove.PosesInFrame    | the keyframes' camera poses with each map summary |
| /events             | foxglove.Log             | every Event (failsafes on/off, keyframes, errors) |
| /hold/deviation     | dronehold.HoldDeviation  | distance to the hold point during HOLD (source truth / estimate, see flight.py) |
| /estimate/scale     | dronehold.Scale          | the EKF's metres per map unit and its confidence |
| /tracking/quality   | dronehold.TrackingQuality| the tracker's quality (2 good, 1 bad, 0 lost) and counts |
| /latency            | dronehold.Latency        | frame arrival -> command and state -> command, ms |

The foxglove.* schemas follow Foxglove's published JSON schemas (the fields
this export writes; the optional rest is left out); bytes are base64 strings as
their JSON encoding wants. The dronehold.* ones are plain JSON schemas of
numbers, which Foxglove plots by field path (e.g. /hold/deviation.truth_xy_m).
"""

from __future__ import annotations

import base64
import json
import math
from pathlib import Path

import cv2
import numpy as np
from mcap.writer import CompressionType, Writer

from dronehold import __version__
from dronehold.errors import DroneholdError, ProtocolError
from dronehold.geometry import R_world_from_body, quat_from_R
from dronehold.link.video import H264Decoder
from dronehold.mapview import MapScene
from dronehold.protocol import pave
from dronehold.recorder.flight import Flight, load_flight
from dronehold.recorder.mcapfile import RecordingError

WORLD = "world"
CAMERA = "front_camera"
JPEG_QUALITY = 80
LOG_LEVELS = {"debug": 1, "info": 2, "warning": 3, "error": 4, "critical": 5}   # foxglove.LogLevel

# ------------------------------------------------------------------ schemas

_NUMBER = {"type": "number"}
_TIME = {"type": "object", "title": "time",
         "properties": {"sec": {"type": "integer", "minimum": 0},
                        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}


def _xyz(title: str, names: str) -> dict:
    return {"title": title, "type": "object", "properties": {k: _NUMBER for k in names}, "required": list(names)}


_POSE = {"title": "foxglove.Pose", "type": "object",
         "properties": {"position": _xyz("foxglove.Vector3", "xyz"), "orientation": _xyz("foxglove.Quaternion", "xyzw")},
         "required": ["position", "orientation"]}


def _schema(title: str, description: str, properties: dict, required: list[str] | None = None) -> dict:
    return {"title": title, "description": description, "type": "object", "properties": properties,
            "required": required if required is not None else list(properties)}


_NUMERIC_TYPES = [{"title": n, "const": i} for i, n in enumerate(
    ("UNKNOWN", "UINT8", "INT8", "UINT16", "INT16", "UINT32", "INT32", "FLOAT32", "FLOAT64"))]
FLOAT32 = 7

SCHEMAS: dict[str, dict] = {
    "foxglove.PoseInFrame": _schema(
        "foxglove.PoseInFrame", "A timestamped pose for an object or reference frame in 3D space",
        {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE}),
    "foxglove.PosesInFrame": _schema(
        "foxglove.PosesInFrame", "An array of timestamped poses for an object or reference frame in 3D space",
        {"timestamp": _TIME, "frame_id": {"type": "string"}, "poses": {"type": "array", "items": _POSE}}),
    "foxglove.CompressedImage": _schema(
        "foxglove.CompressedImage", "A compressed image",
        {"timestamp": _TIME, "frame_id": {"type": "string"},
         "data": {"type": "string", "contentEncoding": "base64"}, "format": {"type": "string"}}, []),
    "foxglove.PointCloud": _schema(
        "foxglove.PointCloud", "A collection of N-dimensional points",
        {"timestamp": _TIME, "frame_id": {"type": "string"}, "pose": _POSE,
         "point_stride": {"type": "integer", "minimum": 0},
         "fields": {"type": "array", "items": _schema(
             "foxglove.PackedElementField", "A field present within each element in a byte array of packed elements.",
             {"name": {"type": "string"}, "offset": {"type": "integer", "minimum": 0},
              "type": {"title": "foxglove.NumericType", "oneOf": _NUMERIC_TYPES}})},
         "data": {"type": "string", "contentEncoding": "base64"}}),
    "foxglove.Log": _schema(
        "foxglove.Log", "A log message",
        {"timestamp": _TIME,
         "level": {"title": "foxglove.LogLevel", "oneOf": [{"title": n, "const": i} for i, n in enumerate(
             ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL"))]},
         "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
         "line": {"type": "integer", "minimum": 0}}),
    "dronehold.HoldDeviation": _schema(
        "dronehold.HoldDeviation", "Distance from the hold point while the controller is in HOLD, metres",
        {"timestamp": _TIME, "source": {"type": "string"}, "xy_m": _NUMBER, "xyz_m": _NUMBER,
         "dx_m": _NUMBER, "dy_m": _NUMBER, "dz_m": _NUMBER}),
    "dronehold.Scale": _schema(
        "dronehold.Scale", "The EKF's metric scale (metres per map unit) and its confidence (0..1)",
        {"timestamp": _TIME, "scale": _NUMBER, "confidence": _NUMBER}),
    "dronehold.TrackingQuality": _schema(
        "dronehold.TrackingQuality", "The tracker's verdict per frame: level 2 good, 1 bad, 0 lost",
        {"timestamp": _TIME, "quality": {"type": "string"}, "level": {"type": "integer"},
         "n_found": {"type": "integer"}, "n_searched": {"type": "integer"},
         "map_points": {"type": "integer"}, "keyframes": {"type": "integer"}}),
    "dronehold.Latency": _schema(
        "dronehold.Latency", "Latency of the commands made from vision, milliseconds",
        {"timestamp": _TIME, "frame_to_command_ms": _NUMBER, "state_to_command_ms": _NUMBER}),
}

CHANNELS: dict[str, str] = {
    "/estimate/pose": "foxglove.PoseInFrame", "/truth/pose": "foxglove.PoseInFrame",
    "/camera/front": "foxglove.CompressedImage", "/map/points": "foxglove.PointCloud",
    "/map/keyframes": "foxglove.PosesInFrame", "/events": "foxglove.Log",
    "/hold/deviation": "dronehold.HoldDeviation", "/estimate/scale": "dronehold.Scale",
    "/tracking/quality": "dronehold.TrackingQuality", "/latency": "dronehold.Latency",
}


# ------------------------------------------------------------------ messages

def _time(t: float) -> dict:
    t = max(t, 0.0)
    sec = int(math.floor(t))
    return {"sec": sec, "nsec": min(int(round((t - sec) * 1e9)), 999999999)}


def _pose(position, R: np.ndarray) -> dict:
    q = quat_from_R(R)
    return {"position": {"x": float(position[0]), "y": float(position[1]), "z": float(position[2])},
            "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}}


_IDENTITY_POSE = _pose((0.0, 0.0, 0.0), np.eye(3))


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


class _Out:
    """An MCAP writer with one JSON channel per topic, schemas registered on first use."""

    def __init__(self, path: Path) -> None:
        try:
            self._file = open(path, "wb")
        except OSError as exc:
            raise RecordingError(f"{path}: cannot create: {exc.strerror}") from None
        self.writer = Writer(self._file, compression=CompressionType.ZSTD)
        self.writer.start(profile="", library=f"dronehold {__version__}")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def write(self, topic: str, t: float, payload: dict) -> None:
        cid = self._channels.get(topic)
        if cid is None:
            name = CHANNELS[topic]
            sid = self._schemas.get(name)
            if sid is None:
                sid = self.writer.register_schema(name=name, encoding="jsonschema",
                                                  data=json.dumps(SCHEMAS[name]).encode())
                self._schemas[name] = sid
            cid = self.writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            self._channels[topic] = cid
        ns = max(0, int(round(t * 1e9)))
        self.writer.add_message(cid, log_time=ns, publish_time=ns, data=json.dumps(payload).encode())
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def close(self, metadata: dict[str, str]) -> None:
        self.writer.add_metadata("dronehold", metadata)
        self.writer.finish()
        self._file.close()


def _write_poses(out: _Out, f: Flight) -> None:
    for s in f.states:
        R = R_world_from_body(math.radians(s.roll_deg), math.radians(s.pitch_deg), math.radians(s.yaw_deg))
        out.write("/estimate/pose", s.t, {"timestamp": _time(s.t), "frame_id": WORLD, "pose": _pose((s.x, s.y, s.z), R)})
        out.write("/estimate/scale", s.t, {"timestamp": _time(s.t), "scale": s.scale, "confidence": s.scale_confidence})
    for g in f.truth:
        out.write("/truth/pose", g.t, {"timestamp": _time(g.t), "frame_id": WORLD,
                                       "pose": _pose(g.position_m, R_world_from_body(g.roll, g.pitch, g.yaw))})


def _write_deviation(out: _Out, f: Flight) -> None:
    for source in ("truth", "estimate"):
        dev = f.deviation(source)
        for t, (dx, dy, dz), xy, xyz in zip(dev["t"].tolist(), dev["d"].tolist(), dev["xy_m"].tolist(),
                                            dev["xyz_m"].tolist()):
            if math.isfinite(xy):       # in HOLD
                out.write("/hold/deviation", t, {"timestamp": _time(t), "source": source, "xy_m": xy, "xyz_m": xyz,
                                                 "dx_m": dx, "dy_m": dy, "dz_m": dz})


def _write_tracking(out: _Out, f: Flight) -> None:
    q = f.quality_series()
    for i, p in enumerate(f.poses):
        out.write("/tracking/quality", p.t, {"timestamp": _time(p.t), "quality": p.quality, "level": int(q["level"][i]),
                                             "n_found": p.n_found, "n_searched": p.n_searched,
                                             "map_points": p.map_points, "keyframes": p.keyframes})
    lat = f.latency_series()
    for t, fc, sc in zip(lat["t"].tolist(), lat["frame_to_command_ms"].tolist(), lat["state_to_command_ms"].tolist()):
        out.write("/latency", t, {"timestamp": _time(t), "frame_to_command_ms": _finite(fc),
                                  "state_to_command_ms": _finite(sc)})


def _write_events(out: _Out, f: Flight) -> None:
    for ev in f.events:
        head = " ".join(p for p in (ev.kind, ev.name, ("ON" if ev.active else "off") if ev.kind == "failsafe" else "") if p)
        out.write("/events", ev.t, {"timestamp": _time(ev.t), "level": LOG_LEVELS.get(ev.severity, 0),
                                    "message": f"{head}: {ev.text}" if ev.text else head,
                                    "name": ev.source or "daemon", "file": "", "line": 0})


def _write_map(out: _Out, f: Flight) -> None:
    scene = MapScene()
    fields = [{"name": n, "offset": 4 * i, "type": FLOAT32} for i, n in enumerate("xyz")]
    for view in f.map_views:
        if not scene.apply(view):
            continue
        pts = scene.world_points().astype("<f4")
        out.write("/map/points", view.t, {"timestamp": _time(view.t), "frame_id": WORLD, "pose": _IDENTITY_POSE,
                                          "point_stride": 12, "fields": fields,
                                          "data": base64.b64encode(pts.tobytes()).decode()})
        out.write("/map/keyframes", view.t, {"timestamp": _time(view.t), "frame_id": WORLD,
                                             "poses": [_pose(T[:3, 3], T[:3, :3]) for T in scene.keyframe_poses_world()]})


def _write_camera(out: _Out, f: Flight, image_hz: float) -> int:
    """Decode every record (H.264 needs them all); JPEG-encode at most image_hz. Returns undecodable records."""
    decoder = H264Decoder()
    period = 1.0 / image_hz if image_hz > 0 else math.inf
    next_t = -math.inf
    bad = 0
    for rec in f.video:
        try:
            header = pave.parse_header(rec.data)
        except ProtocolError:
            bad += 1
            continue
        payload = rec.data[header.header_size: header.header_size + header.payload_size]
        img = decoder.decode(header, payload)
        if img is None or rec.t < next_t:
            continue
        ok, jpg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            bad += 1
            continue
        next_t = rec.t + period
        out.write("/camera/front", rec.t, {"timestamp": _time(rec.t), "frame_id": CAMERA, "format": "jpeg",
                                           "data": base64.b64encode(jpg.tobytes()).decode()})
    return bad


def export_foxglove(path: str | Path, out_path: str | Path, image_hz: float = 10.0,
                    progress=None) -> dict[str, int]:
    """Write the Foxglove file; returns messages per topic. `progress(fraction, what)` is told how far it got."""
    step = progress or (lambda frac, what: None)
    step(0.0, "reading")
    f = load_flight(path, video=image_hz > 0)
    out = _Out(Path(out_path))
    try:
        for i, (what, fn) in enumerate((("poses", _write_poses), ("deviation", _write_deviation),
                                        ("tracking", _write_tracking), ("events", _write_events), ("map", _write_map))):
            step(0.1 + 0.1 * i, what)
            fn(out, f)
        bad = 0
        if image_hz > 0:
            step(0.6, "camera")
            bad = _write_camera(out, f, image_hz)
    except DroneholdError:
        out.close({"source": str(path), "complete": "false"})
        raise
    out.close({"source": str(path), "undecodable_video_records": str(bad)})
    step(1.0, "done")
    return dict(sorted(out.counts.items()))

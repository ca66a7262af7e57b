"""Flights looked at afterwards (recorder/flight.py, foxglove.py, plot.py): a
lockstep flight recorded with the recorder stage (take off, the reference thesis's map
initialisation, 3 s HOLD) is exported for Foxglove — every channel has its
well-known schema, JSON that validates against it, and sample messages that
say what the recording said — and drawn as the four-panel report.

The lockstep benchmark flight has no ground truth, so the truth channel is
checked on a copy of the recording with Truth messages added (the exporter's
mapping of Truth to a pose; the simulator's truth itself is tested elsewhere)."""

from __future__ import annotations

import base64
import json
import math

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader

from dronehold import config
from dronehold import messages as m
from dronehold.recorder import logtool
from dronehold.recorder.flight import load_flight
from dronehold.recorder.foxglove import CHANNELS, SCHEMAS, export_foxglove
from dronehold.recorder.mcapfile import RecordingWriter, read_messages
from dronehold.recorder.plot import REPORT_SIZE_IN, DPI

TRUTH_OFFSET = (0.05, -0.02, 0.01)


@pytest.fixture(scope="module")
def flight_with_truth(recorded_flight, tmp_path_factory):
    plain, _ = recorded_flight
    path = tmp_path_factory.mktemp("views") / "flight_truth.mcap"
    w = RecordingWriter(path, config.Settings())
    for msg in read_messages(plain):
        w.write(msg)
        if type(msg) is m.State:
            w.write(m.Truth(t=msg.t, position_m=[msg.x + TRUTH_OFFSET[0], msg.y + TRUTH_OFFSET[1], msg.z + TRUTH_OFFSET[2]],
                            roll=0.0, pitch=0.0, yaw=math.radians(msg.yaw_deg)))
    w.close()
    return path


def _check(schema: dict, value) -> None:
    """The part of JSON Schema these schemas use: object properties, required, types, arrays, oneOf consts."""
    if "oneOf" in schema:
        assert value in [c["const"] for c in schema["oneOf"]], (schema.get("title"), value)
        return
    kind = schema.get("type")
    if kind == "object":
        assert isinstance(value, dict)
        for key in schema.get("required", []):
            assert key in value, (schema.get("title"), key)
        for key, v in value.items():
            assert key in schema["properties"], (schema.get("title"), key)
            _check(schema["properties"][key], v)
    elif kind == "array":
        assert isinstance(value, list)
        for v in value:
            _check(schema["items"], v)
    elif kind == "number":
        assert value is None or isinstance(value, (int, float))
    elif kind == "integer":
        assert isinstance(value, int)
    elif kind == "string":
        assert isinstance(value, str)
        if schema.get("contentEncoding") == "base64":
            base64.b64decode(value, validate=True)


@pytest.mark.slow
def test_foxglove_export_has_every_channel_with_its_schema(flight_with_truth, tmp_path):
    out = tmp_path / "fox.mcap"
    counts = export_foxglove(flight_with_truth, out)
    assert set(counts) == set(CHANNELS), set(CHANNELS) ^ set(counts)
    flight = load_flight(flight_with_truth)
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        for topic, ch in channels.items():
            schema = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "json" and schema.encoding == "jsonschema"
            assert schema.name == CHANNELS[topic] and json.loads(schema.data) == SCHEMAS[schema.name]
        samples: dict[str, list] = {}
        for _schema, ch, msg in reader.iter_messages():
            got = samples.setdefault(ch.topic, [])
            if len(got) < 50:
                payload = json.loads(msg.data)
                _check(SCHEMAS[CHANNELS[ch.topic]], payload)
                ts = payload["timestamp"]
                assert abs(ts["sec"] + ts["nsec"] * 1e-9 - msg.log_time * 1e-9) < 1e-6
                got.append(payload)
    # what the messages say is what the recording said
    s0 = flight.states[0]
    p = samples["/estimate/pose"][0]["pose"]
    assert (p["position"]["x"], p["position"]["y"], p["position"]["z"]) == pytest.approx((s0.x, s0.y, s0.z))
    q = p["orientation"]
    assert q["x"] ** 2 + q["y"] ** 2 + q["z"] ** 2 + q["w"] ** 2 == pytest.approx(1.0)
    tp = samples["/truth/pose"][0]["pose"]["position"]
    assert tp["x"] - s0.x == pytest.approx(TRUTH_OFFSET[0]) and tp["y"] - s0.y == pytest.approx(TRUTH_OFFSET[1])
    assert samples["/estimate/scale"][0]["scale"] == pytest.approx(s0.scale)
    dev = [d for d in samples["/hold/deviation"] if d["source"] == "truth"]
    assert dev and all(d["xy_m"] == pytest.approx(math.hypot(d["dx_m"], d["dy_m"])) for d in dev)
    assert counts["/hold/deviation"] == sum(np.isfinite(flight.deviation(s)["xy_m"]).sum() for s in ("truth", "estimate"))
    cloud = samples["/map/points"][-1]
    pts = np.frombuffer(base64.b64decode(cloud["data"]), "<f4").reshape(-1, 3)
    assert cloud["point_stride"] == 12 and len(pts) > 20 and np.isfinite(pts).all()
    assert len(samples["/map/keyframes"][-1]["poses"]) >= 2
    img = cv2.imdecode(np.frombuffer(base64.b64decode(samples["/camera/front"][0]["data"]), np.uint8), cv2.IMREAD_UNCHANGED)
    assert samples["/camera/front"][0]["format"] == "jpeg" and img.shape[:2] == (360, 640)
    assert {e["level"] for e in samples["/events"]} <= {1, 2, 3, 4, 5}
    assert all(0 <= s["level"] <= 2 for s in samples["/tracking/quality"])
    # the channel carries the recording's figures (in lockstep a command is stamped with the controller's
    # clock, its newest input, so the sign of these says nothing about latency: tests/test_latency_fastpath.py does)
    f2c = [lat["frame_to_command_ms"] for lat in samples["/latency"]]
    assert f2c and f2c == pytest.approx(flight.latency_series()["frame_to_command_ms"][:len(f2c)].tolist())
    assert counts["/estimate/pose"] == len(flight.states) and counts["/truth/pose"] == len(flight.truth)


@pytest.mark.slow
def test_log_plot_draws_the_four_panels(flight_with_truth, tmp_path, capsys):
    out = tmp_path / "report.png"
    assert logtool.main(["plot", str(flight_with_truth), "--out", str(out)]) == 0
    img = cv2.imread(str(out))
    assert img.shape[:2] == (int(REPORT_SIZE_IN[1] * DPI), int(REPORT_SIZE_IN[0] * DPI))
    h, w = img.shape[:2]
    # every quadrant has a drawn panel: axes, ticks and curves (not a blank white square)
    for r in (slice(0, h // 2), slice(h // 2, h)):
        for c in (slice(0, w // 2), slice(w // 2, w)):
            quadrant = img[r, c]
            assert (quadrant < 200).any(axis=2).mean() > 0.01
            colourful = (quadrant.max(axis=2).astype(int) - quadrant.min(axis=2)) > 60
            assert colourful.mean() > 0.0005           # coloured curves or shading, not only black text
    from dronehold.recorder.plot import flight_report
    titles = flight_report(load_flight(flight_with_truth, video=False), tmp_path / "again.png")
    assert titles == ["top-down path", "deviation from the hold point (HOLD shaded)",
                      "EKF scale and its confidence", "tracking quality and failsafes (red bars)"]


@pytest.mark.slow
def test_export_command_prints_channels_and_plain_progress_off_a_terminal(flight_with_truth, tmp_path, capsys):
    out = tmp_path / "cli.mcap"
    assert logtool.main(["export", str(flight_with_truth), "--foxglove", str(out), "--image-hz", "2"]) == 0
    cap = capsys.readouterr()
    assert "foxglove: " in cap.out and "/camera/front" in cap.out
    lines = [ln for ln in cap.err.splitlines() if ln.startswith("export:")]
    assert "\r" not in cap.err and 2 <= len(lines) <= 11 and lines[-1].startswith("export: 100%")


def test_bench_hold_plot_uses_the_report_panels(tmp_path):
    from dronehold.bench.hold import Trace, plot
    traces = []
    for k, variant in enumerate(("dronehold", "seed", "firmware")):
        tr = Trace(variant)
        tr.t = [i * 0.1 for i in range(300)]
        tr.xy = [(1.0 + 0.1 * (k + 1) * math.exp(-((i - 100) / 40.0) ** 2), 2.0) for i in range(300)]
        tr.t_hold, tr.t_push, tr.ref_xy = 2.0, 10.0, (1.0, 2.0)
        traces.append(tr)
    out = tmp_path / "hold.png"
    plot(traces, out, 90.0)
    img = cv2.imread(str(out))
    assert img.shape[:2] == (560, 1300)
    for c in (slice(0, 650), slice(650, 1300)):           # both panels drawn, in the variants' colours
        half = img[:, c].astype(int)
        assert ((half.max(axis=2) - half.min(axis=2)) > 60).mean() > 0.001

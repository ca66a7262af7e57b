"""Ground truth reaches the daemon's recorder and nothing else: the recorder's
process subscribes to the simulator's Truth PUB as a side input (not on the
bus), records it, drops anything else arriving there, and never republishes it;
no pipeline stage lists Truth among its inputs; a non-loopback endpoint is
refused at daemon start-up."""

import threading
import time

import pytest
import zmq

from dronehold import messages as m
from dronehold.config import Settings
from dronehold.errors import ConfigError
from dronehold.recorder.mcapfile import read_messages
from dronehold.recorder.stage import RecorderStage
from dronehold.transport import bus as busmod
from dronehold.app.daemon import STAGES, stage_specs
from dronehold.runtime.process import StageRunner
from dronehold.stage import load_class

pytestmark = pytest.mark.realtime   # real sockets or processes: one at a time (tests/conftest.py)


def _proxy(ctx, xsub, xpub) -> None:
    ctl = ctx.socket(zmq.PAIR)
    ctl.connect("inproc://truth-test-proxy")
    try:
        zmq.proxy_steerable(xsub, xpub, None, ctl)       # until TERMINATE
    finally:
        ctl.close(0)


def test_no_pipeline_stage_consumes_truth():
    for name, (target, _runner) in STAGES.items():
        if name == "recorder":
            continue
        cls = load_class(target)
        assert m.Truth not in tuple(getattr(cls, "inputs", ()) or ()), name
        assert not getattr(cls, "side_inputs", None), name
    assert m.Truth in RecorderStage.inputs


def test_recorder_process_records_side_truth_and_keeps_it_off_the_bus(tmp_path):
    truth_ep = f"ipc://{tmp_path}/t.sock"
    settings = Settings().replace(recorder={"directory": str(tmp_path), "truth_endpoint": truth_ep})
    stage = RecorderStage(settings, tmp_path / "rec.mcap")
    assert stage.side_inputs == {truth_ep: (m.Truth,)}
    endpoints = {"bus_sub": f"ipc://{tmp_path}/in.sock", "bus_pub": f"ipc://{tmp_path}/out.sock"}
    mine = zmq.Context()                     # the runner destroys its own context on close
    xsub, xpub = mine.socket(zmq.XSUB), mine.socket(zmq.XPUB)    # the daemon's bus: an XSUB/XPUB proxy
    for sock, key in ((xsub, "bus_sub"), (xpub, "bus_pub")):
        sock.setsockopt(zmq.LINGER, 0)
        sock.bind(endpoints[key])
    stop_proxy = mine.socket(zmq.PAIR)
    stop_proxy.bind("inproc://truth-test-proxy")
    proxy = threading.Thread(target=_proxy, args=(mine, xsub, xpub), daemon=True)
    proxy.start()
    spy = mine.socket(zmq.SUB)               # everything anyone publishes on the bus
    spy.setsockopt(zmq.LINGER, 0)
    spy.setsockopt(zmq.SUBSCRIBE, b"")
    spy.connect(endpoints["bus_pub"])
    bus_out = mine.socket(zmq.PUB)           # another stage publishing States
    bus_out.setsockopt(zmq.LINGER, 0)
    bus_out.connect(endpoints["bus_sub"])
    truth_pub = mine.socket(zmq.PUB)         # the simulator's side channel
    truth_pub.setsockopt(zmq.LINGER, 0)
    truth_pub.bind(truth_ep)
    runner = StageRunner("recorder", stage, settings, endpoints, ctx=zmq.Context())
    sent_truth, i = [], 0
    deadline = time.monotonic() + 20.0
    try:
        while stage.truth_count < 20 and time.monotonic() < deadline:
            i += 1
            tr = m.Truth(t=100.0 + 0.02 * i, seq=i, position_m=[0.01 * i, 0.0, 1.0], velocity_m_s=[0.5, 0.0, 0.0],
                         yaw=0.1, sim_t=0.02 * i)
            truth_pub.send(m.encode(tr))
            sent_truth.append(tr)
            if i % 5 == 0:                   # not Truth, and not even a message: dropped, counted
                truth_pub.send(m.encode(m.Command(t=100.0, kind="land")))
                truth_pub.send(b"\x00garbage")
            bus_out.send(busmod.pack(m.State(t=100.0 + 0.02 * i, seq=i, x=0.01 * i)))
            runner.step(0.02)
            runner.periodic()
        assert stage.truth_count >= 20
        assert runner.malformed >= 2
        runner.heartbeat(time.monotonic())
        time.sleep(0.2)
        on_bus = []
        while True:
            try:
                on_bus.append(spy.recv(zmq.NOBLOCK))
            except zmq.Again:
                break
    finally:
        runner.close()
        stop_proxy.send(b"TERMINATE")
        proxy.join(5)
        mine.destroy(linger=0)
    types = {busmod.unpack(f).TYPE for f in on_bus}
    assert "heartbeat" in types and "truth" not in types        # truth never republished on the bus
    recorded = list(read_messages(tmp_path / "rec.mcap"))
    truths = [r for r in recorded if isinstance(r, m.Truth)]
    assert len(truths) == stage.truth_count
    by_seq = {t.seq: t for t in sent_truth}
    assert all(by_seq[t.seq] == t for t in truths)                  # recorded exactly as published
    assert not any(isinstance(r, m.Command) for r in recorded)
    assert any(type(r) is m.State for r in recorded)


@pytest.mark.parametrize("endpoint, words", [
    ("tcp://192.168.1.10:5600", ["recorder.truth_endpoint", "this host"]),
    ("http://127.0.0.1:5600", ["recorder.truth_endpoint"]),
])
def test_daemon_refuses_a_bad_truth_endpoint(endpoint, words):
    settings = Settings().replace(recorder={"truth_endpoint": endpoint})
    with pytest.raises(ConfigError) as exc:
        stage_specs(settings)
    assert all(w in str(exc.value) for w in words)
    assert [s.name for s in stage_specs(Settings().replace(recorder={"truth_endpoint": "tcp://127.0.0.1:5600"}))][-1] == "recorder"


def test_a_bad_endpoint_in_the_stage_itself_records_without_truth(tmp_path):
    settings = Settings().replace(recorder={"truth_endpoint": "tcp://10.0.0.1:5600"})
    stage = RecorderStage(settings, tmp_path / "r.mcap")
    try:
        assert stage.side_inputs == {} and stage.writer is not None
        out = stage.tick(0.0)
        assert [e.name for e in out] == ["recorder_no_truth"]
    finally:
        stage.close()
